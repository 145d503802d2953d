"""Side measurements of the fusion table: how far its building blocks can be trusted on the
dataset at hand (association, the rebuilt Σ_true, the interpolation model)."""

from __future__ import annotations

import numpy as np

from simbench.fusion.associate import associate
from simbench.fusion.carry import interpolation_rows, rigid_map, sagitta_bound
from simbench.fusion.table_data import Scene, geometry_of, seen_rows
from simbench.fusion.temporal import ar1_joint_covariance
from simbench.perception.config import NoiseConfig


def smooth_at(pos: np.ndarray, bound: np.ndarray, tol: float) -> np.ndarray:
    """Positions (M,) whose interpolation segment is within `tol` of the line (or on a point)."""
    seg = np.clip(np.floor(pos).astype(np.int64), 0, len(bound) - 1)
    return (bound[seg] <= tol) | (np.abs(pos - np.rint(pos)) < 1e-6)


class Checks:
    """Side measurements: does `associate` (on the observations' means, carried) agree with the
    ground-truth links; how closely the rebuilt single-frame Σ_true matches the stored one
    (relative to its largest entry: the worst, and the fraction of elements off by > 1 %; on
    `correlated` 1.3 %, crossings and boundaries where the arclength rebuilt from the samples is
    not the corruptor's: `Corruptor._arclength` gives an open piece of a world ring that crosses
    the ring's start `linspace(loc0, loc1)` the long way round); the RMS of the
    linear-interpolation model on the ground truth (a previous frame's GT points against the
    current GT interpolated at their arclength: the model error of entering earlier frames, m).
    """

    def __init__(self, interp_tol: float) -> None:
        self.interp_tol = interp_tol
        self.dropped = 0
        self.agree = self.pairs = 0
        self.rebuilt_err = 0.0
        self.rebuilt_n = self.rebuilt_bad = 0
        self.interp_sq = 0.0
        self.interp_n = 0

    def scene(self, scene: Scene, noise: NoiseConfig) -> None:
        kfs = scene.keyframes
        for t, kf in enumerate(kfs):
            rows = seen_rows(kf)
            pieces = np.asarray(kf.obs_gt_index)[rows]
            pose = np.asarray(kf.ego_pose, np.float64)
            if t % 5 == 0:
                for r, k in zip(rows, pieces):
                    geom = geometry_of(scene, t, int(k))
                    rebuilt = ar1_joint_covariance([geom], noise, pose)
                    stored = np.asarray(kf.obs_cov[r], np.float64)
                    err = np.abs(rebuilt - stored).max() / np.abs(stored).max()
                    self.rebuilt_err = max(self.rebuilt_err, float(err))
                    self.rebuilt_n += 1
                    self.rebuilt_bad += int(err > 1e-2)
            if t == 0:
                continue
            a = kfs[t - 1]
            rows_a = seen_rows(a)
            m, shift = rigid_map(np.asarray(a.ego_pose), pose)
            prev_pts = np.asarray(a.obs_points, np.float64)[rows_a] @ m + shift
            found = associate(
                prev_pts,
                np.asarray(a.obs_classes)[rows_a],
                np.asarray(kf.obs_points, np.float64)[rows],
                np.asarray(kf.obs_classes)[rows],
            )
            pieces_a = np.asarray(a.obs_gt_index)[rows_a]
            for i, k in enumerate(pieces):
                link = int(scene.prev[t][k])
                truth = np.flatnonzero(pieces_a == link) if link >= 0 else np.zeros(0, int)
                want = int(truth[0]) if len(truth) else -1
                self.agree += int(found[i] == want)
                self.pairs += 1
                if link < 0 or bool(kf.gt_closed[k]):
                    continue
                s_t, s_a = scene.s[t][k], scene.s[t - 1][link]
                inside = (s_a >= s_t[0]) & (s_a <= s_t[-1])
                gt_t = np.asarray(kf.gt_points[k], np.float64)
                pos = np.interp(s_a, s_t, np.arange(len(s_t)))
                smooth = smooth_at(pos, sagitta_bound(gt_t), self.interp_tol)
                self.dropped += int((inside & ~smooth).sum())
                inside &= smooth
                gt_a = np.asarray(a.gt_points[link], np.float64)[inside] @ m + shift
                pos = np.interp(s_a[inside], s_t, np.arange(len(s_t)))
                h = interpolation_rows(pos[None], np.ones((1, len(pos)), bool), len(s_t))[0]
                self.interp_sq += float(((h @ gt_t.ravel() - gt_a.ravel()) ** 2).sum())
                self.interp_n += int(inside.sum())

    def summary(self) -> dict[str, object]:
        return {
            "association_agreement": round(self.agree / max(self.pairs, 1), 5),
            "association_pairs": self.pairs,
            "rebuilt_sigma_true_max_rel_err": float(f"{self.rebuilt_err:.3g}"),
            "rebuilt_sigma_true_off_by_1pct": round(self.rebuilt_bad / max(self.rebuilt_n, 1), 5),
            "interpolation_model_rms_m": float(
                f"{np.sqrt(self.interp_sq / max(self.interp_n, 1)):.3g}"
            ),
            "interpolation_points_dropped": round(
                self.dropped / max(self.dropped + self.interp_n, 1), 5
            ),
        }
