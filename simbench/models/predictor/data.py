"""Predictor inputs from a dataset and a map: the ground truth, or a mapper's frozen export.

A mapper export (``simbench export mapper``) stores per keyframe and query the class scores,
the point means and the head's raw parameters. `PredictionStore` rebuilds each head's
distribution from those and turns it into a `MapEstimate`: per point the exact 2 × 2 marginal
covariance, and for LRPD the rows of √κ·L, so the predictor sees exactly what the mapper
predicted — whichever head made it.

Bad input is an error, never a silent wrong result: an export made from another dataset,
with another N than the dataset, or with another rank R than a low-rank predictor expects
raises `DataError`. Keyframes that cannot be forecast — no agent at all, or none with a valid
current state (an empty scene) — are skipped and counted in `PredictorDataset.skipped`;
agents without a valid current state are left out of a keyframe; an ego without one is kept
out of the ego metrics (`agent_mask` false) while the other agents are still used.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from simbench.data.keyframe import Keyframe
from simbench.data.manifest import MANIFEST_NAME
from simbench.data.map_estimate import MapEstimate
from simbench.data.reader import Dataset, open_dataset
from simbench.errors import DataError, InputFileError, SimbenchError
from simbench.geometry import wrap_angle
from simbench.io import load_npz_bytes, read_json
from simbench.models.predictor.inputs import PredictorInput
from simbench.models.predictor.map_features import (
    INVARIANT_DIM,
    diagonal_only,
    invariant_features,
    principal_factor,
)
from simbench.uncertainty import HEADS

GROUND_TRUTH = "gt"
NO_MAP = "none"
# The corruptor's observation as the map: its means with the exact Σ_true, or with only the
# diagonal of Σ_true (the iid version of the same noise) — oracle uncertainty, no mapper.
OBSERVATION = "observation"
OBSERVATION_DIAG = "observation-diag"
BUILTIN_MAPS = (GROUND_TRUTH, NO_MAP, OBSERVATION, OBSERVATION_DIAG)
SKIP_REASONS = ("no_agents", "no_current_state")


def gaussian_estimate(
    classes: np.ndarray, mean: np.ndarray, cov: np.ndarray, scores: np.ndarray
) -> MapEstimate:
    """A Gaussian map: means (E, N, 2) m and dense covariances (E, 2N, 2N) m², with the
    predictor's invariant covariance features (`map_features`)."""
    e, n = mean.shape[:2]
    blocks = np.asarray(cov).reshape(e, n, 2, n, 2)[:, np.arange(n), :, np.arange(n)]
    return MapEstimate(
        classes=np.asarray(classes, np.int64),
        scores=np.asarray(scores, np.float32),
        mean=np.asarray(mean, np.float32),
        point_cov=np.ascontiguousarray(blocks.transpose(1, 0, 2, 3), np.float32),
        lowrank=np.zeros((e, n, 2, 0), np.float32),
        invariant=invariant_features(mean, cov),
    )


def observation_estimate(kf: Keyframe, diagonal: bool = False) -> MapEstimate:
    """The corruptor's observation of `kf` with its exact Σ_true (or only its diagonal)."""
    cov = diagonal_only(kf.obs_cov) if diagonal else kf.obs_cov
    scores = np.ones(len(kf.obs_classes), np.float32)
    return gaussian_estimate(kf.obs_classes, kf.obs_points, cov, scores)


