"""``porepatch.torch.StreamingPatchDataset`` and ``StreamingDataLoader``: the Rust stream
(SPEC.md §9) as a PyTorch ``IterableDataset``, split over ranks and ``DataLoader`` workers,
resumable from a ``state_dict``."""

from __future__ import annotations

import json
from typing import Any, Dict, Iterator, Optional

import torch
import torch.utils.data

from . import Dataset, _native
from ._errors import InputError
from ._per_process import OpenedHere

STATE_FORMAT = "porepatch-stream/1"


def _rank_and_world(rank: Optional[int], world_size: Optional[int]):
    dist = torch.distributed
    live = dist.is_available() and dist.is_initialized()
    if world_size is None:
        world_size = dist.get_world_size() if live else 1
    if rank is None:
        rank = dist.get_rank() if live else 0
    return int(rank), int(world_size)


class StreamingPatchDataset(torch.utils.data.IterableDataset):
    """The version's stream (SPEC.md §9) as an ``IterableDataset`` of whole batches.

    Each item is one step's batch for this rank, a dict:

    - ``"patches"``: ``(b, 1, size, size)`` float32 (``dtype="float32"``, ``normalize`` as
      :meth:`porepatch.Dataset.gather_f32`) or ``(b, 64, 64)`` uint8 (``dtype="uint8"``);
    - ``"labels"``: int64, the label of each patch — for a point stream (``views=k ≥ 2``) the
      ``batch_size`` distinct labels, with ``k·batch_size`` patches patch-major (``patches[:B]``
      one view of each label, ``patches[B:2B]`` another…);
    - ``"indices"``: int64 dataset indices of the patches;
    - ``"epoch"``, ``"step"``: where the batch lies in the stream;
    - ``"state"``: the resume state once this batch is taken (what :meth:`state_dict` returns
      after it).

    The order is a pure function of the version, the order options (``seed``, ``shuffle``,
    ``partitions``, ``block_shards``, ``chunk``, ``tail``, ``split``, ``views``,
    ``view_mode``) and the epoch — never of the number of ranks or workers. Under DDP (rank
    and world size from ``torch.distributed`` unless given) every rank runs the same number of
    steps of ``batch_size`` samples, disjoint within an epoch (``tail="drop"``). In a
    ``DataLoader`` with ``num_workers=K`` (``batch_size=None``), worker w makes steps
    t ≡ w (mod K), which the loader yields in step order; each worker re-opens the version.

    Resume: :meth:`state_dict` is where the consumer is — after the last batch iterated in this
    process, or the last one :meth:`record` was given (:class:`StreamingDataLoader` records each
    batch it yields, for loaders with workers). :meth:`load_state_dict` makes the next
    iteration start there, replaying nothing, on any number of ranks and workers.
    :meth:`set_epoch` moves to the start of an epoch (keeping a resumed position within it).
With ``persistent_workers=True`` the workers keep the copy they started with (each moves on to
the next epoch when its share ends): load a state before the loader's first iteration.

        ds = porepatch.open("demo-store", ref="demo")
        stream = ppt.StreamingPatchDataset(ds, batch_size=1024, seed=7)
        loader = ppt.StreamingDataLoader(stream, num_workers=2)
        for epoch in range(10):
            stream.set_epoch(epoch)
            for batch in loader:
                x, y = batch["patches"], batch["labels"]
                ...
            torch.save(loader.state_dict(), "stream.pt")
    """

    def __init__(
        self,
        dataset: Dataset,
        batch_size: int = 1024,
        *,
        split: Optional[str] = "train",
        seed: int = 0,
        shuffle: bool = True,
        partitions: int = 1,
        block_shards: int = 4,
        chunk: int = 1,
        tail: str = "drop",
        views: int = 0,
        view_mode: str = "cycle",
        dtype: str = "float32",
        size: int = 32,
        normalize: str = "per_patch",
        prefetch: int = 2,
        rank: Optional[int] = None,
        world_size: Optional[int] = None,
    ) -> None:
        super().__init__()
        self._handle = OpenedHere(dataset)
        self.version = dataset.id
        self.options: Dict[str, Any] = {
            "seed": int(seed),
            "partitions": int(partitions),
            "block_shards": int(block_shards),
            "chunk": int(chunk),
            "tail": str(tail),
            "shuffle": bool(shuffle),
            "split": None if split in (None, "all") else str(split),
            "views": int(views),
            "view_mode": str(view_mode),
        }
        self.rank, self.world_size = _rank_and_world(rank, world_size)
        self.batch_size = int(batch_size)
        self._decode = {"dtype": str(dtype), "size": int(size), "normalize": str(normalize),
                        "prefetch": int(prefetch)}
        self._state = self._start_of(0)
        self._stream(1, None)  # refuses bad options now, not in a worker

    def _start_of(self, epoch: int) -> Dict[str, Any]:
        return {"format": STATE_FORMAT, "version": self.version, "options": dict(self.options),
                "epoch": int(epoch), "samples_seen": 0}

    def _stream(self, workers: int, worker: Optional[int]) -> "_native.Stream":
        return _native.Stream(
            self._handle.get()._native, json.dumps(self._state), json.dumps(self.options),
            world_size=self.world_size, rank=self.rank, workers=workers, worker=worker,
            batch_size=self.batch_size, **self._decode,
        )

    @property
    def epoch(self) -> int:
        """The epoch the next iteration streams."""
        return int(self._state["epoch"])

    def set_epoch(self, epoch: int) -> None:
        """Streams ``epoch`` next, from its start — or from the resumed position when the state
        is already within ``epoch`` (after :meth:`load_state_dict`, or an interrupted epoch)."""
        if int(epoch) != self.epoch:
            self._state = self._start_of(int(epoch))

    def state_dict(self) -> Dict[str, Any]:
        """The resume state (SPEC.md §9.3: version, options, epoch, samples seen by all ranks)."""
        return dict(self._state, options=dict(self._state["options"]))

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        """Resumes from ``state`` (refused, saying what differs, when another version or other
        order options saved it; the rank count, workers and batch size may differ)."""
        text = json.dumps(state)
        _native.check_stream_state(self._handle.get()._native, text, json.dumps(self.options))
        self._state = json.loads(text)

    def record(self, batch: Dict[str, Any]) -> None:
        """Marks ``batch`` (an item of this stream) as taken: :meth:`state_dict` is then the
        position after it. For a ``DataLoader`` with workers, whose iteration runs in other
        processes (:class:`StreamingDataLoader` calls it for you)."""
        state = batch.get("state") if isinstance(batch, dict) else None
        if not isinstance(state, dict) or state.get("version") != self.version:
            raise InputError("record() takes a batch this stream yielded")
        self._state = state

    def __len__(self) -> int:
        """Steps (batches) this rank runs from the current position to the epoch's end."""
        return int(self._stream(1, None).steps)

    def __iter__(self) -> Iterator[Dict[str, Any]]:
        info = torch.utils.data.get_worker_info()
        workers, worker = (1, None) if info is None else (info.num_workers, info.id)
        stream = self._stream(workers, worker)
        while True:
            item = stream.next()
            if item is None:
                # The epoch is done: in this process (or a persistent worker) the next
                # iteration streams the next epoch.
                self._state = json.loads(stream.state())
                return
            epoch, step, labels, indices, pixels, state = item
            self._state = json.loads(state)
            yield {
                "patches": torch.from_numpy(pixels),
                "labels": torch.from_numpy(labels.astype("int64")),
                "indices": torch.from_numpy(indices.astype("int64")),
                "epoch": epoch,
                "step": step,
                "state": self._state,
            }


