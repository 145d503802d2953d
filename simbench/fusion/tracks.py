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
turning off does not count); a sample that passes for two or more centerlines is ambiguous
(junctions, where lane connectors overlap) and dropped; a lane change moves the samples out of
the old lane's gate and into the new one's. Per (track, centerline, point) only the sample
nearest the point is kept, so the samples used are about one per 3 m and their deviations may
be taken as independent.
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
    gate_heading: rad."""

    sigma_lateral: float = 0.2
    gate_lateral: float = 1.0
    gate_heading: float = 0.5

    def __post_init__(self) -> None:
        check_range("fusion.tracks.sigma_lateral", self.sigma_lateral, 0.0, 10.0, lo_open=True)
        check_range("fusion.tracks.gate_lateral", self.gate_lateral, 0.0, 10.0, lo_open=True)
        check_range("fusion.tracks.gate_heading", self.gate_heading, 0.0, np.pi, lo_open=True)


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


def _normals(lines: np.ndarray) -> np.ndarray:
    """Unit left normals (C, N, 2) of lines (C, N, 2) from central differences."""
    d = np.empty_like(lines)
    d[:, 1:-1] = lines[:, 2:] - lines[:, :-2]
    d[:, 0] = lines[:, 1] - lines[:, 0]
    d[:, -1] = lines[:, -1] - lines[:, -2]
    d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
    return np.stack([-d[..., 1], d[..., 0]], -1)
