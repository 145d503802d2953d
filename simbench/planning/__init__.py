"""Planners of the closed loop: policies on the env's observation dict (ego frame).

`config` holds the `Planner` protocol, the `PLANNERS` registry and the built-in planner's
`PlannerConfig`; `lane` is the built-in planner (follow the estimated lane, avoid the forecast
agents, both weighed by their uncertainty), with its reference path (`path`), candidate
trajectories (`candidates`), risks (`risk`) and compiled inner loops (`kernels`). Importing
this package registers the built-in planners; the env itself needs none of it (it scores
whatever drives it), so planning sits below `simbench.env` and imports nothing of it.
"""

from simbench.planning.config import DEFAULT_PLANNER, PLANNERS, Plan, Planner, PlannerConfig
from simbench.planning.lane import LanePlanner

__all__ = ["DEFAULT_PLANNER", "PLANNERS", "LanePlanner", "Plan", "Planner", "PlannerConfig"]
