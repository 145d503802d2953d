"""A ring buffer of recent frames, from which agent tracks are gathered in the ego frame."""

from __future__ import annotations

from collections import deque
from typing import NamedTuple

import numpy as np

from simbench.env.backends.base import Frame
from simbench.env.perception.forecasters import AgentHistory
from simbench.geometry import rotation, wrap_angle


class _Entry(NamedTuple):
    """A buffered frame with what `tracks` searches: its (step, id) keys sorted and the
    positions in that order."""

    frame: Frame
    order: np.ndarray  # argsort of frame.ids
    keys: np.ndarray  # (step << 32) + sorted ids, int64
    xy: np.ndarray  # (N, 2) positions in key order


class TrackHistory:
    """The last `length` frames (oldest first). `tracks` gathers the ego's and some agents'
    positions over them with a single `searchsorted` over (step, id) keys, each frame's part
    sorted once when it is pushed."""

    def __init__(self, length: int) -> None:
        self.length = length
        self._frames: deque[_Entry] = deque(maxlen=length)
        self._step = 0

    def reset(self, frames: list[Frame]) -> None:
        self._frames.clear()
        self._step = 0
        for frame in frames:
            self.push(frame)

    def push(self, frame: Frame) -> None:
        order = np.argsort(frame.ids, kind="stable")
        keys = frame.ids[order].astype(np.int64) + (np.int64(self._step) << 32)
        self._frames.append(_Entry(frame, order, keys, frame.position[order].reshape(-1, 2)))
        self._step += 1

    def tracks(self, ids: np.ndarray, pose: np.ndarray) -> AgentHistory:
        """Ego (row 0) and agents `ids` (A,) over the buffered frames, in the ego frame of
        `pose` (x, y, yaw); steps before the buffer starts or where an agent is absent are
        invalid (zeros). Current headings and velocities come from the newest frame."""
        a, t = len(ids), self.length
        frames = list(self._frames)
        offset = t - len(frames)
        pos = np.zeros((1 + a, t, 2))
        valid = np.zeros((1 + a, t), bool)
        pos[0, offset:] = [f.frame.ego[:2] for f in frames]
        valid[0, offset:] = True
        if a:
            # One search over all frames: the (step, id) keys are sorted frame by frame.
            keys = np.concatenate([f.keys for f in frames])
            xy = np.concatenate([f.xy for f in frames])
            first = self._step - len(frames)
            steps = np.arange(first, self._step, dtype=np.int64)
            query = (steps[:, None] << 32) + ids[None].astype(np.int64)
            j = np.clip(np.searchsorted(keys, query), 0, max(len(keys) - 1, 0))
            hit = (keys[j] == query) if len(keys) else np.zeros(query.shape, bool)
            valid[1:, offset:] = hit.T
            pos[1:, offset:][hit.T] = xy[j.T[hit.T]]
        newest, order = frames[-1].frame, frames[-1].order
        rot = rotation(float(pose[2]))
        local = (pos - pose[:2]) @ rot
        local[~valid] = 0.0
        heading = np.zeros(1 + a)
        velocity = np.zeros((1 + a, 2))
        heading[0] = newest.ego[2]
        velocity[0] = newest.ego[3] * np.array([np.cos(newest.ego[2]), np.sin(newest.ego[2])])
        if a:
            sorted_ids = newest.ids[order]
            k = order[np.searchsorted(sorted_ids, ids)]
            heading[1:] = newest.heading[k]
            velocity[1:] = newest.velocity[k]
        return AgentHistory(
            position=local,
            valid=valid,
            heading=np.asarray(wrap_angle(heading - pose[2])),
            velocity=velocity @ rot,
        )


__all__ = ["TrackHistory"]