@dataclass(frozen=True, eq=False)
class AgentSample:
    """The agents of one keyframe as the predictor uses them (ego frame of the keyframe).

    history: (A, H, 2) float32 metres, the current step last; history_valid: (A, H) bool;
    heading: (A,) float32 radians, current yaw; future: (A, F, 2) float32 metres;
    future_valid: (A, F) bool; ego_index: the ego's row; frame_id: "<scene>-<step>";
    turn: (A,) float32 radians, |heading change| from now to the last valid future step (0
    without one) — agents that turn are the ones whose future needs the map.
    """

    frame_id: str
    history: np.ndarray
    history_valid: np.ndarray
    heading: np.ndarray
    future: np.ndarray
    future_valid: np.ndarray
    ego_index: int
    turn: np.ndarray | None = None

    @classmethod
    def from_keyframe(cls, kf: Keyframe, max_agents: int, history: int, future: int):
        """The ego and its nearest neighbours with a valid current state (at most
        `max_agents`), the last `history` and the first `future` steps."""
        current = kf.agents_history_valid[:, -1]
        dist = np.linalg.norm(kf.agents_history[:, -1, :2], axis=-1)
        dist = np.where(current, dist, np.inf)
        dist[kf.ego_agent_index] = -1.0  # the ego first, valid or not
        count = int(current.sum()) + (not current[kf.ego_agent_index])
        keep = np.sort(np.argsort(dist, kind="stable")[: min(max_agents, count)])
        fut_valid = kf.agents_future_valid[keep, :future]
        last = np.where(fut_valid.any(1), fut_valid.shape[1] - 1 - fut_valid[:, ::-1].argmax(1), -1)
        yaw_end = kf.agents_future[keep, np.maximum(last, 0), 2]
        turn = np.abs(wrap_angle(yaw_end - kf.agents_history[keep, -1, 2]))
        return cls(
            frame_id=kf.frame_id,
            history=kf.agents_history[keep, -history:, :2].astype(np.float32),
            history_valid=kf.agents_history_valid[keep, -history:],
            heading=kf.agents_history[keep, -1, 2].astype(np.float32),
            future=kf.agents_future[keep, :future, :2].astype(np.float32),
            future_valid=kf.agents_future_valid[keep, :future],
            ego_index=int(np.flatnonzero(keep == kf.ego_agent_index)[0]),
            turn=np.where(last >= 0, turn, 0.0).astype(np.float32),
        )


def _check_shard_record(rec: Any, manifest: Path) -> tuple[str, str]:
    """(file name, sha256) of a shard record of an export manifest; a name that is not a
    plain file name (a path, "..", empty) would read a file outside the export."""
    if not isinstance(rec, dict):
        raise DataError(f"predictions manifest {manifest}: shard record {rec!r} is not an object")
    name, digest = rec.get("file"), rec.get("sha256")
    if not isinstance(name, str) or Path(name).name != name or name in ("", ".", ".."):
        raise DataError(
            f"predictions manifest {manifest}: shard file {name!r} is not a plain file name"
        )
    if not isinstance(digest, str) or len(digest) != 64:
        raise DataError(f"predictions manifest {manifest}: shard {name} has no sha256")
    return name, digest


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


