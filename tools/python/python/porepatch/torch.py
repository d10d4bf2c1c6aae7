"""PyTorch front ends, DDP-aware: a map-style dataset for ``DataLoader``, the HardNet/HyNet
point-batch sampler, and the Rust stream as an ``IterableDataset`` (:class:`StreamingPatchDataset`,
resumable). torch is imported when this module is.

A HardNet/HyNet training loop, one ``gather_f32`` per batch (the fastest path)::

    import porepatch, porepatch.torch as ppt, torch
    ds = porepatch.open("demo-store", ref="demo")
    sampler = ppt.PointBatchSampler(ds, batch_size=256)          # rank/world from torch.distributed
    for epoch in range(10):
        sampler.set_epoch(epoch)
        for batch in sampler:                                      # 2·256 indices, patch-major
            x = torch.from_numpy(ds.gather_f32(batch))             # (512, 1, 32, 32) float32
            anchors, positives = x[:256], x[256:]

Or through a ``DataLoader`` with workers (each worker re-opens the store)::

    loader = torch.utils.data.DataLoader(ppt.PatchDataset(ds), batch_sampler=sampler,
                                         num_workers=2, collate_fn=ppt.collate)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Iterator, List, Optional, Tuple

import numpy as np
import torch
import torch.utils.data

from . import Dataset, _native
from ._per_process import OpenedHere
from ._torch_stream import StreamingDataLoader, StreamingPatchDataset, _rank_and_world

__all__ = [
    "PatchDataset",
    "PointBatchSampler",
    "StreamingDataLoader",
    "StreamingPatchDataset",
    "collate",
]


class PatchDataset(torch.utils.data.Dataset):
    """Map-style dataset of ``(patch, label)``: patch a ``(1, size, size)`` float32 tensor
    (``normalize`` as :meth:`porepatch.Dataset.gather_f32`), label the patch's 3D point.

    ``indices`` restricts it (e.g. ``ds.split("train")``); item ``j`` is patch ``indices[j]``.
    Safe in a ``DataLoader`` with ``num_workers > 0`` under ``fork`` and ``spawn``: it pickles as
    (store, version id, options), and a process that did not open it (a forked worker
    included) opens its own. A ``DataLoader`` fetches each batch with one parallel gather
    (``__getitems__``); with ``collate_fn=porepatch.torch.collate`` it is also not re-stacked.
    """

    def __init__(
        self,
        dataset: Dataset,
        indices: Optional[Sequence[int]] = None,
        *,
        size: int = 32,
        normalize: str = "per_patch",
    ) -> None:
        self._handle = OpenedHere(dataset)
        self.indices = None if indices is None else np.asarray(indices, dtype=np.int64)
        self.size, self.normalize = int(size), str(normalize)
        self._len = len(dataset)
        self._labels: Optional[np.ndarray] = None

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_labels"] = None  # read again where it is used
        return state

    @property
    def dataset(self) -> Dataset:
        """The dataset, opened in this process."""
        if self._handle.fresh:
            self._labels = None
        return self._handle.get()

    @property
    def labels(self) -> np.ndarray:
        """The label of every patch of the dataset (not only of ``indices``)."""
        ds = self.dataset
        if self._labels is None:
            self._labels = ds.labels
        return self._labels

    def __len__(self) -> int:
        return self._len if self.indices is None else len(self.indices)

    def _global(self, items: Sequence[int]) -> np.ndarray:
        j = np.asarray(items, dtype=np.int64)
        return j if self.indices is None else self.indices[j]

    def __getitem__(self, j: int) -> Tuple[torch.Tensor, int]:
        (patch, label), = self.__getitems__([j])
        return patch, label

    def __getitems__(self, items: Sequence[int]) -> Sequence[Tuple[torch.Tensor, int]]:
        idx = self._global(items)
        x = _batch_tensor((len(idx), 1, self.size, self.size))
        self.dataset.gather_f32(idx, self.size, self.normalize, out=x.numpy())
        labels = self.labels[idx]
        return _Gathered(x, torch.from_numpy(labels.astype(np.int64)))


def _batch_tensor(shape: Tuple[int, ...]) -> torch.Tensor:
    """An empty float32 batch; in a DataLoader worker, in shared memory (as ``default_collate``
    makes its batches there), so sending it to the main process copies nothing."""
    if torch.utils.data.get_worker_info() is None:
        return torch.empty(shape)
    numel = int(np.prod(shape))
    storage = torch.empty(0)._typed_storage()._new_shared(numel, device="cpu")
    return torch.empty(0).new(storage).resize_(shape)


class _Gathered(Sequence):
    """A batch as ``__getitems__`` returns it: the sequence of ``(patch, label)`` samples a
    DataLoader expects, holding the gathered tensors, so :func:`collate` returns them as they
    are instead of stacking the samples again (the samples are made only if asked for)."""

    def __init__(self, x: torch.Tensor, labels) -> None:
        self.x = x
        self.labels = torch.from_numpy(labels) if isinstance(labels, np.ndarray) else labels
        self._samples: Optional[List[Tuple[torch.Tensor, int]]] = None

    def _list(self) -> List[Tuple[torch.Tensor, int]]:
        if self._samples is None:
            self._samples = list(zip(self.x.unbind(0), self.labels.tolist()))
        return self._samples

    def __len__(self) -> int:
        return len(self.labels)

    def __getitem__(self, j):
        return self._list()[j]

    def __iter__(self):
        return iter(self._list())

    def __reduce__(self):
        # From a worker: the pixels in shared memory, the labels (8 KB) inline — a second
        # shared tensor would cost a second file-descriptor hand-over per batch.
        return (_Gathered, (self.x, self.labels.numpy()))


def collate(samples):
    """``collate_fn`` for a ``DataLoader`` over :class:`PatchDataset`: a batch fetched whole
    (``batch_sampler=`` or ``batch_size=``) comes back as ``(x, labels)`` without a copy;
    anything else goes through ``default_collate``."""
    if isinstance(samples, _Gathered):
        return samples.x, samples.labels
    return torch.utils.data.default_collate(samples)


class PointBatchSampler(torch.utils.data.Sampler):
    """HardNet/HyNet point batches: each batch ``views × batch_size`` dataset indices,
    patch-major (``batch[:B]`` the first view of B distinct points, ``batch[B:2B]`` the second,
    …; views from distinct images). ``mode="hynet"`` uses every patch at most once per epoch;
    ``"hardnet"`` draws points with replacement across batches.

    Deterministic in (seed, epoch, rank): the batches equal the Rust ``PointBatchSampler``'s.
    Under DDP each rank takes its own ``batch_size`` points of every global batch of
    ``world_size × batch_size`` distinct points (``rank``/``world_size`` default to
    ``torch.distributed``'s); every rank runs the same number of batches. Call
    :meth:`set_epoch` before each epoch, as with ``DistributedSampler``.
    """

    def __init__(
        self,
        dataset: Dataset,
        batch_size: int = 512,
        *,
        views: int = 2,
        split: str = "train",
        mode: str = "hynet",
        seed: int = 0,
        rank: Optional[int] = None,
        world_size: Optional[int] = None,
    ) -> None:
        self.rank, self.world_size = _rank_and_world(rank, world_size)
        self.batch_size, self.views, self.epoch = int(batch_size), int(views), 0
        self._native = _native.PointBatchSampler(
            dataset._native, split, self.batch_size, self.views, mode, int(seed),
            self.rank, self.world_size,
        )

    def set_epoch(self, epoch: int) -> None:
        """The epoch the next iteration yields."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self._native)

    def __iter__(self) -> Iterator[List[int]]:
        for row in self._native.epoch(self.epoch):
            yield row.tolist()

    def batches(self, epoch: Optional[int] = None) -> np.ndarray:
        """Every batch of ``epoch`` (default: the current one) as a (batches, views × batch_size)
        uint32 array, without the per-batch Python lists."""
        return self._native.epoch(self.epoch if epoch is None else int(epoch))

    def labels(self, step: int, epoch: Optional[int] = None) -> np.ndarray:
        """The ``batch_size`` points of batch ``step``."""
        return self._native.batch(self.epoch if epoch is None else int(epoch), int(step))[1]

