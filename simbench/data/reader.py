"""Reading datasets: `open_dataset(DIR)` → a random-access sequence of `Keyframe`s."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, overload

import numpy as np

from simbench.config import from_dict
from simbench.data.keyframe import Keyframe
from simbench.data.manifest import ShardRecord, load_manifest, shard_records
from simbench.data.shard import ShardReader, file_sha256
from simbench.errors import DataError
from simbench.perception.config import NoiseConfig
from simbench.perception.raster import raster_channels
from simbench.roads.patch import BevRange

MAX_OPEN_SHARDS = 16


class Dataset(Sequence[Keyframe]):
    """The keyframes of a generated dataset, in (scene, step) order.

    len(ds) keyframes; ds[i] reads keyframe i from its shard (a few small zip members, no
    whole-shard decode). At most `MAX_OPEN_SHARDS` shard files are kept open. Safe to hand to
    torch DataLoader workers: open files are not carried across processes.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.manifest: dict[str, Any] = load_manifest(self.root)
        self.shards: list[ShardRecord] = shard_records(self.manifest)
        counts = [s.counts["keyframes"] for s in self.shards]
        self._offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._readers: OrderedDict[int, ShardReader] = OrderedDict()

    # --- metadata --------------------------------------------------------------------------
    @property
    def config(self) -> dict[str, Any]:
        """The fully resolved scenario the dataset was made from."""
        return self.manifest["config"]

    @property
    def bev(self) -> BevRange:
        return BevRange(**self.config["patch"]["bev"])

    @property
    def num_points(self) -> int:
        return int(self.config["patch"]["num_points"])

    @property
    def raster_channels(self) -> int:
        """Channels C of the keyframes' (C, H, W) rasters: 5, or 6 with the sensor's cue
        (from the manifest's noise table; without one, from the first keyframe)."""
        noise = self.config.get("noise")
        if isinstance(noise, dict):
            return raster_channels(from_dict(NoiseConfig, noise, "noise"))
        if len(self) == 0:
            raise DataError(f"dataset {self.root} has no keyframes to read a raster from")
        return int(self[0].raster.shape[0])

    @property
    def num_scenes(self) -> int:
        return int(self.manifest["totals"]["scenes"])

    def locate(self, i: int) -> tuple[int, int]:
        """(shard position, keyframe within the shard) of keyframe `i`."""
        shard = int(np.searchsorted(self._offsets, i, side="right")) - 1
        return shard, i - int(self._offsets[shard])

    # --- access ----------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self._offsets[-1])

    @overload
    def __getitem__(self, i: int) -> Keyframe: ...
    @overload
    def __getitem__(self, i: slice) -> list[Keyframe]: ...
    def __getitem__(self, i: int | slice) -> Keyframe | list[Keyframe]:
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        n = len(self)
        i = int(i)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"keyframe {i} out of range for a dataset of {n}")
        shard, k = self.locate(i)
        return self._reader(shard).read(k)

    def __iter__(self) -> Iterator[Keyframe]:
        for i in range(len(self)):
            yield self[i]

    def _reader(self, shard: int) -> ShardReader:
        reader = self._readers.get(shard)
        if reader is None:
            path = self.root / self.shards[shard].file
            if not path.is_file():
                raise DataError(f"shard {path} listed in the manifest is missing")
            reader = ShardReader(path)
            if len(reader) != self.shards[shard].counts["keyframes"]:
                raise DataError(
                    f"shard {path} holds {len(reader)} keyframes, the manifest says "
                    f"{self.shards[shard].counts['keyframes']}; the manifest does not belong "
                    "to this data"
                )
            self._readers[shard] = reader
            if len(self._readers) > MAX_OPEN_SHARDS:
                _, oldest = self._readers.popitem(last=False)
                oldest.close()
        else:
            self._readers.move_to_end(shard)
        return reader

    def verify(self) -> None:
        """Check every shard's size and sha256 against the manifest; a mismatch raises
        `DataError` naming the shard."""
        for rec in self.shards:
            path = self.root / rec.file
            if not path.is_file():
                raise DataError(f"shard {rec.file} is missing from {self.root}")
            if path.stat().st_size != rec.bytes or file_sha256(path) != rec.sha256:
                raise DataError(
                    f"shard {rec.file} in {self.root} is corrupted (checksum differs from the "
                    "manifest); regenerate it with the same `simbench generate` command"
                )

    def close(self) -> None:
        for reader in self._readers.values():
            reader.close()
        self._readers.clear()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_readers"] = OrderedDict()
        return state


def open_dataset(root: str | Path, verify: bool = False) -> Dataset:
    """Open the dataset in `root` (a directory with `manifest.json`).

    verify: also check every shard's sha256 against the manifest (reads all the data).
    Raises `DataError` when the directory is not a complete dataset, has an unsupported
    schema version, or (with verify) a shard is corrupted.
    """
    ds = Dataset(root)
    if verify:
        ds.verify()
    return ds
