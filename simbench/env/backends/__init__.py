"""Simulation backends of the closed-loop env and what the env reads of their networks.

`base` (the `SimBackend` class, its `ENV_BACKENDS` registry and the world `Frame`), the
built-in backends `sumo` (libsumo / TraCI) and `highway` (highway-env), `signals` (turnarounds,
traffic lights and stop lines of a network), `route` (the ego's navigation route) and `roads`
(the per-process cache of road builds). Importing this package registers the built-in
backends, so `ENV_BACKENDS` is complete wherever `base` can be imported.
"""

from simbench.env.backends import highway, sumo  # noqa: F401  (registers them)
from simbench.env.backends.base import ENV_BACKENDS, make_backend

__all__ = ["ENV_BACKENDS", "make_backend"]