class PredictionStore:
    """Reads a mapper export directory; `get(frame_id)` gives that keyframe's `MapEstimate`.

    Queries whose best class score is below `min_score` are dropped (the map a planner would
    see); the remaining ones keep their score for the predictor's confidence input.
    Attributes: head, num_points (N), rank (R, 0 for heads without a low-rank factor), kappa.
    """

    def __init__(self, root: str | Path, min_score: float = 0.3, invariant: bool = False) -> None:
        self.root = Path(root)
        self.invariant = invariant
        path = self.root / MANIFEST_NAME
        if not path.is_file():
            raise InputFileError(f"no mapper predictions at {self.root} (manifest.json missing)")
        self.manifest: dict[str, Any] = read_json(path, "predictions manifest")
        if not isinstance(self.manifest, dict) or self.manifest.get("kind") != "mapper_predictions":
            raise DataError(f"{self.root} is not a mapper export (kind != mapper_predictions)")
        try:
            self.head = str(self.manifest["head"])
            self.num_points = int(self.manifest["num_points"])
            rank = int(self.manifest["rank"])
            self.kappa = float(self.manifest["kappa"])
            shards = list(self.manifest["shards"])
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"predictions manifest {path} lacks or garbles {exc}") from None
        self._cls = HEADS.get(self.head)
        # The rank that reaches the predictor: only heads with a low-rank factor have one.
        self.rank = rank if "factor" in getattr(self._cls, "__dataclass_fields__", {}) else 0
        self._rank_raw = rank
        self.min_score = min_score
        self._shards = [_check_shard_record(rec, path) for rec in shards]
        self._verified: set[int] = set()
        self._index: dict[str, tuple[int, int]] = {}
        for pos in range(len(shards)):
            for row, fid in enumerate(self._load(pos)["frame_id"].tolist()):
                self._index[str(fid)] = (pos, row)
        self._cache: dict[int, dict[str, np.ndarray]] = {}

    def _load(self, pos: int) -> dict[str, np.ndarray]:
        """The arrays of shard `pos`; its sha256 is checked against the manifest the first
        time (on the bytes that are then parsed, so what is checked is what is read)."""
        name, expected = self._shards[pos]
        file = self.root / name
        if not file.is_file():
            raise DataError(f"prediction shard {file} listed in the manifest is missing")
        raw = file.read_bytes()
        if pos not in self._verified:
            if hashlib.sha256(raw).hexdigest() != expected:
                raise DataError(
                    f"prediction shard {file} is corrupted (sha256 differs from the manifest); "
                    "export the maps again"
                )
            self._verified.add(pos)
        return load_npz_bytes(raw, file)

    def check_dataset(self, data: Dataset) -> None:
        """Raise `DataError` unless these predictions were exported from `data`."""
        made_from = self.manifest.get("dataset", {})
        if made_from.get("manifest_sha256") != _sha256(data.root / MANIFEST_NAME):
            raise DataError(
                f"maps at {self.root} were exported from another dataset "
                f"({made_from.get('path', '?')}), not {data.root}; export them from it with "
                "`simbench export mapper RUN --data DIR --out OUT`"
            )
        if self.num_points != data.num_points:
            raise DataError(
                f"maps at {self.root} have N = {self.num_points} points per element but the "
                f"dataset {data.root} has N = {data.num_points}"
            )

    def _shard(self, pos: int) -> dict[str, np.ndarray]:
        if pos not in self._cache:
            arrays = self._load(pos)
            raw = torch.from_numpy(arrays["raw"]).double()
            f, q = raw.shape[:2]
            n = self.num_points
            if arrays["mean"].shape[2:] != (n, 2):
                raise DataError(
                    f"prediction shard {self._shards[pos][0]} in {self.root} has means of "
                    f"shape {arrays['mean'].shape}, expected (F, Q, {n}, 2)"
                )
            try:
                dist = self._cls.from_raw(
                    raw,
                    2 * n,
                    rank=self._rank_raw,
                    kappa=self.kappa,
                    floor=self.manifest.get("floor"),
                )
            except SimbenchError as exc:  # the head's own checks: shapes, non-finite values
                raise DataError(
                    f"cannot rebuild {self.head} maps from {self.root}: {exc}"
                ) from None
            lowrank = np.zeros((f, q, n, 2, 0), np.float32)
            factor = getattr(dist, "factor", None)
            if factor is not None:
                scaled = factor * float(self.kappa) ** 0.5
                lowrank = scaled.reshape(f, q, n, 2, -1).float().numpy()
            cov = dist.marginals().float().numpy()
            self._cache = {pos: {**arrays, "cov": cov, "lowrank": lowrank}}  # one shard resident
        return self._cache[pos]

    def get(self, frame_id: str) -> MapEstimate:
        try:
            pos, row = self._index[frame_id]
        except KeyError:
            raise DataError(
                f"mapper predictions at {self.root} have no keyframe {frame_id!r}; "
                "export them from the same dataset"
            ) from None
        s = self._shard(pos)
        scores = s["scores"][row]  # (Q, C)
        best = scores.max(-1)
        keep = best >= self.min_score
        mean = s["mean"][row][keep].astype(np.float32)
        inv = None
        if self.invariant:  # from this keyframe's dense Σ (2N × 2N per element: small)
            raw = torch.from_numpy(s["raw"][row][keep]).double()
            dist = self._cls.from_raw(
                raw,
                2 * self.num_points,
                rank=self._rank_raw,
                kappa=self.kappa,
                floor=self.manifest.get("floor"),
            )  # as in `_shard`
            inv = invariant_features(mean, dist.covariance().numpy())
        return MapEstimate(
            classes=scores.argmax(-1)[keep].astype(np.int64),
            scores=best[keep].astype(np.float32),
            mean=mean,
            point_cov=s["cov"][row][keep],
            lowrank=s["lowrank"][row][keep],
            invariant=inv,
        )


