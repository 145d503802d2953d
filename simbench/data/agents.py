"""Agent track windows around a keyframe, expressed in the ego frame of that keyframe."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simbench.geometry import rotation, wrap_angle
from simbench.traffic.scene import Tracks

# Agents farther than this from the ego at the keyframe are left out (HiVT's local radius).
AGENT_RADIUS_M = 50.0


@dataclass(frozen=True, eq=False)
class AgentWindow:
    """The agents around the ego at one step, ego frame (x forward, y left).

    history: (A, H, 5) float32, [x m, y m, yaw rad, vx m/s, vy m/s], steps t−H+1 … t.
    history_valid: (A, H) bool.
    future: (A, F, 5) float32, the same states at steps t+1 … t+F; future_valid: (A, F) bool.
    size: (A, 2) float32, (length, width) m; agent_type: (A,) int64 `AgentType`.
    track_index: (A,) int64, rows of the source `Tracks`; ego_index: row of the ego among A.
    boxes: (A, 5) float64, [x, y, yaw, length, width] at step t (the occluders).
    """

    history: np.ndarray
    history_valid: np.ndarray
    future: np.ndarray
    future_valid: np.ndarray
    size: np.ndarray
    agent_type: np.ndarray
    track_index: np.ndarray
    ego_index: int
    boxes: np.ndarray


def agent_window(
    tracks: Tracks,
    ego: int,
    step: int,
    history_steps: int,
    future_steps: int,
    radius: float = AGENT_RADIUS_M,
) -> AgentWindow:
    """Cut the agents valid at `step` within `radius` metres of the ego (the ego included).

    history_steps counts the past steps before `step` (20 for 2 s at 10 Hz), so the history
    has history_steps + 1 entries; future_steps counts the steps after `step`. Steps outside
    the scene are marked invalid.
    """
    pose = tracks.pose(ego, step)
    rot = rotation(float(pose[2]))
    dist = np.linalg.norm(tracks.position[:, step] - pose[:2], axis=1)
    keep = tracks.valid[:, step] & (dist <= radius)
    keep[ego] = True
    idx = np.flatnonzero(keep)

    t_hist = np.arange(step - history_steps, step + 1)
    t_fut = np.arange(step + 1, step + 1 + future_steps)
    hist = _window(tracks, idx, t_hist, pose, rot)
    fut = _window(tracks, idx, t_fut, pose, rot)

    cur = hist[:, -1]
    boxes = np.concatenate([cur[:, :3], tracks.size[idx]], axis=1)
    return AgentWindow(
        history=hist[..., :5].astype(np.float32),
        history_valid=hist[..., 5] > 0,
        future=fut[..., :5].astype(np.float32),
        future_valid=fut[..., 5] > 0,
        size=tracks.size[idx].astype(np.float32),
        agent_type=tracks.agent_type[idx].astype(np.int64),
        track_index=idx.astype(np.int64),
        ego_index=int(np.searchsorted(idx, ego)),
        boxes=boxes,
    )


def _window(
    tracks: Tracks, idx: np.ndarray, steps: np.ndarray, pose: np.ndarray, rot: np.ndarray
) -> np.ndarray:
    """(A, S, 6): [x, y, yaw, vx, vy, valid] of agents `idx` at `steps`, ego frame."""
    inside = (steps >= 0) & (steps < tracks.num_steps)
    t = np.clip(steps, 0, tracks.num_steps - 1)
    valid = tracks.valid[idx][:, t] & inside
    xy = (tracks.position[idx][:, t] - pose[:2]) @ rot
    yaw = wrap_angle(tracks.heading[idx][:, t] - pose[2])
    vel = tracks.velocity[idx][:, t] @ rot
    out = np.concatenate([xy, yaw[..., None], vel, valid[..., None]], axis=-1)
    out[~valid, :5] = 0.0
    return out
