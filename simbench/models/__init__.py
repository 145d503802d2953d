"""Torch models: the online mapper and the trajectory predictor."""
