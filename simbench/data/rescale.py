"""Per-scene noise levels from a dataset with one: the observation noise rescaled scene by scene.

Every scene of a scenario shares one noise law, so Σ_true is a fixed function of an
element's class, geometry and range, which the map means reveal; a consumer then has no use
for the covariance. Until scenarios draw their law per scene, this emulates it exactly for the
Gaussian part: scene s gets an amplitude A_s, and each observed element with a ground-truth
element becomes

    obs' = gt + A_s · (obs − gt),      Σ' = A_s² · Σ_true,      rigid covariance A_s² · S

— the observation of the same ground truth under the noise law scaled by A_s (the noise is
Gaussian with zero mean, so the scaled residual has exactly the scaled covariance, rigid
part included; the exactness contract still holds). The BEV raster is left as it was: it is
not consistent with the new observation, so a dataset made here is for consumers of the
observation (predictors on `--maps observation`), not for training mappers. False positives
have no ground truth to rescale around: a dataset with any is refused.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from simbench.data.keyframe import Keyframe
from simbench.data.manifest import (
    ShardRecord,
    build_manifest,
    keyframe_counts,
    shard_records,
    write_manifest,
)
from simbench.data.reader import open_dataset
from simbench.data.shard import ShardReader, write_shard
from simbench.errors import ConfigError, DataError
from simbench.perception.law import AMPLITUDE, WHITE_SIGMA

RESCALE_KEY = "noise_rescale"  # where the manifest's config records the amplitudes


def log_uniform_amplitudes(
    count: int, low: float, high: float, rng: np.random.Generator
) -> np.ndarray:
    """(count,) amplitudes, log-uniform in [low, high]."""
    if not 0.0 < low <= high:
        raise ConfigError(f"amplitude range [{low}, {high}] must satisfy 0 < low <= high")
    return np.exp(rng.uniform(np.log(low), np.log(high), count))


def rescale_keyframe(kf: Keyframe, amplitude: float) -> Keyframe:
    """`kf` with its observation noise multiplied by `amplitude` (see the module docstring)."""
    if np.any(kf.obs_false_positive):
        raise DataError(
            f"keyframe {kf.frame_id} has false positives, whose noise cannot be rescaled "
            "(they have no ground truth); use a scenario without false positives"
        )
    a = float(amplitude)
    gt = kf.gt_points[kf.obs_gt_index]
    laws = {}
    for name in ("gt_law", "obs_law"):  # recorded laws (varied data): amplitude and σ_w scale
        law = getattr(kf, name)
        if law is not None:
            law = law.copy()
            law[:, [AMPLITUDE, WHITE_SIGMA]] *= a
            laws[name] = law
    return kf.replace(
        obs_points=gt + a * (kf.obs_points - gt),
        obs_cov=(a * a) * kf.obs_cov,
        obs_rigid_cov=(a * a) * kf.obs_rigid_cov,
        **laws,
    )


def rescale_dataset(src: str | Path, dst: str | Path, amplitudes: Sequence[float]) -> Path:
    """A copy of dataset `src` in `dst` whose scene s has its observation noise multiplied by
    amplitudes[s] (one per scene, > 0); the manifest's config records them under
    `RESCALE_KEY`. Shards are written one by one (atomically), the manifest last."""
    ds = open_dataset(src)
    amps = np.asarray(amplitudes, np.float64)
    if amps.shape != (ds.num_scenes,) or not np.all(np.isfinite(amps) & (amps > 0)):
        raise ConfigError(
            f"need {ds.num_scenes} positive amplitudes (one per scene of {src}), got "
            f"shape {amps.shape}"
        )
    if RESCALE_KEY in ds.config:
        raise DataError(f"{src} is already rescaled; rescale the original dataset")
    out = Path(dst)
    out.mkdir(parents=True, exist_ok=True)
    records = []
    for rec in shard_records(ds.manifest):
        reader = ShardReader(ds.root / rec.file)
        try:
            kfs = [reader.read(k) for k in range(len(reader))]
        finally:
            reader.close()
        kfs = [rescale_keyframe(kf, amps[kf.scene_index]) for kf in kfs]
        sha = write_shard(out / rec.file, kfs)
        size = (out / rec.file).stat().st_size
        counts = keyframe_counts(kfs, rec.counts["scenes"])
        records.append(ShardRecord(rec.index, rec.file, rec.scenes, sha, size, counts))
    config = {**ds.config, RESCALE_KEY: {"amplitudes": amps.tolist()}}
    write_manifest(out, build_manifest(config, int(ds.manifest["root_seed"]), records))
    ds.close()
    return out