class PredictorDataset(torch.utils.data.Dataset):
    """The forecastable keyframes of a dataset paired with a map: (AgentSample, MapEstimate).

    Everything the predictor needs is read once, at construction (the rasters and observation
    covariances of the dataset are not kept). `skipped` counts the keyframes left out, by
    reason (see the module docstring); `num_points` is the dataset's N; `map_head` is "gt" or
    the exporting mapper's head and `map_rank_in` the rank of its factor (0 if none).

    map_rank: R of a predictor that uses low-rank features (`uses_lowrank`): an export from an
    LRPD mapper must have exactly this rank (a factor's columns are the mapper's own basis).
    factor_rank: R > 0 gives the built-in observation maps the rows of a rank-R principal
    factor of their Σ (`map_features.principal_factor`; a sample-based encoder draws the
    structure from it); 0 leaves them without one.
    """

    def __init__(
        self,
        data: str | Path | Dataset,
        maps: str | Path,
        map_rank: int,
        history_steps: int,
        future_steps: int,
        min_score: float = 0.3,
        max_agents: int = 32,
        uses_lowrank: bool = True,
        invariant: bool = False,
        factor_rank: int = 0,
    ) -> None:
        ds = data if isinstance(data, Dataset) else open_dataset(data)
        self.root = ds.root
        self.num_points = ds.num_points
        builtin = str(maps) in BUILTIN_MAPS
        store = None if builtin else PredictionStore(maps, min_score, invariant)
        self.map_head = str(maps) if store is None else store.head
        self.map_rank_in = 0 if store is None else store.rank
        if store is not None:
            store.check_dataset(ds)
            if uses_lowrank and store.rank not in (0, map_rank):
                raise DataError(
                    f"maps at {maps} come from an {store.head} mapper of rank R = {store.rank} "
                    f"but the predictor expects predictor.map_rank = {map_rank}"
                )
        self.skipped = dict.fromkeys(SKIP_REASONS, 0)
        self.items: list[tuple[AgentSample, MapEstimate]] = []
        for i in range(len(ds)):
            kf = ds[i]
            if i == 0:
                _check_steps(ds.root, kf, history_steps, future_steps)
            if len(kf.agents_type) == 0:
                self.skipped["no_agents"] += 1
                continue
            if not kf.agents_history_valid[:, -1].any():
                self.skipped["no_current_state"] += 1
                continue
            sample = AgentSample.from_keyframe(kf, max_agents, history_steps + 1, future_steps)
            if str(maps) == GROUND_TRUTH:
                est = MapEstimate.ground_truth(kf.gt_classes, kf.gt_points)
            elif str(maps) == NO_MAP:
                est = MapEstimate.empty(ds.num_points)
            elif str(maps) in (OBSERVATION, OBSERVATION_DIAG):
                diagonal = str(maps) == OBSERVATION_DIAG
                est = observation_estimate(kf, diagonal=diagonal)
                if factor_rank:
                    cov = diagonal_only(kf.obs_cov) if diagonal else kf.obs_cov
                    est = dataclasses.replace(est, lowrank=principal_factor(cov, factor_rank))
            else:
                est = store.get(kf.frame_id)
            self.items.append((sample, est))
        ds.close()
        if not self.items:
            raise DataError(
                f"dataset {ds.root} has no keyframe with an agent to forecast "
                f"({len(ds)} keyframes, skipped: {self.skipped})"
            )

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> tuple[AgentSample, MapEstimate]:
        return self.items[i]


