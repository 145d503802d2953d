"""Errors of the closed-loop env (all `SimbenchError`s: the CLI prints one line)."""

from simbench.env.backends.base import SimulatorError
from simbench.errors import SimbenchError


class InvalidActionError(SimbenchError):
    """An action that is not two finite numbers (out-of-box values are clipped, not errors)."""


class EpisodeStateError(SimbenchError):
    """`step()` before `reset()` or after the episode terminated or was truncated."""


__all__ = ["EpisodeStateError", "InvalidActionError", "SimulatorError"]