class StreamingDataLoader(torch.utils.data.DataLoader):
    """A ``DataLoader`` over a :class:`StreamingPatchDataset` (``batch_size=None``: the
    dataset's items are batches already) that records each batch it yields, so that
    :meth:`state_dict` is the consumer's position even when workers do the iterating."""

    def __init__(self, dataset: StreamingPatchDataset, **kwargs: Any) -> None:
        if not isinstance(dataset, StreamingPatchDataset):
            raise InputError("StreamingDataLoader streams a StreamingPatchDataset")
        if kwargs.setdefault("batch_size", None) is not None:
            raise InputError("batch_size is the stream's: leave the DataLoader's at None")
        if kwargs.get("in_order", True) is False:
            raise InputError("the stream's state needs batches in step order (in_order=True)")
        super().__init__(dataset, **kwargs)

    def __iter__(self) -> Iterator[Dict[str, Any]]:
        for batch in super().__iter__():
            self.dataset.record(batch)
            yield batch

    def state_dict(self) -> Dict[str, Any]:
        """The stream's resume state (:meth:`StreamingPatchDataset.state_dict`)."""
        return self.dataset.state_dict()

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        """Resumes the stream (:meth:`StreamingPatchDataset.load_state_dict`)."""
        self.dataset.load_state_dict(state)
