"""nuScenes track adapter: recorded 2 Hz annotations and ego poses upsampled into a 10 Hz `Scene`.

Agents come from ``sample_annotation`` (vehicles, pedestrians, cyclists), the ego from the
``ego_pose`` of each keyframe's lidar sweep. Each 0.5 s keyframe interval is split into 5
steps, as trajdata does for nuScenes: positions are interpolated linearly, headings along the
shorter arc, and keyframe k is step 5k exactly, so the 2 Hz keyframes of a dataset are the
annotated states themselves. Velocities are finite differences over the interpolated steps
using the true timestamps (kept in ``scene.metadata["timestamps_s"]``; nominal dt = 0.1 s).
An agent is valid from its first to its last annotation, except between two annotations
that are not on consecutive keyframes (it was not annotated in between).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from simbench.config import check_choice
from simbench.errors import ConfigError
from simbench.geometry import wrap_angle
from simbench.roads.nuscenes_tables import load_nuscenes, quaternion_yaw, scene_keyframes
from simbench.roads.source import RoadBuild
from simbench.traffic.backend import TRAFFIC_BACKENDS, TrafficBackend
from simbench.traffic.scene import AgentType, Scene, Tracks

UPSAMPLE = 5  # 2 Hz keyframes -> 10 Hz steps
EGO_SIZE = (4.084, 1.730)  # (length, width) m: the Renault Zoe of the nuScenes fleet
AGENT_TYPE_NAMES = {
    "vehicle": AgentType.VEHICLE,
    "pedestrian": AgentType.PEDESTRIAN,
    "cyclist": AgentType.CYCLIST,
}


def agent_type_of(category: str) -> AgentType | None:
    """The `AgentType` of a nuScenes category name; None for objects that are not agents
    (animals, movable and static objects)."""
    if category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return AgentType.CYCLIST
    if category.startswith("vehicle."):
        return AgentType.VEHICLE
    if category.startswith("human.pedestrian."):
        return AgentType.PEDESTRIAN
    return None


def upsample_keyframes(
    times_s: np.ndarray,
    xy: np.ndarray,
    yaw: np.ndarray,
    valid: np.ndarray,
    factor: int = UPSAMPLE,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Split every keyframe interval into `factor` steps.

    times_s: (S,) seconds; xy: (A, S, 2) metres; yaw: (A, S) radians; valid: (A, S) bool.
    Returns (times (T,), xy (A, T, 2), yaw (A, T), valid (A, T)) with T = factor·(S−1) + 1;
    step factor·k is keyframe k exactly. A step strictly inside an interval is valid when
    both of its keyframes are; positions are linear, headings follow the shorter arc and
    lie in [−π, π). Invalid states are zero.
    """
    times_s = np.asarray(times_s, dtype=np.float64)
    s = len(times_s)
    k = np.arange(factor * (s - 1) + 1)
    i0 = k // factor
    i1 = np.minimum(i0 + 1, s - 1)
    f = (k % factor) / factor  # 0 at keyframes, so the last step needs no i1 beyond S-1
    v = np.where(f == 0, valid[:, i0], valid[:, i0] & valid[:, i1])
    out_xy = (1.0 - f)[None, :, None] * xy[:, i0] + f[None, :, None] * xy[:, i1]
    out_yaw = wrap_angle(yaw[:, i0] + f * wrap_angle(yaw[:, i1] - yaw[:, i0]))
    times = (1.0 - f) * times_s[i0] + f * times_s[i1]
    return times, np.where(v[..., None], out_xy, 0.0), np.where(v, out_yaw, 0.0), v


