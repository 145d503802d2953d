"""What the ego believes in the closed loop: map estimators (`map_estimators`: oracle, the
corrupted observation, a trained mapper), forecasters of the other agents (`forecasters`:
oracle, constant velocity, a trained predictor) and their calls as requests that a vector env
batches (`requests`). Learned models import torch when they are built, not before.
"""
