"""nuScenes tables through the official devkit (imported lazily): the dataroot and version
checks, the `NuScenes` object (once per process), scene choice and each scene's 2 Hz keyframes
with the ego's pose. The road source (`simbench.roads.nuscenes`) and the traffic backend
(`simbench.traffic.nuscenes`) both read a scene through these.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from simbench.errors import ConfigError, DataError, InputFileError, MissingDependencyError

DEVKIT_INSTALL = (
    "pip install --no-deps nuscenes-devkit==1.2.0 && "
    "pip install pyquaternion descartes cachetools opencv-python-headless scikit-learn"
)
KEYFRAME_CHANNEL = "LIDAR_TOP"  # nuScenes sample timestamps are this sensor's keyframe times


# --- the devkit, imported lazily ----------------------------------------------------------------
def devkit() -> tuple[Any, Any, tuple[str, ...]]:
    """(NuScenes, NuScenesMap, known map locations) from nuscenes-devkit."""
    try:
        import matplotlib

        # The map API calls plt.style.use() on import; keep the process's style unchanged.
        with matplotlib.rc_context():
            from nuscenes.map_expansion.map_api import NuScenesMap, locations
            from nuscenes.nuscenes import NuScenes
    except ImportError as exc:
        missing = getattr(exc, "name", None) or str(exc)
        raise MissingDependencyError(
            f"nuScenes support needs nuscenes-devkit (missing module {missing!r}); "
            f"install it with: {DEVKIT_INSTALL}  (see docs/nuscenes.md)"
        ) from None
    return NuScenes, NuScenesMap, tuple(locations)


def one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")


def check_dataroot(dataroot: str | Path) -> Path:
    if not str(dataroot):
        raise ConfigError(
            "nuScenes dataroot is not set; pass --dataroot PATH or set dataroot in [road.nuscenes]"
        )
    root = Path(dataroot).expanduser().resolve()
    if not root.is_dir():
        raise InputFileError(f"nuScenes dataroot not found: {root}")
    return root


def _check_version(root: Path, version: str) -> None:
    if not (root / version).is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v"))
        raise DataError(
            f"nuScenes version {version!r} not found in {root} "
            f"(found: {', '.join(found) or 'no version folder'}); "
            "use e.g. --version v1.0-mini or v1.0-trainval"
        )


@functools.lru_cache(maxsize=2)
def _load_nuscenes(root: str, version: str) -> Any:
    NuScenes, _, _ = devkit()
    try:
        return NuScenes(version=version, dataroot=root, verbose=False)
    except Exception as exc:  # the devkit signals broken tables with asserts and bare Exceptions
        raise DataError(f"cannot load nuScenes {version} from {root}: {one_line(exc)}") from None


def load_nuscenes(dataroot: str | Path, version: str) -> Any:
    """The devkit's `NuScenes` for `dataroot`/`version`, loaded once per process.

    Raises `ConfigError` / `InputFileError` / `DataError` (one line) for an unset or missing
    dataroot, a version folder that does not exist, or tables the devkit cannot load.
    """
    root = check_dataroot(dataroot)
    _check_version(root, version)
    return _load_nuscenes(str(root), version)


def scene_tokens(dataroot: str | Path, version: str) -> list[str]:
    """Tokens of every scene of `version`, in the order of the scene table."""
    return [rec["token"] for rec in load_nuscenes(dataroot, version).scene]


# --- scenes -------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SceneKeyframes:
    """The 2 Hz keyframes (samples) of one scene and the ego's pose at each.

    sample_tokens: (S,) in time order. t0_us: the first sample's timestamp, microseconds.
    times_s: (S,) float64, seconds since the first sample.
    ego_xy: (S, 2) float64, metres, map frame (nuScenes ego poses are at the rear axle).
    ego_yaw: (S,) float64, radians.
    """

    scene_token: str
    scene_name: str
    location: str
    sample_tokens: tuple[str, ...]
    t0_us: int
    times_s: np.ndarray
    ego_xy: np.ndarray
    ego_yaw: np.ndarray


def quaternion_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw (radians) of quaternions q (..., 4) = (w, x, y, z): the heading of the rotated x axis
    in the x-y plane, as the devkit's `quaternion_yaw`."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def resolve_scene(
    nusc: Any,
    scene: str | int | None,
    scenes: tuple[str, ...],
    rng: np.random.Generator,
) -> dict[str, Any]:
    """The scene record chosen by `scene` (token, name or index), else drawn with `rng`
    uniformly from `scenes` (tokens or names), else from every scene of the version."""
    records = nusc.scene
    by_key = {r["token"]: r for r in records} | {r["name"]: r for r in records}

    def lookup(key: str | int) -> dict[str, Any]:
        if isinstance(key, int):
            if not 0 <= key < len(records):
                raise ConfigError(
                    f"nuScenes scene index {key} is out of range; {nusc.version} has "
                    f"{len(records)} scenes (0..{len(records) - 1})"
                )
            return records[key]
        if key not in by_key:
            names = ", ".join(r["name"] for r in records[:3])
            raise ConfigError(
                f"nuScenes scene {key!r} not found in {nusc.version} "
                f"({len(records)} scenes, e.g. {names}); give a scene token or name"
            )
        return by_key[key]

    if scene is not None:
        return lookup(scene)
    pool = [lookup(s) for s in scenes] if scenes else list(records)
    if not pool:
        raise DataError(f"nuScenes {nusc.version} has no scenes")
    return pool[int(rng.integers(len(pool)))]


def scene_keyframes(nusc: Any, scene_token: str) -> SceneKeyframes:
    """Samples of the scene in time order with the ego pose of their keyframe lidar sweep."""
    try:
        scene = nusc.get("scene", scene_token)
    except KeyError:
        raise ConfigError(f"nuScenes scene token {scene_token!r} not found") from None
    tokens, stamps, xy, quats = [], [], [], []
    tok = scene["first_sample_token"]
    while tok:
        sample = nusc.get("sample", tok)
        data = sample["data"]
        channel = KEYFRAME_CHANNEL if KEYFRAME_CHANNEL in data else min(data, default=None)
        if channel is None:
            raise DataError(f"nuScenes sample {tok} has no keyframe sensor data (ego pose)")
        pose = nusc.get("ego_pose", nusc.get("sample_data", data[channel])["ego_pose_token"])
        tokens.append(tok)
        stamps.append(sample["timestamp"])
        xy.append(pose["translation"][:2])
        quats.append(pose["rotation"])
        tok = sample["next"]
    stamps_arr = np.asarray(stamps, dtype=np.int64)
    location = nusc.get("log", scene["log_token"])["location"]
    return SceneKeyframes(
        scene_token=scene["token"],
        scene_name=scene["name"],
        location=location,
        sample_tokens=tuple(tokens),
        t0_us=int(stamps_arr[0]),
        times_s=(stamps_arr - stamps_arr[0]).astype(np.float64) * 1e-6,
        ego_xy=np.asarray(xy, dtype=np.float64),
        ego_yaw=quaternion_yaw(np.asarray(quats, dtype=np.float64)),
    )


__all__ = [
    "DEVKIT_INSTALL",
    "KEYFRAME_CHANNEL",
    "SceneKeyframes",
    "check_dataroot",
    "devkit",
    "load_nuscenes",
    "one_line",
    "quaternion_yaw",
    "resolve_scene",
    "scene_keyframes",
    "scene_tokens",
]