def finite_difference_velocity(times: np.ndarray, xy: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Velocity (A, T, 2), m/s, of positions xy (A, T, 2) at `times` (T,) seconds.

    Central differences where both neighbours are valid, one-sided where only one is, zero
    for isolated or invalid steps.
    """
    has_prev = np.zeros_like(valid)
    has_prev[:, 1:] = valid[:, 1:] & valid[:, :-1]
    has_next = np.zeros_like(valid)
    has_next[:, :-1] = has_prev[:, 1:]
    prev_xy = np.concatenate([xy[:, :1], xy[:, :-1]], axis=1)
    next_xy = np.concatenate([xy[:, 1:], xy[:, -1:]], axis=1)
    prev_t = np.concatenate([times[:1], times[:-1]])
    next_t = np.concatenate([times[1:], times[-1:]])
    lo = np.where(has_prev[..., None], prev_xy, xy)
    hi = np.where(has_next[..., None], next_xy, xy)
    span = np.where(has_next, next_t, times) - np.where(has_prev, prev_t, times)
    moving = has_prev | has_next
    safe = np.where(moving, span, 1.0)
    return np.where(moving[..., None], (hi - lo) / safe[..., None], 0.0)


def scene_tracks(
    nusc: Any, scene_token: str, agent_types: tuple[str, ...]
) -> tuple[Tracks, dict[str, Any]]:
    """The 10 Hz tracks of one scene (agent 0 is the ego) and the scene's metadata.

    agent_types: which of "vehicle", "pedestrian", "cyclist" to keep.
    """
    kf = scene_keyframes(nusc, scene_token)
    s = len(kf.sample_tokens)
    keep = {AGENT_TYPE_NAMES[n] for n in agent_types}

    # Gather every kept annotation of the scene: (instance, keyframe index, state).
    inst, kf_idx, xy, quat, sizes, types = [], [], [], [], {}, {}
    for i, sample_token in enumerate(kf.sample_tokens):
        for ann_token in nusc.get("sample", sample_token)["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            kind = agent_type_of(ann["category_name"])
            if kind is None or kind not in keep:
                continue
            tok = ann["instance_token"]
            inst.append(tok)
            kf_idx.append(i)
            xy.append(ann["translation"][:2])
            quat.append(ann["rotation"])
            sizes.setdefault(tok, (ann["size"][1], ann["size"][0]))  # wlh -> (length, width)
            types[tok] = kind
    kf_idx_arr = np.asarray(kf_idx, dtype=np.int64)
    first = {}
    for tok, i in zip(inst, kf_idx_arr):
        first.setdefault(tok, int(i))
    order = sorted(first, key=lambda tok: (first[tok], tok))
    row = {tok: r + 1 for r, tok in enumerate(order)}  # row 0 is the ego
    a = len(order) + 1

    key_xy = np.zeros((a, s, 2))
    key_yaw = np.zeros((a, s))
    key_valid = np.zeros((a, s), dtype=bool)
    key_xy[0], key_yaw[0], key_valid[0] = kf.ego_xy, kf.ego_yaw, True
    if inst:
        rows = np.array([row[tok] for tok in inst])
        key_xy[rows, kf_idx_arr] = np.asarray(xy, dtype=np.float64)
        key_yaw[rows, kf_idx_arr] = quaternion_yaw(np.asarray(quat, dtype=np.float64))
        key_valid[rows, kf_idx_arr] = True

    times, pos, heading, valid = upsample_keyframes(kf.times_s, key_xy, key_yaw, key_valid)
    tracks = Tracks(
        ids=("ego", *order),
        position=pos,
        heading=heading,
        velocity=finite_difference_velocity(times, pos, valid),
        size=np.array([EGO_SIZE, *(sizes[tok] for tok in order)], dtype=np.float64),
        agent_type=np.array(
            [int(AgentType.VEHICLE), *(int(types[tok]) for tok in order)], dtype=np.int8
        ),
        valid=valid,
        dt=0.1,
    )
    meta = {
        "source": "nuscenes",
        "scene_token": kf.scene_token,
        "scene_name": kf.scene_name,
        "location": kf.location,
        "version": nusc.version,
        "t0_us": kf.t0_us,
        "keyframe_stride": UPSAMPLE,
        "timestamps_s": [round(float(x), 6) for x in times],
        "ego_reference": "rear_axle",
    }
    return tracks, meta


@dataclass(frozen=True)
class NuScenesTrafficConfig:
    """``[traffic.nuscenes]``. agent_types: which of "vehicle", "pedestrian", "cyclist" to keep."""

    agent_types: tuple[str, ...] = ("vehicle", "pedestrian", "cyclist")

    def __post_init__(self) -> None:
        for i, name in enumerate(self.agent_types):
            check_choice(f"traffic.nuscenes.agent_types[{i}]", name, AGENT_TYPE_NAMES)


@TRAFFIC_BACKENDS.register("nuscenes")
class NuScenesTrafficBackend(TrafficBackend):
    """Replays the recorded tracks of the scene a `nuscenes` road source built."""

    name = "nuscenes"
    Config = NuScenesTrafficConfig

    def simulate(self, build: RoadBuild, workdir: Path, rng: np.random.Generator) -> Scene:
        meta = build.road_map.metadata.get("nuscenes")
        if not isinstance(meta, dict) or "scene_token" not in meta:
            raise ConfigError(
                "traffic backend 'nuscenes' replays recorded tracks and needs road source "
                f"'nuscenes' (got road source {build.road_map.source!r})"
            )
        nusc = load_nuscenes(meta["dataroot"], meta["version"])
        tracks, scene_meta = scene_tracks(nusc, meta["scene_token"], self.config.agent_types)
        return Scene(build.road_map, tracks, ego_index=0, metadata=scene_meta)


__all__ = [
    "AGENT_TYPE_NAMES",
    "EGO_SIZE",
    "UPSAMPLE",
    "NuScenesTrafficBackend",
    "NuScenesTrafficConfig",
    "agent_type_of",
    "finite_difference_velocity",
    "scene_tracks",
    "upsample_keyframes",
]
