"""The single knob ℓ: mean correlation of neighbouring points' noise as ℓ sweeps 0 → 30 m.

Uses the along-line and white components of the `correlated` preset (rigid and temporal off,
so the along-line GP is the only source of correlation) on patches of the synthetic junction
map of `simbench.perception.demo`. For each ℓ it reports the mean, over elements and
neighbour pairs (i, i+1), of the correlation of the noise normal to the line, both from the
returned Σ_true ("true") and measured from the applied noise ("empirical").

    python benchmarks/correlation_knob.py [--frames 200]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from simbench.config import from_dict
from simbench.perception import Corruptor, NoiseConfig
from simbench.perception.demo import grid_road_map
from simbench.roads import BevRange, PatchExtractor
from simbench.scenario import load_scenario

LENGTH_SCALES = (0.0, 2.0, 5.0, 10.0, 30.0)


def normals(points: np.ndarray) -> np.ndarray:
    """Unit left normals of lines (M, N, 2) at their points: (M, N, 2)."""
    d = np.gradient(points, axis=1)
    d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
    return np.stack([-d[..., 1], d[..., 0]], -1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    args = parser.parse_args()
    noise = load_scenario("correlated").noise
    road = grid_road_map(num_junctions=2)
    bev = BevRange()
    n = 20
    extractor = PatchExtractor(road, bev, n)
    poses = [np.array([x, -1.75, yaw]) for x, yaw in [(0, 0), (40, 0.3), (100, -0.2), (60, 3.1)]]
    patches = [extractor.extract(p) for p in poses]
    spacing = np.concatenate(
        [np.linalg.norm(np.diff(p.points, axis=1), axis=-1).mean(1) for p in patches]
    )
    true_corr, emp_corr = [], []
    for ell in LENGTH_SCALES:
        table = {
            "white": noise["white"],
            "along_line": {**noise["along_line"], "length_scale": ell},
            "rigid": {"enabled": False},
            "temporal": {"enabled": False},
        }
        corruptor = Corruptor(from_dict(NoiseConfig, table, "noise"), n, bev)
        rng = np.random.default_rng(0)
        corruptor.reset(rng, road)
        t_vals, a, b = [], [], []
        for frame in range(args.frames):
            patch = patches[frame % len(patches)]
            obs = corruptor.corrupt(patch, rng)
            gt = patch.points[obs.gt_index]
            nrm = normals(gt)  # (M, N, 2)
            # Normal components: e_n = nᵀ e; Var and Cov from the 2 × 2 blocks of Σ_true.
            e_n = ((obs.points - gt) * nrm).sum(-1)
            blocks = obs.cov.reshape(len(obs), n, 2, n, 2).transpose(0, 1, 3, 2, 4)
            i, j = np.arange(n - 1), np.arange(n)
            c_ij = np.einsum("mia,miab,mib->mi", nrm[:, i], blocks[:, i, i + 1], nrm[:, i + 1])
            v_i = np.einsum("mia,miab,mib->mi", nrm, blocks[:, j, j], nrm)
            if frame < len(patches):
                t_vals.append((c_ij / np.sqrt(v_i[:, :-1] * v_i[:, 1:])).ravel())
            sd = np.sqrt(v_i)
            a.append((e_n[:, :-1] / sd[:, :-1]).ravel())
            b.append((e_n[:, 1:] / sd[:, 1:]).ravel())
        true_corr.append(float(np.concatenate(t_vals).mean()))
        a_all, b_all = np.concatenate(a), np.concatenate(b)
        emp_corr.append(float(np.corrcoef(a_all, b_all)[0, 1]))
    out = {
        "length_scale_m": list(LENGTH_SCALES),
        "neighbour_corr_true": [round(c, 4) for c in true_corr],
        "neighbour_corr_empirical": [round(c, 4) for c in emp_corr],
        "monotonic": bool(np.all(np.diff(true_corr) > 0) and np.all(np.diff(emp_corr) > 0)),
        "mean_point_spacing_m": round(float(spacing.mean()), 3),
        "frames": args.frames,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
