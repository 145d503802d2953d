"""Plots of road maps and patches, elements coloured by class."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import shapely
from matplotlib.patches import Polygon as MplPolygon

from simbench.geometry import ego_to_world
from simbench.roads.patch import BevRange
from simbench.roads.types import CLASS_NAMES, MapClass, RoadMap

# MapTR's conventional colours: dividers orange, crossings blue, boundaries red, centerlines green.
CLASS_COLORS = {
    MapClass.DIVIDER: "#ff7f0e",
    MapClass.PED_CROSSING: "#1f77b4",
    MapClass.BOUNDARY: "#d62728",
    MapClass.CENTERLINE: "#2ca02c",
}
CLASS_WIDTHS = {
    MapClass.DIVIDER: 1.2,
    MapClass.PED_CROSSING: 1.2,
    MapClass.BOUNDARY: 1.6,
    MapClass.CENTERLINE: 0.6,
}


def _draw_area(ax, geom) -> None:
    polys = getattr(geom, "geoms", [geom])
    for p in polys:
        if p.is_empty or not hasattr(p, "exterior"):
            continue
        ax.add_patch(
            MplPolygon(np.asarray(p.exterior.coords), closed=True, fc="#eeeeee", ec="none")
        )
        for ring in p.interiors:
            ax.add_patch(MplPolygon(np.asarray(ring.coords), closed=True, fc="white", ec="none"))


def plot_road_map(
    road_map: RoadMap,
    out: str | Path,
    ego_pose: np.ndarray | None = None,
    bev: BevRange | None = None,
    title: str | None = None,
    view: tuple[float, float, float, float] | None = None,
) -> None:
    """Write a PNG of `road_map`; with `ego_pose`, draw the BEV patch box around it.

    view: (x_min, y_min, x_max, y_max), metres, world frame: plot only this window (a crop
        of a city-sized map), with line widths for its size; default: the whole map.
    """
    x0, y0, x1, y1 = road_map.bounds() if view is None else view
    span = max(x1 - x0, y1 - y0, 1.0)
    size = 10.0
    fig, ax = plt.subplots(figsize=(size, size * max((y1 - y0) / max(x1 - x0, 1.0), 0.3)))
    _draw_area(ax, road_map.drivable_area)
    window = None if view is None else shapely.box(*view)
    for cls in MapClass:
        first = True
        for e in road_map.by_class(cls):
            # Skip what the crop cannot show: a city has tens of thousands of elements.
            if window is not None and not window.intersects(shapely.LineString(e.points)):
                continue
            ax.plot(
                e.points[:, 0],
                e.points[:, 1],
                color=CLASS_COLORS[cls],
                lw=CLASS_WIDTHS[cls] * min(1.0, 400.0 / span) + 0.3,
                label=CLASS_NAMES[cls] if first else None,
                solid_capstyle="butt",
            )
            first = False
    if ego_pose is not None:
        bev = bev or BevRange()
        corners = np.array(
            [
                [bev.x_min, bev.y_min],
                [bev.x_max, bev.y_min],
                [bev.x_max, bev.y_max],
                [bev.x_min, bev.y_max],
                [bev.x_min, bev.y_min],
            ]
        )
        world = ego_to_world(corners, np.asarray(ego_pose, float))
        ax.plot(world[:, 0], world[:, 1], "k--", lw=1.2, label="ego patch")
        ax.plot(*ego_pose[:2], "k^", ms=8)
    if view is not None:
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper right", fontsize=8, framealpha=0.8)
    ax.set_title(title or f"{road_map.source} road map")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
