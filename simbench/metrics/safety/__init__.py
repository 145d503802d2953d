"""Closed-loop driving scores: small registered accumulators, per step and per episode.

Every metric is a `SafetyMetric` registered in `SAFETY_METRICS` (`base`, with the per-step
input `SafetyFrame`): ``reset(road, dt)`` at the start of an episode,
``update(frame) -> {name: value}`` once per 0.1 s step (these values go to the env's
``info["metrics"]``), ``summary() -> {name: value}`` at the end. `scorer.EpisodeScorer` runs a
set of them and adds the composite score. The metrics live in `contact` (collision, ttc), `road`
(offroad, lane_deviation, progress, red_light), `comfort`, `traffic` and `forecast`; importing
this package registers them. Geometry is in the world frame (metres,
radians); boxes are ``[x, y, yaw, length, width]`` around the vehicle centre.

Metrics (per episode):

- ``collision``: 1 if the ego's box ever overlaps another vehicle's (oriented boxes, separating
  axis test, vectorised over agents); ``collision_time_s`` of the first one (-1 if none).
- ``ttc``: time to collision under constant velocity (both boxes keep their heading and velocity;
  τ = 0.1 … 3.0 s in 0.1 s steps; capped at the 3 s horizon when no overlap is predicted).
  Agents whose centre is behind the ego's centre are ignored (nuPlan's at-fault convention:
  a follower closing in is not the ego's hazard). ``min_ttc_s`` and ``ttc_below_s``, the
  time spent with TTC < 1.5 s.
- ``offroad``: 1 if a corner of the ego's box ever leaves the ground-truth drivable area by
  more than 0.3 m (nuPlan's drivable-area tolerance); ``offroad_time_s``.
- ``lane_deviation``: distance of the ego centre to the nearest ground-truth centerline
  (heading-aware match, see `RoadContext.match`), mean and max; ``lane_keeping`` is the
  fraction of steps with a deviation ≤ 1 m.
- ``progress``: metres driven along the matched lane's direction (v·dt·cos of the heading
  error, summed); ``progress_ratio`` divides by the distance at the lane speed limit.
- ``comfort``: nuPlan's comfort bounds on centred Savitzky–Golay derivatives (window 0.7 s,
  order 2, so a step's values describe the ego 0.3 s earlier; the first 6 steps count as
  comfortable) of the ego's speed and heading — longitudinal acceleration in
  [−4.05, 2.40] m/s², |lateral acceleration| ≤ 4.89 m/s², |longitudinal jerk| ≤ 4.13 m/s³,
  |yaw rate| ≤ 0.95 rad/s, |yaw acceleration| ≤ 1.93 rad/s²; ``comfort_ratio`` is the
  fraction of steps within all bounds.
- ``traffic``: other vehicles whose centre is in the ego's patch (the default BEV, 60 m x 30 m
  around the ego, ego frame): ``agents_in_patch_mean`` per step and ``alone_max_s``, the
  longest time with none. When that reaches `ALONE_WARN_S` (`simbench.traffic.density`), a
  `SparseTrafficWarning` (a `RuntimeWarning`, once per run) says the traffic is too sparse for
  the network.
- ``red_light``: 1 if the ego ever entered a traffic-light controlled connection (crossed its
  stop line) while its light was red (the env decides, `SafetyFrame.ran_red_light`);
  ``red_light_violations`` counts them.
- ``forecast``: minADE_K / minFDE_K / MR (`simbench.metrics.forecast`) of the forecasts issued
  at each step, scored F steps later against the positions the agents really reached; agents
  that left the simulation before then are not scored.

Composite score (nuPlan-like, in [0, 1])::

    score = (1 − collision) · (1 − offroad)
            · (5·progress + 5·ttc + 2·comfort + 2·lane) / 14

with progress = min(1, progress_ratio / 0.5) (half the speed limit on average counts as full
progress: traffic rarely allows more), ttc = 1 − ttc_below_s / duration, comfort =
comfort_ratio, lane = lane_keeping.
"""

from simbench.metrics.safety import comfort, contact, forecast, road, traffic  # noqa: F401
