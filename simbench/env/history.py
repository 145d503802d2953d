"""A ring buffer of recent frames, from which agent tracks are gathered in the ego frame."""

from __future__ import annotations

from collections import deque

import numpy as np

from simbench.env.backend import Frame
from simbench.env.forecasters import AgentHistory
from simbench.geometry import rotation, wrap_angle


class TrackHistory:
    """The last `length` frames (oldest first). `tracks` gathers the ego's and some agents'
    positions over them with a single `searchsorted` over (frame, id) keys."""

    def __init__(self, length: int) -> None:
        self.length = length
        self._frames: deque[tuple[Frame, np.ndarray]] = deque(maxlen=length)

    def reset(self, frames: list[Frame]) -> None:
        self._frames.clear()
        for frame in frames:
            self.push(frame)

    def push(self, frame: Frame) -> None:
        self._frames.append((frame, np.argsort(frame.ids, kind="stable")))

    def tracks(self, ids: np.ndarray, pose: np.ndarray) -> AgentHistory:
        """Ego (row 0) and agents `ids` (A,) over the buffered frames, in the ego frame of
        `pose` (x, y, yaw); steps before the buffer starts or where an agent is absent are
        invalid (zeros). Current headings and velocities come from the newest frame."""
        a, t = len(ids), self.length
        frames = list(self._frames)
        offset = t - len(frames)
        pos = np.zeros((1 + a, t, 2))
        valid = np.zeros((1 + a, t), bool)
        pos[0, offset:] = [f.ego[:2] for f, _ in frames]
        valid[0, offset:] = True
        if a:
            # One search over all frames: keys (frame, id) are sorted frame by frame.
            counts = np.array([len(f.ids) for f, _ in frames])
            frame_of = np.repeat(np.arange(len(frames)), counts)
            keys = np.concatenate([f.ids[o] for f, o in frames]).astype(np.int64)
            keys = keys + (frame_of.astype(np.int64) << 32)
            xy = np.concatenate([f.position[o] for f, o in frames]).reshape(-1, 2)
            query = (np.arange(len(frames), dtype=np.int64)[:, None] << 32) + ids[None]
            j = np.clip(np.searchsorted(keys, query), 0, max(len(keys) - 1, 0))
            hit = (keys[j] == query) if len(keys) else np.zeros(query.shape, bool)
            valid[1:, offset:] = hit.T
            pos[1:, offset:][hit.T] = xy[j.T[hit.T]]
        newest, order = frames[-1]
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
