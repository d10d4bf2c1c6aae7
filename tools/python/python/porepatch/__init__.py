"""PorePatch datasets from Python, on the Rust reference implementation.

    import porepatch
    ds = porepatch.open("demo-store", ref="demo")       # a path, or s3://, gs://, az://, http(s)://
    p = ds[0]                                           # (64, 64) uint8, read-only, no copy
    views = ds.patches_of(ds.labels[0])                 # the patches of one 3D point
    batch = ds.gather_f32(views)                        # (k, 1, 32, 32) float32, per-patch normalized

Pixels are borrowed from the shards' memory maps: ``ds[i]`` copies nothing and stays valid
after ``ds`` is gone. Gathers run in parallel in Rust with the GIL released. ``porepatch.torch``
has the PyTorch datasets and samplers; ``porepatch.eval`` the FPR95/AUC/AP metrics. Errors are
``porepatch.Error`` subclasses (see ``porepatch._errors``) carrying the library's message.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any, Dict, Optional, Sequence, Union

import numpy as np

from . import _native
from ._errors import Error, InputError, IntegrityError, NotFoundError, StoreError

if TYPE_CHECKING:  # pragma: no cover
    import pyarrow

__version__: str = _native.__version__

__all__ = [
    "open",
    "Dataset",
    "Error",
    "NotFoundError",
    "InputError",
    "IntegrityError",
    "StoreError",
]

IndexLike = Union[Sequence[int], np.ndarray]

_TABLES = ("subjects", "cameras", "points")


def _indices(indices: IndexLike) -> np.ndarray:
    """uint32 or int64, contiguous: the two layouts the native gathers take."""
    a = np.asarray(indices)
    if a.ndim != 1:
        raise InputError(f"indices must be one-dimensional, got shape {a.shape}")
    if a.dtype == np.uint32:
        return np.ascontiguousarray(a)
    if a.size and not np.issubdtype(a.dtype, np.integer):
        raise InputError(f"indices must be integers, got dtype {a.dtype}")
    return np.ascontiguousarray(a, dtype=np.int64)


def open(
    store: str,
    ref: str = "main",
    *,
    cache_dir: Optional[str] = None,
    cache_limit: Optional[Union[int, str]] = None,
    options: Optional[Dict[str, str]] = None,
) -> "Dataset":
    """Opens version ``ref`` (a ref name or a version id) of ``store``.

    ``store`` is a directory or a store URL (``s3://bucket/prefix``, ``gs://``, ``az://``,
    ``http(s)://``, ``memory://``); a remote store is read through a verified local cache in
    ``cache_dir`` holding at most ``cache_limit`` bytes (an int, or ``"2g"``, ``"500mb"``).
    ``options`` are the store's settings, as the CLI's ``--store-option KEY=VALUE`` (SPEC.md
    §2.8: ``endpoint``, ``region``, ``allow_http``, credentials, ``retries``, …).

        ds = porepatch.open("s3://porepatch/pp", ref="v4", cache_dir="/tmp/pp", cache_limit="2g")
    """
    return Dataset(store, ref, cache_dir=cache_dir, cache_limit=cache_limit, options=options)


class Dataset:
    """One version of a PorePatch dataset: N patches of 64×64 uint8, each labelled with its
    3D point; the patches of a label are one contiguous index range.

    Pickles as (store, version id, options) and re-opens on unpickling, so it crosses into
    ``DataLoader`` workers under both ``fork`` and ``spawn`` — and a worker opens exactly this
    version even if the ref has moved since.
    """

    def __init__(
        self,
        store: str,
        ref: str = "main",
        *,
        cache_dir: Optional[str] = None,
        cache_limit: Optional[Union[int, str]] = None,
        options: Optional[Dict[str, str]] = None,
    ) -> None:
        settings = sorted((str(k), str(v)) for k, v in (options or {}).items())
        self._args = (str(store), str(ref), cache_dir, cache_limit, dict(settings))
        limit = None if cache_limit is None else str(cache_limit)
        dir_ = None if cache_dir is None else str(cache_dir)
        self._native = _native.open(str(store), str(ref), dir_, limit, settings)

    def __reduce__(self) -> Any:
        store, _, cache_dir, cache_limit, options = self._args
        return (_reopen, (store, self.id, cache_dir, cache_limit, options))

    def __repr__(self) -> str:
        return f"porepatch.Dataset({self._args[0]!r}, ref={self._args[1]!r}: {len(self)} patches, id {self.id[:12]}…)"

    def __len__(self) -> int:
        return len(self._native)

    def __getitem__(self, i: int) -> np.ndarray:
        """Patch ``i`` (negative counts from the end): a read-only (64, 64) uint8 array that
        borrows the shard's memory map (no copy)."""
        return self._native.patch(int(i))

    @property
    def id(self) -> str:
        """The version id (64 hex digits)."""
        return self._native.id

    @property
    def num_labels(self) -> int:
        """The number of labels (3D points)."""
        return self._native.num_labels()

    @property
    def num_shards(self) -> int:
        """The number of shards."""
        return self._native.num_shards

    @property
    def labels(self) -> np.ndarray:
        """The label of every patch, uint32 (computed on each access: keep it)."""
        return self._native.labels()

    def gather(self, indices: IndexLike, *, out: Optional[np.ndarray] = None) -> np.ndarray:
        """Patches ``indices`` as a (n, 64, 64) uint8 array (into ``out`` when given: C-contiguous,
        that shape). Parallel, GIL released.

            ds.gather([0, 5, 7]).shape                  # (3, 64, 64)
        """
        return self._native.gather(_indices(indices), out)

    def gather_f32(
        self,
        indices: IndexLike,
        size: int = 32,
        normalize: str = "per_patch",
        *,
        out: Optional[np.ndarray] = None,
    ) -> np.ndarray:
        """Patches ``indices`` as (n, 1, size, size) float32: ``size`` 64, or 32 (the exact mean of
        each 2×2 block); ``normalize`` ``"per_patch"`` (zero mean, unit population standard
        deviation: L2Net/HardNet's input), ``"unit"`` (/255) or ``"none"`` (0–255). Into ``out``
        when given. Bit-identical to the Rust ``Dataset::gather_f32`` (SPEC.md §6.2).

            x = ds.gather_f32(np.arange(1024))          # a HardNet batch: (1024, 1, 32, 32) float32
        """
        return self._native.gather_f32(_indices(indices), int(size), str(normalize), out)

    def patches_of(self, label: int) -> np.ndarray:
        """The patches of ``label`` (uint32, one contiguous range, in image order)."""
        return self._native.patches_of(int(label))

    def split(self, name: str) -> np.ndarray:
        """The patches of the subjects in split ``name``: ``"train"``, ``"test"``, ``"holdout"`` or
        ``"all"`` (uint32, ascending)."""
        return self._native.split(str(name))

    def pairs(self) -> np.ndarray:
        """The verification pairs: a structured array with fields ``patch_a``, ``patch_b``
        (uint32) and ``is_match`` (bool)."""
        return _pairs(self._native.pairs(False))

    def pairs_hard(self) -> Optional[np.ndarray]:
        """The mined hard verification pairs (as :meth:`pairs`), or ``None`` when the version has
        none."""
        got = self._native.pairs(True)
        return None if got is None else _pairs(got)

    def points(self) -> "pyarrow.Table":
        """The points table (one row per label) as a pyarrow Table."""
        return self._table("points")

    def cameras(self) -> "pyarrow.Table":
        """The cameras table as a pyarrow Table."""
        return self._table("cameras")

    def subjects(self) -> "pyarrow.Table":
        """The subjects table as a pyarrow Table."""
        return self._table("subjects")

    def _table(self, name: str) -> "pyarrow.Table":
        import pyarrow as pa
        import pyarrow.parquet as pq

        data = self._native.table_bytes(name)
        if data is None:  # the three base tables are required: open checked them
            raise NotFoundError(f"the version has no {name} table")
        return pq.read_table(pa.BufferReader(data))

    @property
    def manifest(self) -> Dict[str, Any]:
        """The manifest (SPEC.md §5) as a dict."""
        return json.loads(self._native.manifest_json())

    def info(self) -> Dict[str, Any]:
        """A summary: id, dataset, label, format, counts (patches, labels, shards, subjects) and the
        manifest's stats."""
        m = self.manifest
        return {
            "id": self.id,
            "dataset": m.get("dataset"),
            "label": m.get("label"),
            "format": m.get("format"),
            "created": m.get("created"),
            "patches": len(self),
            "labels": self.num_labels,
            "shards": self.num_shards,
            "stats": m.get("stats"),
        }


def _reopen(store: str, ref: str, cache_dir: Optional[str], cache_limit: Any, options: Any) -> Dataset:
    return Dataset(store, ref, cache_dir=cache_dir, cache_limit=cache_limit, options=options)


def _pairs(columns: Any) -> np.ndarray:
    a, b, m = columns
    out = np.empty(len(a), dtype=[("patch_a", "<u4"), ("patch_b", "<u4"), ("is_match", "?")])
    out["patch_a"], out["patch_b"], out["is_match"] = a, b, m
    return out
