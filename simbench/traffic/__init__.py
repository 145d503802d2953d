"""Scene simulation: SUMO (libsumo), highway-env, and recorded tracks."""

from simbench.traffic.backend import TRAFFIC_BACKENDS, TrafficBackend, make_traffic_backend
from simbench.traffic.scene import AgentType, Scene, Tracks

__all__ = [
    "TRAFFIC_BACKENDS",
    "AgentType",
    "Scene",
    "Tracks",
    "TrafficBackend",
    "make_traffic_backend",
]
