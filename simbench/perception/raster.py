"""The BEV sensor raster: an `Observation` drawn as a (C, H, W) uint8 image, C = 5 or 6.

Channels: 0–3 one per `MapClass` (divider, ped_crossing, boundary, centerline), the visible
segments of each element drawn as lines; 4 the visibility mask (inside the BEV, within the
perception range and not shadowed by an occluder); 5, only when the observation carries a
return strength (``[noise.cue]``), the cue: the same visible segments of every class drawn
with intensity round(255 · strength), each segment at the mean strength of its two end points
(where lines overlap, the element drawn last wins; 0 off the lines).

Orientation (forward is up, left is left): row 0 is the front edge x = x_max, rows go
backwards in x; column 0 is the left edge y = y_max, columns go rightwards (decreasing y).
Pixel (r, c) covers x ∈ [x_max − (r+1)·res, x_max − r·res], y ∈ [y_max − (c+1)·res,
y_max − c·res]. The default 60 m × 30 m patch at 0.3 m gives H = 200, W = 100.
Drawing uses PIL's C rasteriser.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from simbench.config import check_range
from simbench.errors import ConfigError
from simbench.perception.config import NUM_CLASSES, NoiseConfig
from simbench.perception.observation import Observation
from simbench.perception.visibility import shadow_polygons
from simbench.roads.patch import BevRange

NUM_CHANNELS = NUM_CLASSES + 1
"""Channels of a raster without the cue (the classes and the visibility mask)."""
VISIBILITY_CHANNEL = NUM_CLASSES
CUE_CHANNEL = NUM_CLASSES + 1


def raster_channels(noise: NoiseConfig) -> int:
    """Channels of the rasters of observations made under `noise`: 5, or 6 with the cue."""
    return NUM_CHANNELS + int(noise.cue.enabled)


def raster_shape(bev: BevRange, resolution: float = 0.3) -> tuple[int, int]:
    """(H, W) pixels of the raster of `bev` at `resolution` metres per pixel."""
    check_range("raster resolution", resolution, 0.0, 100.0, lo_open=True)
    length, width = bev.size
    return max(1, round(length / resolution)), max(1, round(width / resolution))


def to_pixels(points: np.ndarray, bev: BevRange, resolution: float = 0.3) -> np.ndarray:
    """Ego-frame points (..., 2) metres -> continuous pixel coordinates (..., 2) as (col, row),
    PIL's (x, y); pixel (r, c) spans [r, r+1) × [c, c+1). PIL truncates coordinates to
    integers, so a point is drawn in the pixel that contains it."""
    col = (bev.y_max - points[..., 1]) / resolution
    row = (bev.x_max - points[..., 0]) / resolution
    return np.stack([col, row], -1)


def rasterize(
    obs: Observation, bev: BevRange, resolution: float = 0.3, line_width: int = 2
) -> np.ndarray:
    """Draw `obs` into a (C, H, W) uint8 raster, see the module docstring: C = 5 (values 0
    or 255), or 6 when `obs.strength` is given (the cue channel, 0–255).

    Only visible points are drawn: consecutive visible points are joined, an isolated
    visible point becomes a dot of `line_width` pixels.
    """
    h, w = raster_shape(bev, resolution)
    if isinstance(line_width, bool) or not isinstance(line_width, int) or line_width < 1:
        raise ConfigError(f"line_width must be a positive integer, got {line_width!r}")
    layers = [Image.new("L", (w, h), 0) for _ in range(NUM_CLASSES)]
    draws = [ImageDraw.Draw(layer) for layer in layers]
    pix = to_pixels(obs.points, bev, resolution)
    radius = 0.5 * (line_width - 1)
    # Runs of consecutive visible points, for every element at once: (element, start, end).
    padded = np.zeros((len(obs), obs.num_points + 2), np.int8)
    padded[:, 1:-1] = obs.visible
    flips = np.diff(padded, axis=1)
    elem, start = np.nonzero(flips == 1)
    _, end = np.nonzero(flips == -1)
    classes = obs.classes[elem].tolist()
    for k, a, b, cls in zip(elem.tolist(), start.tolist(), end.tolist(), classes):
        if b - a == 1:
            u, v = pix[k, a]
            draws[cls].ellipse((u - radius, v - radius, u + radius, v + radius), fill=255)
        else:
            draws[cls].line(pix[k, a:b].ravel().tolist(), fill=255, width=line_width, joint="curve")
    runs = list(zip(elem.tolist(), start.tolist(), end.tolist()))
    channels = NUM_CHANNELS if obs.strength is None else NUM_CHANNELS + 1
    out = np.empty((channels, h, w), np.uint8)
    for c, layer in enumerate(layers):
        out[c] = np.asarray(layer)
    out[VISIBILITY_CHANNEL] = visibility_mask(obs, bev, resolution)
    if obs.strength is not None:
        out[CUE_CHANNEL] = _cue(obs, pix, runs, (h, w), line_width)
    return out


def _cue(
    obs: Observation,
    pix: np.ndarray,
    runs: list[tuple[int, int, int]],
    shape: tuple[int, int],
    line_width: int,
) -> np.ndarray:
    """(H, W) uint8, the visible runs (element, start, end) drawn at their return strength."""
    h, w = shape
    layer = Image.new("L", (w, h), 0)
    draw = ImageDraw.Draw(layer)
    radius = 0.5 * (line_width - 1)
    strength = np.clip(obs.strength, 0.0, 1.0)
    level = np.rint(255.0 * strength).astype(np.int64).tolist()
    seg = np.rint(127.5 * (strength[:, 1:] + strength[:, :-1])).astype(np.int64).tolist()
    pts = pix.tolist()
    for k, a, b in runs:
        if b - a == 1:
            u, v = pts[k][a]
            draw.ellipse((u - radius, v - radius, u + radius, v + radius), fill=level[k][a])
            continue
        line, fills = pts[k], seg[k]
        for i in range(a, b - 1):
            draw.line((*line[i], *line[i + 1]), fill=fills[i], width=line_width)
    return np.asarray(layer)


def visibility_mask(obs: Observation, bev: BevRange, resolution: float = 0.3) -> np.ndarray:
    """(H, W) uint8, 255 where the BEV is within `obs.range_limit` and not occluded."""
    h, w = raster_shape(bev, resolution)
    if obs.range_limit >= bev.radius:
        mask = Image.new("L", (w, h), 255)
    else:
        mask = Image.new("L", (w, h), 0)
        r = obs.range_limit
        (u0, v0), (u1, v1) = to_pixels(np.array([[r, r], [-r, -r]]), bev, resolution)
        ImageDraw.Draw(mask).ellipse((u0, v0, u1, v1), fill=255)
    if len(obs.occluders):
        draw = ImageDraw.Draw(mask)
        for poly in shadow_polygons(obs.occluders, far=2.0 * bev.radius):
            draw.polygon(to_pixels(poly, bev, resolution).ravel().tolist(), fill=0)
    return np.asarray(mask)
