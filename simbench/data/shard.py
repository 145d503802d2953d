"""Shard files: many keyframes in one deterministic, pickle-free zip of .npy members.

A shard is an ordinary `.npz` (readable with `np.load(path, allow_pickle=False)`) whose
members are ``index/scene_index``, ``index/step`` (one entry per keyframe) and
``kf<k:05d>/<field>`` for keyframe k and every `Keyframe` field, except that the symmetric
``obs_cov`` (M, 2N, 2N) is stored as its upper triangle ``obs_cov_triu`` (M, 2N(2N+1)/2), row
by row (`np.triu_indices` order), which halves the largest member. The optional fields
(`OPTIONAL_FIELDS`) are members only for the keyframes that carry them. Each member is stored
deflate-compressed with a fixed timestamp, so equal keyframes give equal bytes, and a single
keyframe is read without decoding the rest of the shard.
"""

from __future__ import annotations

import hashlib
import io
import os
import tempfile
import zipfile
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from simbench.data.keyframe import FIELDS, OPTIONAL_FIELDS, Keyframe
from simbench.errors import DataError

# zlib level 1: within a few percent of level 6 on these arrays and several times faster.
COMPRESS_LEVEL = 1
_EPOCH = (1980, 1, 1, 0, 0, 0)
FILE_MODE = 0o644  # mkstemp creates 0600 files; datasets are meant to be shared


PACKED_COV = "obs_cov_triu"


def member_name(k: int, field: str) -> str:
    return f"kf{k:05d}/{field}.npy"


def _members(kf: Keyframe) -> dict[str, np.ndarray]:
    """The on-disk arrays of a keyframe: its fields, with obs_cov packed."""
    arrays = kf.to_arrays()
    cov = arrays.pop("obs_cov")
    iu = np.triu_indices(cov.shape[1])
    arrays[PACKED_COV] = cov[:, iu[0], iu[1]]
    return arrays


def _unpack_cov(packed: np.ndarray, num_points: int) -> np.ndarray:
    d = 2 * num_points
    iu = np.triu_indices(d)
    cov = np.zeros((len(packed), d, d), packed.dtype)
    cov[:, iu[0], iu[1]] = packed
    cov[:, iu[1], iu[0]] = packed
    return cov


def write_shard(path: str | Path, keyframes: Sequence[Keyframe]) -> str:
    """Write `keyframes` to `path` atomically (temp file + rename); returns the sha256 hex."""
    path = Path(path)
    members: list[tuple[str, np.ndarray]] = [
        ("index/scene_index.npy", np.array([kf.scene_index for kf in keyframes], np.int64)),
        ("index/step.npy", np.array([kf.step for kf in keyframes], np.int64)),
    ]
    for k, kf in enumerate(keyframes):
        members.extend((member_name(k, name), a) for name, a in _members(kf).items())
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        digest = hashlib.sha256()
        with os.fdopen(fd, "w+b") as f:
            with zipfile.ZipFile(f, "w") as zf:
                for name, array in members:
                    buf = io.BytesIO()
                    # Not ascontiguousarray: it turns 0-d arrays into 1-d ones.
                    np.lib.format.write_array(buf, np.asarray(array, order="C"), allow_pickle=False)
                    info = zipfile.ZipInfo(name, date_time=_EPOCH)
                    zf.writestr(info, buf.getvalue(), zipfile.ZIP_DEFLATED, COMPRESS_LEVEL)
            f.flush()
            os.fsync(f.fileno())
            f.seek(0)
            for chunk in iter(lambda: f.read(1 << 20), b""):
                digest.update(chunk)
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return digest.hexdigest()


def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


class ShardReader:
    """Random access to the keyframes of one shard. The zip is opened on first use, and again
    in each process that uses it (safe under fork and spawn)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._zip: zipfile.ZipFile | None = None
        self._pid = 0
        self._scene_index: np.ndarray | None = None

    def _open(self) -> zipfile.ZipFile:
        # A forked process (a DataLoader worker) shares the parent's file offset: reopen.
        if self._zip is not None and self._pid != os.getpid():
            self._zip = None
        if self._zip is None:
            self._pid = os.getpid()
            try:
                self._zip = zipfile.ZipFile(self.path)
            except (OSError, zipfile.BadZipFile) as exc:
                raise DataError(f"cannot read shard {self.path}: {exc}") from None
        return self._zip

    def _read(self, name: str) -> np.ndarray:
        zf = self._open()
        try:
            with zf.open(name) as f:
                array = np.lib.format.read_array(f, allow_pickle=False)
                # Reading to the end makes zipfile check the member's CRC-32.
                if f.read():
                    raise ValueError("trailing bytes after the array")
                return array
        except KeyError:
            raise DataError(f"shard {self.path} lacks member {name!r}") from None
        except (OSError, ValueError, zipfile.BadZipFile, EOFError, zlib.error) as exc:
            raise DataError(f"shard {self.path} is corrupted ({name}): {exc}") from None

    @property
    def scene_index(self) -> np.ndarray:
        """(F,) int64, the scene of each keyframe in the shard."""
        if self._scene_index is None:
            self._scene_index = self._read("index/scene_index.npy")
        return self._scene_index

    def __len__(self) -> int:
        return len(self.scene_index)

    def read(self, k: int) -> Keyframe:
        """Keyframe `k` of this shard (0-based)."""
        if not 0 <= k < len(self):
            raise IndexError(f"keyframe {k} out of range for shard {self.path} ({len(self)})")
        arrays = {name: self._read(member_name(k, name)) for name in FIELDS if name != "obs_cov"}
        names = self._open().NameToInfo
        for name in OPTIONAL_FIELDS:
            if member_name(k, name) in names:
                arrays[name] = self._read(member_name(k, name))
        packed = self._read(member_name(k, PACKED_COV))
        arrays["obs_cov"] = _unpack_cov(packed, arrays["gt_points"].shape[1])
        return Keyframe.from_arrays(arrays, where=f"shard {self.path} keyframe {k}")

    def close(self) -> None:
        if self._zip is not None:
            self._zip.close()
            self._zip = None
