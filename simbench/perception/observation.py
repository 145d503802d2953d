"""The corruptor's output: perceived map elements with the exact covariance of their noise."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from simbench.errors import DataError

_OPTIONAL = ("law", "strength")


@dataclass(frozen=True, eq=False)
class Observation:
    """What the simulated perception stack saw in one frame.

    M elements (kept ground-truth elements first, in patch order, then false positives),
    N points each, coordinates flattened as (x1, y1, …, xN, yN) wherever a 2N axis appears.

    classes: (M,) int64, `MapClass` values after class confusion.
    points: (M, N, 2) float64, metres, ego frame; the noisy points at the N ground-truth
        samples (all N are returned; `visible` says which were seen).
    visible: (M, N) bool; False beyond the range limit, behind an occluder or cut off by
        truncation. Every element has at least one visible point.
    false_positive: (M,) bool.
    gt_index: (M,) int64, index into the `MapPatch` elements, −1 for false positives.
    closed: (M,) bool, whether the element is a ring (its point N−1 repeats point 0).
    cov: (M, 2N, 2N) float64, m², the exact covariance Σ_true of the Gaussian noise applied
        to each element (white + along-line + rigid), including the along-line nugget.
    rigid_jacobian: (M, 2N, 3) float64, J = ∂points/∂(yaw, x, y) at the ground-truth points;
        the rigid error is shared, so Cov(noise_k, noise_l) = J_k S J_lᵀ for k ≠ l.
    rigid_cov: (3, 3) float64, S, covariance of (yaw rad, x m, y m); zero when rigid is off.
    ego_pose: (3,) float64, (x, y, yaw) of the ego in the world frame.
    range_limit: metres, the perception range used for `visible`.
    occluders: (A, 5) float64, the agent boxes [x, y, yaw, length, width] (ego frame) that
        occluded the view; (0, 5) when occlusion is off.
    law: (M, 4) float64 or None, the noise law each element was perceived under
        (`simbench.perception.law.LAW_COLUMNS`: amplitude, ℓ m, σ_w m, miss_prob0); only
        with varied conditions (``[noise.vary]``). Ground truth about the noise, like `cov`:
        never an input of a mapper.
    strength: (M, N) float64 in (0, 1] or None, each point's return strength (the sensor's
        cue, ``[noise.cue]``), drawn into the raster's cue channel.

    The exactness contract covers the Gaussian part only: for a kept ground-truth element k,
    points[k] − patch.points[gt_index[k]] ~ N(0, cov[k]) exactly. Range limit, occlusion,
    misses, truncation, false positives and class confusion are not described by `cov`.
    """

    classes: np.ndarray
    points: np.ndarray
    visible: np.ndarray
    false_positive: np.ndarray
    gt_index: np.ndarray
    closed: np.ndarray
    cov: np.ndarray
    rigid_jacobian: np.ndarray
    rigid_cov: np.ndarray
    ego_pose: np.ndarray
    range_limit: float
    occluders: np.ndarray
    law: np.ndarray | None = None
    strength: np.ndarray | None = None

    def __post_init__(self) -> None:
        m, n = self.points.shape[:2] if self.points.ndim == 3 else (-1, -1)
        expected = {
            "classes": (m,),
            "points": (m, n, 2),
            "visible": (m, n),
            "false_positive": (m,),
            "gt_index": (m,),
            "closed": (m,),
            "cov": (m, 2 * n, 2 * n),
            "rigid_jacobian": (m, 2 * n, 3),
            "rigid_cov": (3, 3),
            "ego_pose": (3,),
        }
        if self.law is not None:
            expected["law"] = (m, 4)
        if self.strength is not None:
            expected["strength"] = (m, n)
        for name, shape in expected.items():
            got = np.shape(getattr(self, name))
            if got != shape:
                raise DataError(f"observation.{name} must have shape {shape}, got {got}")
        if np.ndim(self.occluders) != 2 or np.shape(self.occluders)[1] != 5:
            raise DataError(
                f"observation.occluders must have shape (A, 5), got {np.shape(self.occluders)}"
            )

    def __len__(self) -> int:
        return len(self.classes)

    @property
    def num_points(self) -> int:
        return self.points.shape[1]

    def cross_cov(self, k: int, l: int) -> np.ndarray:
        """(2N, 2N) covariance between the noise of elements k and l (k ≠ l: rigid part only)."""
        if k == l:
            return self.cov[k]
        return self.rigid_jacobian[k] @ self.rigid_cov @ self.rigid_jacobian[l].T

    # --- persistence: plain numpy arrays, no pickle -------------------------------------
    def to_arrays(self, prefix: str = "obs/") -> dict[str, np.ndarray]:
        """Every field as a numpy array under `prefix` + field name (`range_limit` as (1,));
        the optional `law` and `strength` only when present."""
        out = {
            f"{prefix}{f.name}": np.asarray(getattr(self, f.name))
            for f in fields(self)
            if getattr(self, f.name) is not None
        }
        out[f"{prefix}range_limit"] = np.array([self.range_limit], np.float64)
        return out

    @classmethod
    def from_arrays(cls, arrays: Any, prefix: str = "obs/") -> Observation:
        """Inverse of `to_arrays`; `arrays` is any mapping (dict, loaded npz)."""
        kwargs: dict[str, Any] = {}
        for f in fields(cls):
            key = f"{prefix}{f.name}"
            if key not in arrays:
                if f.name in _OPTIONAL:
                    continue
                raise DataError(f"observation arrays lack {key!r}")
            kwargs[f.name] = np.asarray(arrays[key])
        kwargs["range_limit"] = float(kwargs["range_limit"].reshape(-1)[0])
        dtypes = {
            "classes": np.int64,
            "gt_index": np.int64,
            "visible": bool,
            "false_positive": bool,
            "closed": bool,
        }
        for name, dtype in dtypes.items():
            kwargs[name] = kwargs[name].astype(dtype, copy=False)
        return cls(**kwargs)
