"""Training loops (`mapper`, `predictor`) with their checkpoints (`checkpoint`) and run logs
(`logging`)."""
