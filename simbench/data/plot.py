"""Figure of one keyframe in the manner of the paper's Figure 2: ground truth, the observation,
samples of the exact noise distribution N(gt, Σ_true), and the BEV raster beside it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Polygon as PolygonPatch

from simbench.data.keyframe import Keyframe
from simbench.roads.patch import BevRange
from simbench.roads.types import CLASS_NAMES

CLASS_COLORS = ("#f28e2b", "#4e79a7", "#59a14f", "#b07aa1")  # divider, crossing, boundary, centre
NUM_SAMPLES = 20


def noise_samples(kf: Keyframe, num: int, rng: np.random.Generator) -> np.ndarray:
    """Draws gt + L ε, L Lᵀ = Σ_true, for the non-FP observed elements: (E, num, N, 2) metres,
    ego frame, in the order of `np.flatnonzero(~kf.obs_false_positive)`."""
    sel = np.flatnonzero(~kf.obs_false_positive)
    n = kf.num_points
    cov = kf.obs_cov[sel]
    # A tiny jitter keeps noise-free (zero) covariances factorable; it draws no visible noise.
    jitter = 1e-12 * np.maximum(np.trace(cov, axis1=1, axis2=2) / (2 * n), 1e-12)
    L = np.linalg.cholesky(cov + jitter[:, None, None] * np.eye(2 * n))
    eps = rng.standard_normal((len(sel), 2 * n, num))
    noise = np.swapaxes(L @ eps, 1, 2).reshape(len(sel), num, n, 2)
    return kf.gt_points[kf.obs_gt_index[sel]][:, None] + noise


def _box(center: np.ndarray, yaw: float, size: np.ndarray) -> np.ndarray:
    """Corners (4, 2) of a box, ego frame."""
    c, s = np.cos(yaw), np.sin(yaw)
    half = 0.5 * np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * size
    return center + half @ np.array([[c, s], [-s, c]])


def _xy(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame (x, y) → plot coordinates: forward up, left on the left (y axis inverted)."""
    return points[..., 1], points[..., 0]


def _style_axes(ax: Axes, bev: BevRange, title: str) -> None:
    ax.set_xlim(bev.y_max, bev.y_min)
    ax.set_ylim(bev.x_min, bev.x_max)
    ax.set_aspect("equal")
    ax.set_xlabel("y (m, left +)")
    ax.set_ylabel("x (m, forward +)")
    ax.set_title(title, fontsize=10)
    ax.tick_params(labelsize=8)


