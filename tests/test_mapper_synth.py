"""A small synthetic map dataset for the mapper tests: random straight/curved polylines and
rectangular crossings, rasterised with PIL, written in the real dataset format (shards +
manifest) so tests exercise `MapDataset` and `collate_keyframes` end to end."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from simbench.data.keyframe import FIELDS, Keyframe
from simbench.data.manifest import ShardRecord, build_manifest, keyframe_counts, write_manifest
from simbench.data.shard import write_shard
from simbench.data.torch_dataset import MapDataset, collate_keyframes
from simbench.geometry import resample_polyline
from simbench.perception.observation import Observation
from simbench.perception.raster import rasterize
from simbench.roads.patch import BevRange

BEV = BevRange()


def _open_line(rng: np.random.Generator, n: int) -> np.ndarray:
    while True:
        p0 = rng.uniform([BEV.x_min * 0.8, BEV.y_min * 0.8], [BEV.x_max * 0.8, BEV.y_max * 0.8])
        heading = rng.uniform(-np.pi, np.pi)
        curvature = rng.uniform(-0.03, 0.03) * rng.integers(0, 2)
        s = np.linspace(0.0, rng.uniform(15.0, 40.0), 200)
        theta = heading + curvature * s
        pts = p0 + np.cumsum(np.stack([np.cos(theta), np.sin(theta)], 1) * (s[1] - s[0]), 0)
        inside = (
            (pts[:, 0] > BEV.x_min)
            & (pts[:, 0] < BEV.x_max)
            & (pts[:, 1] > BEV.y_min)
            & (pts[:, 1] < BEV.y_max)
        )
        # Keep the first contiguous run inside the patch.
        start = int(np.argmax(inside))
        stop = start + int(np.argmin(inside[start:])) if not inside[start:].all() else len(pts)
        run = pts[start:stop]
        if len(run) >= 2 and np.linalg.norm(np.diff(run, axis=0), axis=1).sum() > 8.0:
            return resample_polyline(run, n)


def _crossing(rng: np.random.Generator, n: int) -> np.ndarray:
    c = rng.uniform([BEV.x_min + 8, BEV.y_min + 8], [BEV.x_max - 8, BEV.y_max - 8])
    yaw = rng.uniform(0, np.pi)
    half = np.array([[4.0, 1.5], [-4.0, 1.5], [-4.0, -1.5], [4.0, -1.5], [4.0, 1.5]])
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    return resample_polyline(half @ rot.T + c, n)


def _ego_only_agents() -> dict[str, np.ndarray]:
    """The agent fields for a frame with only a parked ego, shaped from the schema."""
    sizes = {"A": 1, "H": 21, "F": 30}
    out = {}
    for name, (dtype, shape) in FIELDS.items():
        if name.startswith("agents_"):
            dims = tuple(sizes.get(d, d) if isinstance(d, str) else d for d in shape)
            out[name] = np.ones(dims, dtype) if name.endswith("_valid") else np.zeros(dims, dtype)
    return out


def synthetic_keyframe(
    rng: np.random.Generator, scene: int, step: int, n: int = 20, sigma: float = 0.2
) -> Keyframe:
    k = int(rng.integers(2, 6))
    classes = rng.integers(0, 4, size=k)
    closed = classes == 1
    points = np.stack([_crossing(rng, n) if c else _open_line(rng, n) for c in closed])
    noise = rng.normal(0.0, sigma, size=points.shape)
    noise[closed, -1] = noise[closed, 0]  # a closed element stays closed
    obs = points + noise
    cov = np.repeat((sigma**2 * np.eye(2 * n))[None], k, axis=0)
    observation = Observation(
        classes=classes,
        points=obs,
        visible=np.ones((k, n), bool),
        false_positive=np.zeros(k, bool),
        gt_index=np.arange(k),
        closed=closed,
        cov=cov,
        rigid_jacobian=np.zeros((k, 2 * n, 3)),
        rigid_cov=np.zeros((3, 3)),
        ego_pose=np.zeros(3),
        range_limit=100.0,
        occluders=np.zeros((0, 5)),
    )
    return Keyframe(
        scene_index=scene,
        step=step,
        time=step * 0.1,
        ego_pose=np.zeros(3),
        gt_classes=classes,
        gt_points=points,
        gt_closed=closed,
        obs_classes=classes,
        obs_points=obs,
        obs_visible=np.ones((k, n), bool),
        obs_false_positive=np.zeros(k, bool),
        obs_gt_index=np.arange(k),
        obs_closed=closed,
        obs_cov=cov.astype(np.float32),
        obs_rigid_jacobian=np.zeros((k, 2 * n, 3)),
        obs_rigid_cov=np.zeros((3, 3)),
        raster=rasterize(observation, BEV),
        **_ego_only_agents(),
        ego_agent_index=0,
    )


def write_synthetic_dataset(
    root: Path, frames: int, seed: int = 0, n: int = 20, per_shard: int = 4
) -> Path:
    """A dataset directory of `frames` synthetic keyframes (one scene per keyframe)."""
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    kfs = [synthetic_keyframe(rng, i, 0, n) for i in range(frames)]
    records = []
    for s, start in enumerate(range(0, frames, per_shard)):
        chunk = kfs[start : start + per_shard]
        name = f"shard-{s:05d}.npz"
        sha = write_shard(root / name, chunk)
        records.append(
            ShardRecord(
                s,
                name,
                (start, start + len(chunk)),
                sha,
                (root / name).stat().st_size,
                keyframe_counts(chunk, len(chunk)),
            )
        )
    config = {
        "patch": {
            "bev": {"x_min": -30.0, "x_max": 30.0, "y_min": -15.0, "y_max": 15.0},
            "num_points": n,
        }
    }
    write_manifest(root, build_manifest(config, seed, records))
    return root


def synthetic_batch(rng: np.random.Generator, batch_size: int, n: int = 20) -> dict:
    return collate_keyframes([synthetic_keyframe(rng, i, 0, n) for i in range(batch_size)])


def test_synthetic_dataset_round_trips(tmp_path: Path) -> None:
    root = write_synthetic_dataset(tmp_path / "ds", frames=5, per_shard=2)
    ds = MapDataset(root)
    assert len(ds) == 5
    batch = collate_keyframes([ds[i] for i in range(3)])
    assert batch["raster"].shape == (3, 5, 200, 100)
    assert 0.0 <= float(batch["raster"].min()) and float(batch["raster"].max()) <= 1.0
    # Every element is drawn into its class channel.
    assert float(batch["raster"][:, :4].sum()) > 0
    k = batch["gt_mask"].sum(1)
    assert (k >= 2).all()
    closed = batch["gt_closed"] & batch["gt_mask"]
    pts = batch["gt_points"][closed]
    assert np.allclose(pts[:, 0].numpy(), pts[:, -1].numpy())