def _check_steps(root: Path, kf: Keyframe, history_steps: int, future_steps: int) -> None:
    h, f = kf.agents_history.shape[1], kf.agents_future.shape[1]
    if h < history_steps + 1 or f < future_steps:
        raise DataError(
            f"dataset {root} has {h - 1} history and {f} future steps per agent, the predictor "
            f"needs {history_steps} and {future_steps} (predictor.history_steps/future_steps)"
        )


def _anchors(items: Sequence[tuple[AgentSample, MapEstimate]]) -> dict[str, torch.Tensor]:
    from simbench.models.predictor.anchors import batch_anchors

    paths, valid, lines = [], [], []
    for s, m in items:
        p, ok, used = batch_anchors(
            s.history, s.history_valid, s.heading, m.mean, m.classes, s.future.shape[1], True
        )
        paths.append(p)
        valid.append(ok)
        lines.append(used)
    return {
        "lane_anchor": torch.from_numpy(_pad(paths)),
        "lane_anchor_valid": torch.from_numpy(_pad(valid, False)),
        "lane_anchor_elements": torch.from_numpy(_pad(lines, -1)),
    }


def _invariant(m: MapEstimate) -> np.ndarray:
    if m.invariant is not None:
        return m.invariant
    return np.zeros((*m.mean.shape[:2], INVARIANT_DIM), np.float32)


def _pad(arrays: Sequence[np.ndarray], fill: float = 0.0) -> np.ndarray:
    size = max(max((len(a) for a in arrays), default=0), 1)
    out = np.full((len(arrays), size, *arrays[0].shape[1:]), fill, dtype=arrays[0].dtype)
    for i, a in enumerate(arrays):
        out[i, : len(a)] = a
    return out


@dataclass(frozen=True)
class PredictorBatch:
    """A collated batch: the model input plus targets.

    future: (B, A, F, 2) metres, scene frame; future_valid: (B, A, F) bool;
    ego_index: (B,) int64 — the ego's row among the agents; frame_id: list of ids.
    """

    inputs: PredictorInput
    future: torch.Tensor
    future_valid: torch.Tensor
    ego_index: torch.Tensor
    frame_id: list[str]


def collate_predictor(
    items: Sequence[tuple[AgentSample, MapEstimate]], rank: int, anchors: bool = False
) -> PredictorBatch:
    """Pad agents (A) and map elements (E) to the batch maximum; low-rank rows to `rank`;
    with `anchors`, each agent's lane-following path over the future steps (`anchors`)."""
    agents = [s for s, _ in items]
    maps = [m for _, m in items]
    hist_valid = _pad([s.history_valid for s in agents], False)
    lowrank = [
        np.pad(m.lowrank[..., :rank], [(0, 0)] * 3 + [(0, max(0, rank - m.lowrank.shape[-1]))])
        for m in maps
    ]
    inputs = PredictorInput(
        history=torch.from_numpy(_pad([s.history for s in agents])),
        history_valid=torch.from_numpy(hist_valid),
        heading=torch.from_numpy(_pad([s.heading for s in agents])),
        agent_mask=torch.from_numpy(hist_valid[:, :, -1].copy()),
        map_mean=torch.from_numpy(_pad([m.mean for m in maps])),
        map_cov=torch.from_numpy(_pad([m.point_cov for m in maps])),
        map_lowrank=torch.from_numpy(_pad(lowrank)),
        map_score=torch.from_numpy(_pad([m.scores for m in maps])),
        map_class=torch.from_numpy(_pad([m.classes for m in maps])),
        map_mask=torch.from_numpy(_pad([np.ones(len(m.classes), bool) for m in maps], False)),
        map_invariant=torch.from_numpy(_pad([_invariant(m) for m in maps])),
        **(_anchors(items) if anchors else {}),
    )
    return PredictorBatch(
        inputs=inputs,
        future=torch.from_numpy(_pad([s.future for s in agents])),
        future_valid=torch.from_numpy(_pad([s.future_valid for s in agents], False)),
        ego_index=torch.tensor([s.ego_index for s in agents], dtype=torch.long),
        frame_id=[s.frame_id for s in agents],
    )
