"""Keyframes of a generated dataset, prepared for the fusion table: scenes, the same world element
across frames, its arclength, and the laws under test (each a source of per-element estimates).

Fusion sits below `simbench.data` in the layers, so it reads keyframes through `KeyframeLike`
(the fields of `simbench.data.keyframe.Keyframe` it uses); the caller opens the dataset.

A keyframe stores ground-truth pieces (clipped to the patch, resampled) but not which world
element each came from, so `piece_links` finds it again: a piece of keyframe t continues a piece
of keyframe t − 1 when both have the same class and the points of one lie on the other (world
frame, within `LINK_TOLERANCE`, the pieces being samples of one world line) over at least two
points. Arclength along a world element is rebuilt from the pieces' point spacing (`_chords`) and
chained from frame to frame by the positions of the overlapping points; the fusion table
reports how closely the Σ_true rebuilt from it matches the stored one.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from simbench.errors import ConfigError
from simbench.fusion.carry import project_points
from simbench.fusion.laws import Gaussian, det_law, full_law, iid_law, take
from simbench.fusion.temporal import FrameGeometry
from simbench.geometry import ego_to_world

LINK_TOLERANCE = 0.1  # metres


class KeyframeLike(Protocol):
    """The keyframe fields the fusion table reads (see `simbench.data.keyframe.Keyframe`)."""

    scene_index: int
    step: int
    ego_pose: np.ndarray
    gt_classes: np.ndarray
    gt_points: np.ndarray
    gt_closed: np.ndarray
    obs_classes: np.ndarray
    obs_points: np.ndarray
    obs_visible: np.ndarray
    obs_gt_index: np.ndarray
    obs_cov: np.ndarray
    obs_rigid_jacobian: np.ndarray
    obs_rigid_cov: np.ndarray
    agents_history: np.ndarray
    agents_history_valid: np.ndarray


@dataclass(frozen=True, eq=False)
class Scene:
    """One scene's keyframes in order. prev[t]: (K_t,) the piece of keyframe t − 1 each piece
    continues (−1: none); s[t]: (K_t, N) arclength of its points, m, along the world element
    (origin shared along a chain of linked pieces)."""

    keyframes: list[KeyframeLike]
    prev: list[np.ndarray]
    s: list[np.ndarray]


def split_scenes(keyframes: Iterable[KeyframeLike]) -> list[Scene]:
    """Group keyframes by scene (in step order) and link their pieces."""
    groups: dict[int, list[KeyframeLike]] = {}
    for kf in keyframes:
        groups.setdefault(int(kf.scene_index), []).append(kf)
    out = []
    for key in sorted(groups):
        kfs = sorted(groups[key], key=lambda k: int(k.step))
        prev, arc = [np.full(len(kfs[0].gt_classes), -1, np.int64)], [_chords(kfs[0].gt_points)]
        for a, b in itertools.pairwise(kfs):
            link, s = piece_links(a, b, arc[-1])
            prev.append(link)
            arc.append(s)
        out.append(Scene(kfs, prev, arc))
    return out


def world_points(kf: KeyframeLike) -> np.ndarray:
    """GT pieces of `kf` in the world frame, (K, N, 2) m."""
    return ego_to_world(np.asarray(kf.gt_points, np.float64), np.asarray(kf.ego_pose))


def piece_links(a: KeyframeLike, b: KeyframeLike, s_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For the pieces of `b`: the piece of `a` each continues (K_b,) and their arclengths (K_b, N)
    continuing `s_a` (K_a, N); unlinked pieces start at their own first point."""
    wa, wb = world_points(a), world_points(b)
    s_b = _chords(b.gt_points)
    link = np.full(len(wb), -1, np.int64)
    score = np.zeros((len(wb), len(wa)))
    offset = np.zeros((len(wb), len(wa)))
    for i, pb in enumerate(wb):
        for j in np.flatnonzero(a.gt_classes == b.gt_classes[i]):
            if bool(a.gt_closed[j]) != bool(b.gt_closed[i]):
                continue
            t, dist, inside = project_points(pb, wa[j])
            on = inside & (dist < LINK_TOLERANCE)
            if on.sum() < 2:
                continue
            ds = np.diff(t[on])
            if len(ds) and (ds < 0).mean() > 0.5:  # the same line the other way round
                continue
            pos = np.interp(t[on], np.arange(len(s_a[j])), s_a[j])
            score[i, j] = on.sum()
            offset[i, j] = float(np.median(pos - s_b[i][on]))
    while score.max(initial=0.0) > 0:
        i, j = np.unravel_index(score.argmax(), score.shape)
        link[i] = j
        s_b[i] = s_b[i] + offset[i, j]
        score[i, :] = 0.0
        score[:, j] = 0.0
    return link, s_b