def plot_keyframe(
    kf: Keyframe, bev: BevRange, out: str | Path, rng: np.random.Generator | None = None
) -> Path:
    """Write the figure of `kf` to `out` (PNG). `rng` draws the Σ_true samples (default: a
    generator seeded by the keyframe's scene and step, so the figure is reproducible)."""
    out = Path(out)
    if rng is None:
        rng = np.random.default_rng([kf.scene_index, kf.step])
    # A bare Figure (no pyplot) renders with Agg and leaves global matplotlib state alone.
    fig = Figure(figsize=(8.6, 9.0), layout="constrained")
    ax_map, ax_raster = fig.subplots(1, 2)

    # Agents: boxes at the current step, 2 s history and 3 s future.
    for a in range(len(kf.agents_type)):
        cur = kf.agents_history[a, -1]
        is_ego = a == kf.ego_agent_index
        corners = _box(cur[:2], float(cur[2]), kf.agents_size[a])
        ax_map.add_patch(
            PolygonPatch(
                np.stack(_xy(corners), -1),
                closed=True,
                facecolor="#e15759" if is_ego else "#bab0ac",
                edgecolor="#7f1d1d" if is_ego else "#6b6b6b",
                alpha=0.9 if is_ego else 0.6,
                lw=0.8,
                zorder=4,
            )
        )
        hist = kf.agents_history[a, kf.agents_history_valid[a], :2]
        fut = kf.agents_future[a, kf.agents_future_valid[a], :2]
        ax_map.plot(*_xy(hist), color="#6b6b6b", lw=0.8, alpha=0.7, zorder=3)
        ax_map.plot(*_xy(fut), color="#6b6b6b", lw=0.8, ls=":", alpha=0.7, zorder=3)

    # Ground truth: thick, pale, above the samples.
    for k in range(len(kf.gt_classes)):
        color = CLASS_COLORS[int(kf.gt_classes[k])]
        ax_map.plot(
            *_xy(kf.gt_points[k]),
            color=color,
            lw=4.5,
            alpha=0.45,
            zorder=2.5,
            solid_capstyle="round",
        )

    # Samples of N(gt, Σ_true): thin lines around the truth.
    real = np.flatnonzero(~kf.obs_false_positive)
    samples = noise_samples(kf, NUM_SAMPLES, rng)
    for e, m in enumerate(real):
        color = CLASS_COLORS[int(kf.gt_classes[kf.obs_gt_index[m]])]
        for s in samples[e]:
            ax_map.plot(*_xy(s), color=color, lw=0.35, alpha=0.35, zorder=2)

    # The observation: its visible points solid with markers, hidden ones dotted.
    for m in range(len(kf.obs_classes)):
        color = CLASS_COLORS[int(kf.obs_classes[m])]
        pts, vis = kf.obs_points[m], kf.obs_visible[m]
        fp = bool(kf.obs_false_positive[m])
        ax_map.plot(*_xy(pts), color=color, lw=0.8, ls=":", alpha=0.8, zorder=5)
        runs = np.flatnonzero(np.diff(np.r_[False, vis, False].astype(np.int8)))
        for a, b in zip(runs[::2], runs[1::2]):
            ax_map.plot(
                *_xy(pts[a:b]),
                color="black" if fp else color,
                lw=1.3,
                ls="--" if fp else "-",
                marker=".",
                ms=3.0,
                zorder=6,
            )

    handles = [Line2D([], [], color=c, lw=3, label=n) for c, n in zip(CLASS_COLORS, CLASS_NAMES)]
    handles += [
        Line2D([], [], color="gray", lw=4.5, alpha=0.45, label="ground truth"),
        Line2D([], [], color="gray", lw=1.3, marker=".", label="observation"),
        Line2D([], [], color="gray", lw=0.4, alpha=0.6, label=f"{NUM_SAMPLES} draws of Σ_true"),
        Line2D([], [], color="black", lw=1.3, ls="--", label="false positive"),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncol=4, fontsize=8, frameon=False)
    n_fp = int(kf.obs_false_positive.sum())
    _style_axes(
        ax_map,
        bev,
        f"frame {kf.frame_id}  t = {kf.time:.1f} s\n"
        f"{len(kf.gt_classes)} GT, {len(kf.obs_classes)} observed ({n_fp} FP)",
    )

    # The raster: class channels in their colours over the visibility mask.
    raster = kf.raster.astype(np.float32) / 255.0
    rgb = np.ones((*raster.shape[1:], 3), np.float32)
    if raster.shape[0] > len(CLASS_COLORS):
        rgb *= (0.55 + 0.45 * raster[len(CLASS_COLORS)])[..., None]  # shadowed: darker
    for c, color in enumerate(CLASS_COLORS[: raster.shape[0]]):
        rgba = np.array(to_rgb(color), np.float32)
        alpha = raster[c][..., None]
        rgb = rgb * (1 - alpha) + rgba * alpha
    ax_raster.imshow(
        rgb, extent=(bev.y_max, bev.y_min, bev.x_min, bev.x_max), interpolation="nearest"
    )
    h, w = raster.shape[1:]
    _style_axes(ax_raster, bev, f"BEV raster ({raster.shape[0]} × {h} × {w})")
    fig.savefig(out, dpi=130)
    return out
