"""Torch devices from user strings (``--device``, a preset's device)."""

from __future__ import annotations

import torch

from simbench.errors import ConfigError


def parse_device(device: str) -> torch.device:
    """A torch device from a user string; unknown or unavailable devices are `ConfigError`s."""
    try:
        dev = torch.device(device)
    except RuntimeError:
        raise ConfigError(f"--device {device!r} is not a torch device (e.g. cpu, cuda)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {device!r}: CUDA is not available on this machine")
    return dev


__all__ = ["parse_device"]
