"""How often the env takes the ego over from SUMO in the middle of a lane change (issue 16).

Taking the ego over with moveToXY while SUMO's continuous lane change of it runs is the
precondition of the libsumo segfault of issue 16 (`simbench.env.backends.sumo._settled`). This
resets the default env (``episode_s`` = 1) on seeds 0..N-1 and counts the episodes whose ego
has a non-zero lateral lane offset at the takeover, i.e. is mid-lane-change. ``--old``
replays the takeover of before the fix (at the end of the warm-up whatever SUMO is doing), as
the baseline; the current code waits for the lane change to end. Prints JSON:
{"old_takeover", "seeds", "mid_lane_change_at_handover", "examples", "reset_errors"}.

    python benchmarks/sumo_handover.py --seeds 200 [--old]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402

import gymnasium as gym  # noqa: E402

import simbench.env  # noqa: E402, F401  (registers the ids)
import simbench.env.backends.sumo as sumo_backend  # noqa: E402
from simbench.errors import SimbenchError  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=200)
    parser.add_argument("--old", action="store_true", help="the takeover before the fix")
    args = parser.parse_args()
    if args.old:
        sumo_backend._settled = lambda ls: True  # take over whatever SUMO is doing
    env = gym.make("simbench/ClosedLoop-v0", config={"episode_s": 1.0})
    mid, errors = [], {}
    for seed in range(args.seeds):
        try:
            env.reset(seed=seed)
        except SimbenchError as exc:
            errors[seed] = str(exc)
            continue
        ls = env.unwrapped._backend._ls
        if ls.vehicle.getLateralLanePosition(sumo_backend.EGO_ID) != 0.0:
            mid.append(seed)
    env.close()
    print(
        json.dumps(
            {
                "old_takeover": args.old,
                "seeds": args.seeds,
                "mid_lane_change_at_handover": len(mid),
                "examples": mid[:10],
                "reset_errors": errors,
            }
        )
    )


if __name__ == "__main__":
    main()
