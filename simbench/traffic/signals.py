"""Traffic-light states: SUMO's link characters (``trafficlight.getRedYellowGreenState``)
reduced to `SIGNAL_STATES`, the codes the closed-loop observation's ``signal_state`` carries
and a planner reads.

``r`` and ``u`` (red-yellow, before green) are red, ``y``/``Y`` yellow, ``G``/``g``/``s`` green
(``s``: a green arrow that requires stopping first), ``o``/``O`` (off, blinking) and anything
else are ``off``.
"""

from __future__ import annotations

SIGNAL_STATES = ("red", "yellow", "green", "off")
RED, YELLOW, GREEN, OFF = range(4)
_STATE_OF = {"r": RED, "u": RED, "y": YELLOW, "Y": YELLOW, "G": GREEN, "g": GREEN, "s": GREEN}


def signal_state(char: str) -> int:
    """The `SIGNAL_STATES` index of one SUMO link character."""
    return _STATE_OF.get(char, OFF)


__all__ = ["GREEN", "OFF", "RED", "SIGNAL_STATES", "YELLOW", "signal_state"]
