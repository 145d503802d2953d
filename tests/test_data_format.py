"""Keyframes, shards, the reader, the torch batch contract and the exactness self-check."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest
import torch

from simbench.data import Keyframe, MapDataset, collate_keyframes, open_dataset
from simbench.data.exactness import ExactnessCheck, whiten_frame
from simbench.data.generate import generate_dataset
from simbench.data.keyframe import FIELDS
from simbench.data.shard import ShardReader, file_sha256, write_shard
from simbench.data.stats import inspect_dataset
from simbench.errors import DataError
from tests.test_data_sources import tiny_scenario


def make_keyframe(
    rng: np.random.Generator,
    k: int = 3,
    m: int = 4,
    a: int = 2,
    n: int = 5,
    scene: int = 0,
    step: int = 20,
) -> Keyframe:
    """A random but well-formed keyframe; observations corrupt GT elements 0..k-1 in turn,
    the last one is a false positive."""
    gt_index = np.arange(m) % max(k, 1)
    gt_index[-1] = -1
    gt = rng.normal(0, 10, (k, n, 2))
    raw = rng.normal(size=(m, 2 * n, 2 * n))
    return Keyframe(
        scene_index=scene,
        step=step,
        time=step * 0.1,
        ego_pose=rng.normal(size=3),
        gt_classes=rng.integers(0, 4, k),
        gt_points=gt,
        gt_closed=np.zeros(k, bool),
        obs_classes=rng.integers(0, 4, m),
        obs_points=rng.normal(0, 10, (m, n, 2)),
        obs_visible=rng.random((m, n)) > 0.2,
        obs_false_positive=gt_index < 0,
        obs_gt_index=gt_index,
        obs_closed=np.zeros(m, bool),
        obs_cov=raw @ np.swapaxes(raw, 1, 2) + np.eye(2 * n),
        obs_rigid_jacobian=rng.normal(size=(m, 2 * n, 3)),
        obs_rigid_cov=np.diag([1e-4, 0.01, 0.01]),
        raster=rng.integers(0, 256, (5, 8, 4)).astype(np.uint8),
        agents_history=rng.normal(size=(a, 21, 5)),
        agents_history_valid=rng.random((a, 21)) > 0.3,
        agents_future=rng.normal(size=(a, 30, 5)),
        agents_future_valid=rng.random((a, 30)) > 0.3,
        agents_size=np.tile([4.5, 1.9], (a, 1)),
        agents_type=np.zeros(a, np.int64),
        agents_track_index=np.arange(a),
        ego_agent_index=a - 1,
    )


def assert_keyframes_equal(x: Keyframe, y: Keyframe) -> None:
    for name, (dtype, _) in FIELDS.items():
        a, b = np.asarray(getattr(x, name)), np.asarray(getattr(y, name))
        assert a.dtype == b.dtype == dtype, name
        np.testing.assert_array_equal(a, b, err_msg=name)


def test_keyframe_validates_shapes_and_freezes_arrays():
    rng = np.random.default_rng(0)
    kf = make_keyframe(rng)
    assert kf.frame_id == "000000-0020" and kf.num_points == 5
    assert isinstance(kf.scene_index, int) and kf.obs_cov.dtype == np.float64
    with pytest.raises(ValueError):
        kf.gt_points[0, 0, 0] = 1.0  # read-only
    with pytest.raises(DataError, match="obs_cov has shape"):
        kf.replace(obs_cov=np.zeros((4, 9, 9)))
    with pytest.raises(DataError, match="obs_visible has shape"):
        kf.replace(obs_visible=np.ones((3, 5), bool))  # M = 4 elsewhere
    skew = kf.replace(obs_cov=kf.obs_cov + np.triu(np.full((10, 10), 1e-3), 1))
    np.testing.assert_array_equal(skew.obs_cov, np.swapaxes(skew.obs_cov, 1, 2))
    np.testing.assert_allclose(skew.obs_cov, kf.obs_cov + 5e-4 * (1 - np.eye(10)), atol=1e-15)


def test_shard_roundtrip_is_exact_and_byte_deterministic(tmp_path):
    rng = np.random.default_rng(1)
    kfs = [
        make_keyframe(rng, k=k, m=m, scene=s) for s, (k, m) in enumerate([(3, 4), (1, 1), (0, 1)])
    ]
    # Edge cases: no GT element at all (K = 0, the lone observation is an FP).
    assert kfs[2].gt_points.shape == (0, 5, 2)
    d1 = write_shard(tmp_path / "a.npz", kfs)
    d2 = write_shard(tmp_path / "b.npz", kfs)
    assert d1 == d2 == file_sha256(tmp_path / "a.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    assert not list(tmp_path.glob(".*"))  # no temp file left behind
    reader = ShardReader(tmp_path / "a.npz")
    assert len(reader) == 3 and reader.scene_index.tolist() == [0, 1, 2]
    for k, kf in enumerate(kfs):
        assert_keyframes_equal(reader.read(k), kf)
    # An ordinary pickle-free npz too.
    with np.load(tmp_path / "a.npz", allow_pickle=False) as z:
        iu = np.triu_indices(10)
        np.testing.assert_array_equal(z["kf00001/obs_cov_triu"], kfs[1].obs_cov[:, iu[0], iu[1]])
        assert z["kf00001/scene_index"].shape == ()


def test_reader_indexes_across_shards_and_names_a_corrupt_shard(tmp_path):
    generate_dataset(tiny_scenario(scenes=3, per_shard=2), tmp_path, progress=False)
    ds = open_dataset(tmp_path, verify=True)
    assert ds.num_scenes == 3 and len(ds.shards) == 2
    # 6 s scenes: keyframes at 2 Hz from 2 s (history) to before 3 s from the end.
    assert len(ds) == ds.manifest["totals"]["keyframes"] == 3 * 2
    order = [(kf.scene_index, kf.step) for kf in ds]
    assert order == sorted(order) and ds[-1].scene_index == 2
    assert [kf.frame_id for kf in ds[2:4]] == ["000001-0020", "000001-0025"]
    with pytest.raises(IndexError):
        ds[len(ds)]
    # Flip one byte of the compressed obs_points of the second shard's first keyframe:
    # verify() names the shard, and reading that keyframe fails cleanly (CRC or inflate).
    shard = tmp_path / ds.shards[1].file
    with zipfile.ZipFile(shard) as zf:
        info = zf.getinfo("kf00000/obs_points.npy")
    data = bytearray(shard.read_bytes())
    data[info.header_offset + 30 + len(info.filename) + info.compress_size // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(DataError, match=r"shard shard-00001\.npz .* corrupted"):
        open_dataset(tmp_path, verify=True)
    ds = open_dataset(tmp_path)
    ds[0]  # the intact shard still reads
    # A reader checks each shard's sha256 the first time it reads from it ...
    with pytest.raises(DataError, match=r"shard-00001\.npz in .* corrupted \(checksum"):
        ds[4]
    # ... and a shard read on its own fails cleanly too (CRC or inflate).
    with pytest.raises(DataError, match=r"shard-00001\.npz is corrupted \(kf00000/obs_points"):
        ShardReader(shard).read(0)
    shard.unlink()
    with pytest.raises(DataError, match="missing"):
        open_dataset(tmp_path)[len(ds) - 1]
    with pytest.raises(DataError, match="not a complete simbench dataset"):
        open_dataset(tmp_path.parent)


def test_collate_contract():
    rng = np.random.default_rng(2)
    kfs = [make_keyframe(rng, k=3, m=4, a=2), make_keyframe(rng, k=1, m=2, a=5, step=25)]
    b = collate_keyframes(kfs)
    expected = {
        "raster": (torch.float32, (2, 5, 8, 4)),
        "gt_classes": (torch.int64, (2, 3)),
        "gt_points": (torch.float32, (2, 3, 5, 2)),
        "gt_closed": (torch.bool, (2, 3)),
        "gt_mask": (torch.bool, (2, 3)),
        "obs_classes": (torch.int64, (2, 4)),
        "obs_points": (torch.float32, (2, 4, 5, 2)),
        "obs_visible": (torch.bool, (2, 4, 5)),
        "obs_false_positive": (torch.bool, (2, 4)),
        "obs_gt_index": (torch.int64, (2, 4)),
        "obs_cov": (torch.float32, (2, 4, 10, 10)),
        "obs_mask": (torch.bool, (2, 4)),
        "ego_pose": (torch.float64, (2, 3)),
        "agents_history": (torch.float32, (2, 5, 21, 5)),
        "agents_history_valid": (torch.bool, (2, 5, 21)),
        "agents_future": (torch.float32, (2, 5, 30, 2)),
        "agents_future_valid": (torch.bool, (2, 5, 30)),
        "agents_size": (torch.float32, (2, 5, 2)),
        "agents_type": (torch.int64, (2, 5)),
        "agents_mask": (torch.bool, (2, 5)),
        "ego_agent_index": (torch.int64, (2,)),
    }
    assert set(b) == {*expected, "frame_id"}
    for name, (dtype, shape) in expected.items():
        assert b[name].dtype == dtype and tuple(b[name].shape) == shape, name
    assert b["frame_id"] == ["000000-0020", "000000-0025"]
    assert 0.0 <= float(b["raster"].min()) and float(b["raster"].max()) <= 1.0
    np.testing.assert_allclose(b["raster"][1].numpy() * 255, kfs[1].raster, atol=1e-4)
    assert b["gt_mask"].tolist() == [[True] * 3, [True, False, False]]
    assert b["gt_classes"][1, 1:].tolist() == [-1, -1]
    assert b["obs_gt_index"][1].tolist() == [0, -1, -1, -1]  # FP and padding are −1
    assert b["obs_mask"][1].tolist() == [True, True, False, False]
    assert b["agents_type"][0, 2:].tolist() == [-1, -1, -1]
    assert not b["agents_history_valid"][0, 2:].any()
    assert (b["obs_cov"][1, 2:] == 0).all() and (b["agents_future"][0, 2:] == 0).all()
    np.testing.assert_allclose(b["obs_cov"][0].numpy(), kfs[0].obs_cov)
    np.testing.assert_array_equal(b["agents_future"][1].numpy(), kfs[1].agents_future[..., :2])
    np.testing.assert_array_equal(b["ego_pose"].numpy(), np.stack([k.ego_pose for k in kfs]))
    assert b["ego_agent_index"].tolist() == [1, 4]


def test_map_dataset_with_a_dataloader(tmp_path):
    f32 = np.float32
    generate_dataset(tiny_scenario(scenes=2, per_shard=1), tmp_path, progress=False)
    ds = MapDataset(tmp_path)
    first = ds[0]  # the parent opens a shard before the workers fork
    loader = torch.utils.data.DataLoader(
        ds,
        batch_size=4,
        shuffle=True,
        collate_fn=collate_keyframes,
        generator=torch.Generator().manual_seed(0),
        num_workers=2,
        multiprocessing_context="fork",
    )
    batches = list(loader)
    assert sum(len(b["frame_id"]) for b in batches) == len(ds) == 4
    assert len({f for b in batches for f in b["frame_id"]}) == 4
    # Forked workers reopen the shard rather than share its file offset: exact arrays.
    direct = {kf.frame_id: kf for kf in (ds[j] for j in range(len(ds)))}
    for batch in batches:
        for i, frame in enumerate(batch["frame_id"]):
            kf, m = direct[frame], len(direct[frame].obs_classes)
            np.testing.assert_array_equal(batch["obs_cov"][i, :m].numpy(), kf.obs_cov.astype(f32))
            np.testing.assert_allclose(batch["raster"][i].numpy() * 255, kf.raster, atol=1e-4)
    assert_keyframes_equal(ds[0], first)
    b = batches[0]
    # The ego is at the origin of its own frame, heading forward, in every keyframe.
    ego = b["agents_history"][torch.arange(4), b["ego_agent_index"], -1]
    torch.testing.assert_close(ego[:, :3], torch.zeros(4, 3), atol=1e-5, rtol=0)
    # Observations of real elements sit within a few sigma of their GT.
    real = b["obs_mask"] & ~b["obs_false_positive"]
    index = b["obs_gt_index"].clamp(min=0)[..., None, None].expand_as(b["obs_points"])
    gt = torch.gather(b["gt_points"], 1, index)
    assert (b["obs_points"] - gt)[real].abs().max() < 3.0


def _frame_with_rigid(rng: np.random.Generator, m: int, n: int, sigma_yaw: float) -> tuple:
    """GT elements, per-element local covariances and rigid factors of one frame."""
    gt = np.stack([np.stack([np.linspace(5, 25, n), np.full(n, y)], 1) for y in range(-m, m, 2)])
    raw = rng.normal(0, 0.05, (m, 2 * n, 2 * n))
    local = raw @ np.swapaxes(raw, 1, 2) + 0.01 * np.eye(2 * n)
    jac = np.zeros((m, n, 2, 3))
    jac[..., 0, 0], jac[..., 1, 0] = -gt[..., 1], gt[..., 0]
    jac[..., 0, 1] = jac[..., 1, 2] = 1.0
    jac = jac.reshape(m, 2 * n, 3)
    S = np.diag([sigma_yaw**2, 0.04, 0.04])
    return gt, local, jac, S


def test_joint_whitening_removes_the_rigid_correlation_between_elements():
    rng = np.random.default_rng(3)
    m, n, draws = 2, 4, 2000
    gt, local, jac, S = _frame_with_rigid(rng, m, n, sigma_yaw=0.02)
    cov = local + jac @ S @ np.swapaxes(jac, 1, 2)
    L_local = np.linalg.cholesky(local)
    base = make_keyframe(rng, k=m, m=m, n=n).replace(
        gt_points=gt,
        obs_gt_index=np.arange(m),
        obs_false_positive=np.zeros(m, bool),
        obs_visible=np.ones((m, n), bool),
        obs_cov=cov,
        obs_rigid_jacobian=jac,
        obs_rigid_cov=S,
    )
    joint, naive = [], []
    L_marginal = np.linalg.cholesky(cov)
    for _ in range(draws):
        delta = rng.multivariate_normal(np.zeros(3), S)
        noise = (L_local @ rng.standard_normal((m, 2 * n, 1)))[..., 0] + jac @ delta
        z, noise_free, invalid = whiten_frame(base.replace(obs_points=gt + noise.reshape(m, n, 2)))
        assert noise_free == invalid == 0 and z.shape == (m, 2 * n)
        joint.append(z.reshape(-1))
        naive.append(np.linalg.solve(L_marginal, noise[..., None])[..., 0].reshape(-1))
    c_joint, c_naive = np.cov(np.array(joint).T), np.cov(np.array(naive).T)
    eye = np.eye(len(c_joint))
    # Identity over the whole frame, within and across elements ...
    assert np.abs(c_joint - eye).max() < 0.12
    # ... where whitening each element alone leaves the shared rigid error's correlation.
    assert np.abs(c_naive - eye).max() > 0.3
    np.testing.assert_allclose(np.diag(c_naive), 1.0, atol=0.12)


def test_exactness_check_passes_on_exact_noise_and_fails_on_wrong_covariance():
    rng = np.random.default_rng(4)
    m, n = 4, 8
    good, bad, broken = ExactnessCheck(n, True), ExactnessCheck(n, True), ExactnessCheck(n, True)
    for scene in range(60):
        gt, local, jac, S = _frame_with_rigid(rng, m, n, sigma_yaw=0.01)
        cov = local + jac @ S @ np.swapaxes(jac, 1, 2)
        noise = np.linalg.cholesky(local) @ rng.standard_normal((m, 2 * n, 1))
        noise = noise[..., 0] + jac @ rng.multivariate_normal(np.zeros(3), S)
        kf = make_keyframe(rng, k=m, m=m + 1, n=n, scene=scene)
        kw = dict(
            gt_points=gt,
            obs_points=np.concatenate([gt + noise.reshape(m, n, 2), rng.normal(size=(1, n, 2))]),
            obs_visible=np.ones((m + 1, n), bool),
            obs_rigid_jacobian=np.concatenate([jac, jac[:1]]),
            obs_rigid_cov=S,
        )
        rigid = cov - local
        good.add(kf.replace(obs_cov=np.concatenate([cov, cov[:1]]), **kw))
        # Too small a local part: still a valid covariance, but the wrong one.
        bad.add(kf.replace(obs_cov=np.concatenate([0.6 * local + rigid, cov[:1]]), **kw))
        # The rigid part missing from Σ: Σ − J S Jᵀ is then not a covariance at all.
        broken.add(kf.replace(obs_cov=np.concatenate([local, cov[:1]]), **kw))
    g, b, x = good.result(), bad.result(), broken.result()
    assert g.passed and g.elements == 240 and g.dof == 16, g  # the FPs are left out
    assert abs(g.chi2_mean - 16) < 1.0 and g.ks_pvalue > 1e-3 and g.invalid_elements == 0
    assert b.status == "fail" and b.chi2_mean > 22 and b.ks_pvalue < 1e-6
    assert x.status == "fail" and x.invalid_elements > 0
    assert ExactnessCheck(n, True).result().status == "skipped"


def test_self_check_holds_without_white_noise(tmp_path):
    """Long length scale, rigid error, no white noise: Σ_true is nearly singular (only the
    field's nugget keeps it definite), which float32 storage could not represent exactly."""
    noise = {
        "white": {"enabled": False},
        "along_line": {"length_scale": 100.0},
        "rigid": {"enabled": True},
    }
    generate_dataset(tiny_scenario(scenes=3, duration_s=8.0, noise=noise), tmp_path, progress=False)
    report = inspect_dataset(open_dataset(tmp_path))["exactness"]
    assert report["status"] == "pass" and report["invalid_elements"] == 0, report
    assert abs(report["chi2_mean"] - 40) < 2.0
