"""Vehicle tracks (and the ego's own past path) as noisy observations of the centerline they drive.

A vehicle keeps to its lane's centre up to a lateral deviation δ ~ N(0, σ_lat²) (`TrackConfig`),
so a track sample p with heading ψ on centerline c says, with the local normal n of c:
nᵀ c(t) = nᵀ p + δ at the sample's position t along c. It is snapped to the nearest of c's N
points, i (nᵀ x_i ≈ nᵀ c(t) on a locally straight line: the error is κ·Δs²/2 for Δs <= half a
point spacing, Δs ≈ 0.5 m at 10 Hz samples), and becomes the point information
Q_i += n nᵀ / σ², h_i += n nᵀ p / σ² (`simbench.fusion.product.PointInfo`): a rank-one 2 × 2
precision that fixes the lateral coordinate and says nothing along the line, which keeps the
block-low-rank form of the posterior.

Gating, per sample: the nearest position on c must lie strictly inside c (not beyond an end),
within `gate_lateral` of it and within `gate_heading` of its direction (a vehicle crossing or
turning off does not count); the point it snaps to must bend by less than `max_curvature`
(a track's centre, the midpoint of its bumpers, cuts a bend's corner by L²κ/8: 0.3 m for a
5 m car at κ = 0.1 1/m, a junction turn); a sample that passes for two or more centerlines is
ambiguous (junctions, where lane connectors overlap) and dropped; a lane change moves the
samples out of the old lane's gate and into the new one's. Per (track, centerline, point)
only the sample nearest the point is kept, so the samples used are about one per 3 m and
their deviations may be taken as independent. (Measured on `correlated` SUMO scenes, the
track centres that pass these gates lie within 1.5 cm of the centerline at the median, 0.15 m
at the 90th percentile and 0.4 m at the 95th: lane changes and stops leave a heavy tail.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simbench.config import check_range
from simbench.fusion.carry import project_points
from simbench.fusion.product import PointInfo
from simbench.geometry import wrap_angle


@dataclass(frozen=True)
class TrackConfig:
    """sigma_lateral: σ_lat, m, a vehicle's deviation from its lane centre; gate_lateral: m;
    gate_heading: rad; max_curvature: 1/m, at the centerline point a sample snaps to."""

    sigma_lateral: float = 0.2
    gate_lateral: float = 1.0
    gate_heading: float = 0.5
    max_curvature: float = 0.05

    def __post_init__(self) -> None:
        check_range("fusion.tracks.sigma_lateral", self.sigma_lateral, 0.0, 10.0, lo_open=True)
        check_range("fusion.tracks.gate_lateral", self.gate_lateral, 0.0, 10.0, lo_open=True)
        check_range("fusion.tracks.gate_heading", self.gate_heading, 0.0, np.pi, lo_open=True)
        check_range("fusion.tracks.max_curvature", self.max_curvature, 0.0, 10.0, lo_open=True)


@dataclass(frozen=True)
class TrackUse:
    """What the gating did: samples offered, ambiguous (dropped), used (after thinning)."""

    offered: int
    ambiguous: int
    used: int


def track_information(
    centerlines: np.ndarray,
    positions: np.ndarray,
    headings: np.ndarray,
    valid: np.ndarray,
    config: TrackConfig = TrackConfig(),
) -> tuple[PointInfo, TrackUse]:
    """Point information on the centerlines (C, N, 2) (ego frame, m, the current means) from
    tracks: positions (A, T, 2) m, headings (A, T) rad, valid (A, T) bool, same frame.

    Returns PointInfo (C, N) and the gating counts.
    """
    c_num, n = centerlines.shape[:2]
    info = PointInfo.zeros(c_num, n)
    pts = positions[valid].astype(np.float64)
    psi = headings[valid].astype(np.float64)
    track = np.nonzero(valid)[0]
    if c_num == 0 or len(pts) == 0:
        return info, TrackUse(len(pts), 0, 0)
    t = np.empty((c_num, len(pts)))
    ok = np.empty((c_num, len(pts)), bool)
    for c, line in enumerate(centerlines):
        tc, dist, inside = project_points(pts, line)
        seg = np.clip(np.floor(tc).astype(np.int64), 0, n - 2)
        d = line[seg + 1] - line[seg]
        dpsi = wrap_angle(psi - np.arctan2(d[:, 1], d[:, 0]))
        t[c] = tc
        ok[c] = inside & (dist <= config.gate_lateral) & (np.abs(dpsi) <= config.gate_heading)
    straight = _curvature(centerlines) <= config.max_curvature  # (C, N)
    near = np.clip(np.rint(t).astype(np.int64), 0, n - 1)
    ok &= np.take_along_axis(straight, near, 1)
    hits = ok.sum(0)
    ambiguous = int((hits > 1).sum())
    use = hits == 1
    cline = ok.argmax(0)[use]
    tu = t[cline, np.flatnonzero(use)]
    point = np.rint(tu).astype(np.int64)
    off = np.abs(tu - point)
    keys = np.stack([track[use], cline, point], 1)
    order = np.lexsort((off, keys[:, 2], keys[:, 1], keys[:, 0]))
    keys, first = keys[order], np.ones(len(order), bool)
    first[1:] = (keys[1:] != keys[:-1]).any(1)
    sel = order[first]
    cl, pi, p = cline[sel], point[sel], pts[np.flatnonzero(use)[sel]]
    normal = _normals(centerlines)[cl, pi]  # (S, 2)
    w = 1.0 / config.sigma_lateral**2
    prec = w * normal[:, :, None] * normal[:, None, :]
    np.add.at(info.precision, (cl, pi), prec)
    np.add.at(info.vector, (cl, pi), np.einsum("sab,sb->sa", prec, p))
    return info, TrackUse(len(pts), ambiguous, len(sel))


def _curvature(lines: np.ndarray) -> np.ndarray:
    """Turning angle per metre (C, N) at each point of lines (C, N, 2); 0 at the ends."""
    d = np.diff(lines, axis=1)
    h = np.maximum(np.linalg.norm(d, axis=-1), 1e-12)
    u = d / h[..., None]
    turn = np.arccos(np.clip((u[:, 1:] * u[:, :-1]).sum(-1), -1.0, 1.0))
    kappa = turn / (0.5 * (h[:, 1:] + h[:, :-1]))
    pad = np.zeros((len(lines), 1))
    return np.concatenate([pad, kappa, pad], 1)


def _normals(lines: np.ndarray) -> np.ndarray:
    """Unit left normals (C, N, 2) of lines (C, N, 2) from central differences."""
    d = np.empty_like(lines)
    d[:, 1:-1] = lines[:, 2:] - lines[:, :-2]
    d[:, 0] = lines[:, 1] - lines[:, 0]
    d[:, -1] = lines[:, -1] - lines[:, -2]
    d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
    return np.stack([-d[..., 1], d[..., 0]], -1)