def _chords(points: np.ndarray) -> np.ndarray:
    """(K, N) arclength of pieces (K, N, 2) from their first point: i·Δ, Δ the median chord.

    Patch pieces are resampled equally spaced in world arclength, so the spacing is one Δ per
    piece; the median chord is that Δ wherever at least half the segments are straight (a
    chord across a corner is shorter than the arc it spans)."""
    seg = np.linalg.norm(np.diff(np.asarray(points, np.float64), axis=1), axis=-1)
    step = np.median(seg, axis=1, keepdims=True) if seg.shape[1] else np.zeros((len(seg), 1))
    return step * np.arange(seg.shape[1] + 1)


# --- the laws under test -------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Estimates:
    """One keyframe's estimates: gt_index (M,) the GT piece each estimates; law (M elements),
    ego frame, its points in the GT piece's point order (align a mapper's output first)."""

    gt_index: np.ndarray
    law: Gaussian


LawSource = Callable[[KeyframeLike], Estimates]
TEMPORAL = ("exact", "independent", "ess")


@dataclass(frozen=True)
class LawSpec:
    """A row group of the table: `source` gives the estimates, `temporal` how frames combine:
    "exact" (the corruptor's AR(1) joint law; the observation with Σ_true only), "independent",
    or "ess" (inflated by γ(F, ρ)). `scene`: also report the rigid scene coupling (Σ_true)."""

    name: str
    source: LawSource
    temporal: str
    scene: bool = False

    def __post_init__(self) -> None:
        if self.temporal not in TEMPORAL:
            raise ConfigError(f"LawSpec {self.name}: temporal must be one of {TEMPORAL}")


def seen_rows(kf: KeyframeLike) -> np.ndarray:
    """Observation rows of real elements seen in full (the rows every law estimates)."""
    return np.flatnonzero((np.asarray(kf.obs_gt_index) >= 0) & np.asarray(kf.obs_visible).all(1))


def observation_source(kind: str, det_sigma: float | None = None) -> LawSource:
    """The observation itself with Σ_true ("sigma_true"), diag Σ_true ("diag") or a stated
    isotropic σ ("det", `det_sigma` m)."""
    if kind not in ("sigma_true", "diag", "det"):
        raise ConfigError(f"observation_source: unknown kind {kind!r}")
    if kind == "det" and not (det_sigma and det_sigma > 0):
        raise ConfigError("observation_source: det needs det_sigma > 0 m")

    def source(kf: KeyframeLike) -> Estimates:
        rows = seen_rows(kf)
        pts = np.asarray(kf.obs_points, np.float64)[rows]
        cov = np.asarray(kf.obs_cov, np.float64)[rows]
        if kind == "sigma_true":
            law: Gaussian = full_law(pts, cov)
        elif kind == "diag":
            law = iid_law(pts, np.diagonal(cov, axis1=1, axis2=2))
        else:
            law = det_law(pts, float(det_sigma))
        return Estimates(np.asarray(kf.obs_gt_index)[rows], law)

    return source


def default_laws(det_sigma: float) -> list[LawSpec]:
    """Σ_true exact, Σ_true fused as independent frames, diag Σ_true (ESS and independent), det."""
    return [
        LawSpec("sigma_true", observation_source("sigma_true"), "exact", scene=True),
        LawSpec("sigma_true_indep", observation_source("sigma_true"), "independent"),
        LawSpec("diag", observation_source("diag"), "ess"),
        LawSpec("diag_indep", observation_source("diag"), "independent"),
        LawSpec("det", observation_source("det", det_sigma), "ess"),
    ]


def rms_sigma(keyframes: Sequence[KeyframeLike]) -> float:
    """√(mean of diag Σ_true) over the seen elements: the det law's stated σ, m."""
    total, count = 0.0, 0
    for kf in keyframes:
        rows = seen_rows(kf)
        diag = np.diagonal(np.asarray(kf.obs_cov)[rows], axis1=1, axis2=2)
        total += float(diag.sum())
        count += diag.size
    if count == 0:
        raise ConfigError("the keyframes hold no element seen in full")
    return float(np.sqrt(total / count))


def geometry_of(scene: Scene, j: int, k: int) -> FrameGeometry:
    """The corruptor's view of piece k of keyframe j (`ar1_joint_covariance`'s input); the
    rigid Jacobian is the observation's (zeros for a piece not observed: its rows are unused)."""
    kf = scene.keyframes[j]
    rows = np.flatnonzero(np.asarray(kf.obs_gt_index) == k)
    n = kf.gt_points.shape[1]
    jac = np.asarray(kf.obs_rigid_jacobian[rows[0]]) if len(rows) else np.zeros((2 * n, 3))
    s = scene.s[j][k]
    closed = bool(kf.gt_closed[k])
    return FrameGeometry(
        frame=j,
        pose=np.asarray(kf.ego_pose, np.float64),
        gt=np.asarray(kf.gt_points[k], np.float64),
        s=s,
        jacobian=jac,
        closed=closed,
        period=float(s[-1] - s[0]) if closed else np.inf,
    )


def estimate_row(est: Estimates, piece: int) -> Gaussian | None:
    """The single-element law estimating GT piece `piece`, or None."""
    hit = np.flatnonzero(est.gt_index == piece)
    return take(est.law, hit[:1]) if len(hit) else None
