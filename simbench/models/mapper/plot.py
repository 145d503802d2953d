"""Figure of mapper predictions with samples, several runs side by side (the paper's Fig. 2).

Each panel shows one run on the same keyframe: the sensor raster in grey, the GT polylines
dashed black, every detection above the score threshold as its mean polyline coloured by
class plus thin sampled polylines drawn from the head's distribution. Forward is up, left is
left (ego frame x up, y to the left).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from simbench.data.torch_dataset import collate_keyframes
from simbench.models.mapper.model import Mapper, MapperOutput
from simbench.roads.types import CLASS_NAMES

CLASS_COLORS = ("tab:orange", "tab:blue", "tab:red", "tab:green")


def plot_predictions(
    runs: Sequence[tuple[str, Mapper]],
    keyframe,
    out: str | Path,
    samples: int = 20,
    threshold: float = 0.3,
    seed: int = 0,
) -> None:
    """Save a PNG with one panel per (label, model) in `runs` for `keyframe`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    batch = collate_keyframes([keyframe])
    fig, axes = plt.subplots(1, len(runs), figsize=(4.2 * len(runs), 7.5), squeeze=False)
    for ax, (label, model) in zip(axes[0], runs):
        bev = model.cfg.bev
        with torch.no_grad():
            o = model.forward_batch(batch, every_layer=False)[-1]
        raster = batch["raster"][0, :4].amax(0).numpy()
        # Raster rows run from x_max down, columns from y_max rightwards: forward up, left left.
        ax.imshow(
            raster,
            cmap="Greys",
            vmin=0,
            vmax=3,
            extent=(bev.y_max, bev.y_min, bev.x_min, bev.x_max),
            origin="upper",
        )
        gt = batch["gt_points"][0][batch["gt_mask"][0]].numpy()
        for pts in gt:
            ax.plot(pts[:, 1], pts[:, 0], "k--", lw=1.0)
        scores, classes = o.logits[0].sigmoid().max(-1)
        keep = torch.nonzero(scores >= threshold, as_tuple=True)[0]
        if len(keep):
            sel = MapperOutput(
                o.logits[0, keep], o.points_norm[0, keep], o.points[0, keep], o.extra[0, keep]
            )
            dist = model.distribution(sel)
            draws = dist.sample(samples, torch.Generator().manual_seed(seed))
            draws = draws.reshape(samples, len(keep), -1, 2).numpy()
            for j, q in enumerate(keep.tolist()):
                color = CLASS_COLORS[int(classes[q]) % len(CLASS_COLORS)]
                for s in range(samples):
                    ax.plot(draws[s, j, :, 1], draws[s, j, :, 0], color=color, lw=0.5, alpha=0.25)
                mean = o.points[0, q].numpy()
                ax.plot(mean[:, 1], mean[:, 0], color=color, lw=1.8)
        ax.set_xlim(bev.y_max, bev.y_min)
        ax.set_ylim(bev.x_min, bev.x_max)
        ax.set_aspect("equal")
        ax.set_title(f"{label} ({model.cfg.head})", fontsize=9)
        ax.set_xlabel("y (m, left)")
        ax.set_ylabel("x (m, forward)")
    handles = [
        plt.Line2D([], [], color=c, lw=2, label=n) for c, n in zip(CLASS_COLORS, CLASS_NAMES)
    ]
    handles.append(plt.Line2D([], [], color="k", ls="--", label="GT"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    fig.savefig(out, dpi=120)
    plt.close(fig)


__all__ = ["plot_predictions"]
