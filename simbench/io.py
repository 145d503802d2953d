"""Atomic, pickle-free file writing and reading."""

from __future__ import annotations

import fcntl
import io
import json
import os
import stat
import tempfile
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from simbench.errors import DataError, InputFileError


@contextmanager
def exclusive_dir(root: str | Path, busy: str) -> Iterator[None]:
    """Hold an advisory lock on the existing directory `root` while the block runs, so that
    two processes never write it at once; a held lock raises DataError(`busy`)."""
    fd = os.open(root, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DataError(busy) from None
        yield
    finally:
        os.close(fd)


def parse_json(text: str | bytes, where: str) -> Any:
    """`json.loads(text)`; malformed, non-UTF-8 or absurdly nested text (a RecursionError in
    the decoder) raises `DataError` naming `where` instead of a traceback."""
    try:
        return json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{where} is corrupted: {exc}") from None
    except RecursionError:
        raise DataError(f"{where} is corrupted: JSON nested too deeply") from None


def read_json(path: str | Path, what: str = "file") -> Any:
    """The JSON value in file `path`; a missing, unreadable or corrupted file is a
    `DataError` naming it (`what` says what the file is, e.g. "manifest")."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DataError(f"no {what} at {path}") from None
    except OSError as exc:
        raise DataError(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    return parse_json(raw, f"{what} {path}")


def check_replaceable(path: str | Path) -> None:
    """Refuse to write over `path` when it exists and is not a regular file (a device node,
    a FIFO, a socket, a directory): renaming a new file onto it would destroy it."""
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return
    except OSError as exc:
        raise InputFileError(f"cannot check output {path}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(mode):
        what = "a directory" if stat.S_ISDIR(mode) else "not a regular file"
        raise InputFileError(f"output {path} exists and is {what}; give a regular file name")


def check_writable_dir(path: str | Path, what: str = "output directory") -> None:
    """Refuse, before any work, a directory `path` that could not be written: the directory
    or its nearest existing parent must be a directory in which a file can be created (a
    probe file is made and removed; permission bits alone miss read-only mounts)."""
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                raise InputFileError(f"{what} {path}: {p} is not a directory")
            try:
                fd, probe = tempfile.mkstemp(dir=p, prefix=".write-probe-")
            except OSError as exc:
                raise InputFileError(
                    f"{what} {path} is not writable ({p}: {exc.strerror or exc})"
                ) from None
            os.close(fd)
            os.unlink(probe)
            return


def _umask_mode() -> int:
    """The mode a plain `open()` would give a new file (mkstemp's temp files are 0600)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write `data` to `path` atomically: a temp file in the same directory, then rename."""
    path = Path(path)
    check_replaceable(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path: str | Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def atomic_savez(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """Save arrays as an uncompressed .npz atomically, byte-deterministic for equal inputs."""
    path = Path(path)
    check_replaceable(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        # Write the zip by hand with a fixed timestamp so equal arrays give equal bytes.
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
            for name in sorted(arrays):
                info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                with zf.open(info, "w", force_zip64=True) as f:
                    # asarray, not ascontiguousarray: the latter turns 0-d arrays into 1-d.
                    np.lib.format.write_array(
                        f, np.asarray(arrays[name], order="C"), allow_pickle=False
                    )  # no pickle anywhere: an object array is refused on write too
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_npz_bytes(data: bytes, where: str | Path) -> dict[str, np.ndarray]:
    """Every array of the .npz file content `data` (pickle disabled); `where` names it in
    the error of a damaged file."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as arrays:
            return {k: arrays[k] for k in arrays.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise InputFileError(f"cannot read {where}: {exc}") from None


def load_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Load every array of an .npz file (pickle disabled)."""
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise InputFileError(f"cannot read {path}: {exc}") from None


def writable_dir(root: str | Path) -> Path:
    """`root` as a directory this process can write files in, created if missing.

    Raises `InputFileError` when `root` is a file, or when a file cannot be made in it (a
    probe file is created and removed: permission bits alone miss read-only mounts).
    """
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise InputFileError(f"output path exists and is not a directory: {root}")
    try:
        root.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=root, prefix=".write-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise InputFileError(f"output directory is not writable: {root} ({exc.strerror})") from None
    return root
