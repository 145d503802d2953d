"""Metrics: map AP, calibration, forecasting, safety."""
