"""One dataset sample: a keyframe's ground truth, its corrupted observation, the raster and the
surrounding agents' tracks, all in the ego frame of that keyframe."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from simbench.errors import DataError

# name -> (dtype, shape with symbolic dims). K: GT elements, M: observed elements, N: points
# per element, A: agents, H: history steps (incl. current), F: future steps.
FIELDS: dict[str, tuple[type, tuple[str | int, ...]]] = {
    "scene_index": (np.int64, ()),
    "step": (np.int64, ()),
    "time": (np.float64, ()),
    "ego_pose": (np.float64, (3,)),
    "gt_classes": (np.int64, ("K",)),
    "gt_points": (np.float64, ("K", "N", 2)),
    "gt_closed": (np.bool_, ("K",)),
    "obs_classes": (np.int64, ("M",)),
    "obs_points": (np.float64, ("M", "N", 2)),
    "obs_visible": (np.bool_, ("M", "N")),
    "obs_false_positive": (np.bool_, ("M",)),
    "obs_gt_index": (np.int64, ("M",)),
    "obs_closed": (np.bool_, ("M",)),
    "obs_cov": (np.float64, ("M", "2N", "2N")),
    "obs_rigid_jacobian": (np.float64, ("M", "2N", 3)),
    "obs_rigid_cov": (np.float64, (3, 3)),
    "raster": (np.uint8, ("C", "RH", "RW")),
    "agents_history": (np.float32, ("A", "H", 5)),
    "agents_history_valid": (np.bool_, ("A", "H")),
    "agents_future": (np.float32, ("A", "F", 5)),
    "agents_future_valid": (np.bool_, ("A", "F")),
    "agents_size": (np.float32, ("A", 2)),
    "agents_type": (np.int64, ("A",)),
    "agents_track_index": (np.int64, ("A",)),
    "ego_agent_index": (np.int64, ()),
}
# Fields written only when present (datasets made without them keep their bytes): the noise
# law of each GT and each observed element, with varied conditions ([noise.vary]).
OPTIONAL_FIELDS: dict[str, tuple[type, tuple[str | int, ...]]] = {
    "gt_law": (np.float64, ("K", 4)),
    "obs_law": (np.float64, ("M", 4)),
}


@dataclass(frozen=True, eq=False)
class Keyframe:
    """A keyframe of a scene. Units: metres, seconds, radians; points in the ego frame of
    `ego_pose` (x forward, y left).

    scene_index, step: the scene and its 10 Hz step; time: step · dt, seconds.
    ego_pose: (3,) float64, (x, y, yaw) of the ego, world frame.
    gt_classes: (K,) int64 `MapClass`; gt_points: (K, N, 2) float64; gt_closed: (K,) bool.
    obs_classes: (M,) int64 (possibly confused); obs_points: (M, N, 2) float64;
    obs_visible: (M, N) bool; obs_false_positive: (M,) bool; obs_gt_index: (M,) int64, row of
        the GT element each observation corrupts, −1 for false positives;
    obs_closed: (M,) bool.
    obs_cov: (M, 2N, 2N) float64, m², the exact covariance Σ_true of the Gaussian noise applied
        to each element, coordinates flattened (x1, y1, …, xN, yN); symmetrised exactly on
        construction. Kept in float64: with little white noise Σ_true is too ill-conditioned
        for float32 to stay exact.
    obs_rigid_jacobian: (M, 2N, 3) float64 and obs_rigid_cov: (3, 3) float64: the rigid pose
        error δ ~ N(0, obs_rigid_cov) over (yaw rad, x m, y m) moves element m by J_m δ; it
        is shared by all elements of the frame, so Cov(m, m') = J_m C J_m'ᵀ for m ≠ m'.
    raster: (C, RH, RW) uint8, the BEV raster of the observation ("the sensor").
    agents_history: (A, H, 5) float32, [x, y, yaw, vx, vy] per 10 Hz step, H = 21 (2 s and
        the current step, which is last); agents_history_valid: (A, H) bool.
    agents_future: (A, F, 5) float32, the same states for the F = 30 steps after the current
        one; agents_future_valid: (A, F) bool. Invalid states are zero.
    agents_size: (A, 2) float32, (length, width); agents_type: (A,) int64 `AgentType`;
    agents_track_index: (A,) int64, the agent's row in the scene's `Tracks`.
    ego_agent_index: which of the A agents is the ego.
    gt_law: (K, 4) float64 or None, the noise law each GT element was perceived under (also
        the missed ones) and obs_law: (M, 4) float64 or None, that of each observed element
        (false positives included): columns `simbench.perception.law.LAW_COLUMNS` (amplitude
        factor, ℓ m, σ_w m, miss_prob0). Present only for datasets with varied conditions; the
        ground truth evaluation bins by, never a mapper input.
    """

    scene_index: int
    step: int
    time: float
    ego_pose: np.ndarray
    gt_classes: np.ndarray
    gt_points: np.ndarray
    gt_closed: np.ndarray
    obs_classes: np.ndarray
    obs_points: np.ndarray
    obs_visible: np.ndarray
    obs_false_positive: np.ndarray
    obs_gt_index: np.ndarray
    obs_closed: np.ndarray
    obs_cov: np.ndarray
    obs_rigid_jacobian: np.ndarray
    obs_rigid_cov: np.ndarray
    raster: np.ndarray
    agents_history: np.ndarray
    agents_history_valid: np.ndarray
    agents_future: np.ndarray
    agents_future_valid: np.ndarray
    agents_size: np.ndarray
    agents_type: np.ndarray
    agents_track_index: np.ndarray
    ego_agent_index: int
    gt_law: np.ndarray | None = None
    obs_law: np.ndarray | None = None

    def __post_init__(self) -> None:
        dims: dict[str, int] = {}
        present = {k: v for k, v in OPTIONAL_FIELDS.items() if getattr(self, k) is not None}
        for name, (dtype, shape) in {**FIELDS, **present}.items():
            value = np.asarray(getattr(self, name), dtype=dtype)
            if value.ndim != len(shape):
                raise DataError(f"keyframe.{name} must have {len(shape)} dims, got {value.shape}")
            for got, want in zip(value.shape, shape):
                if isinstance(want, int):
                    ok = got == want
                elif want.startswith("2"):
                    ok = dims.setdefault(want[1:], got // 2) * 2 == got
                else:
                    ok = dims.setdefault(want, got) == got
                if not ok:
                    raise DataError(f"keyframe.{name} has shape {value.shape}, expected {shape}")
            if name == "obs_cov":  # canonical, exactly symmetric (see `shard`: upper triangle)
                value = 0.5 * (value + np.swapaxes(value, 1, 2))
            if shape == ():
                value = value.item()
            else:
                value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def frame_id(self) -> str:
        """A dataset-unique id, "<scene>-<step>" (e.g. "000012-0045")."""
        return f"{self.scene_index:06d}-{self.step:04d}"

    @property
    def num_points(self) -> int:
        """N, points per element."""
        return self.gt_points.shape[1]

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Every field as an array (scalars 0-d), keyed by field name; the optional fields
        only when present."""
        out = {name: np.asarray(getattr(self, name), dtype=FIELDS[name][0]) for name in FIELDS}
        for name, (dtype, _) in OPTIONAL_FIELDS.items():
            if getattr(self, name) is not None:
                out[name] = np.asarray(getattr(self, name), dtype=dtype)
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, Any], where: str = "keyframe") -> Keyframe:
        """Inverse of `to_arrays`; missing fields raise `DataError` naming `where`."""
        missing = [name for name in FIELDS if name not in arrays]
        if missing:
            raise DataError(f"{where} lacks field {missing[0]!r}")
        optional = {name: arrays[name] for name in OPTIONAL_FIELDS if name in arrays}
        return cls(**{name: arrays[name] for name in FIELDS}, **optional)

    def replace(self, **changes: Any) -> Keyframe:
        return dataclasses.replace(self, **changes)
