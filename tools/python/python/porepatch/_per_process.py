"""A dataset handle that crosses into DataLoader workers: it pickles as (store, version id,
options) and the process that uses it opens its own (a forked worker included, whose inherited
copy shares file descriptors and thread pools with the parent)."""

from __future__ import annotations

import os
from typing import Optional

from . import Dataset


class OpenedHere:
    """``dataset`` for this process: the given one in the process that made the handle, a
    re-opened one (exactly the same version) anywhere else."""

    def __init__(self, dataset: Dataset) -> None:
        self._dataset: Optional[Dataset] = dataset
        self._args = dataset._args[:1] + (dataset.id,) + dataset._args[2:]
        self._pid = os.getpid()

    def __getstate__(self) -> dict:
        return {"_dataset": None, "_args": self._args, "_pid": None}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)

    @property
    def fresh(self) -> bool:
        """Whether the next :meth:`get` opens the dataset (the cached derived data is stale)."""
        return self._dataset is None or self._pid != os.getpid()

    def get(self) -> Dataset:
        """The dataset, opened in this process."""
        if self.fresh:
            store, version, cache_dir, cache_limit, options = self._args
            self._dataset = Dataset(
                store, version, cache_dir=cache_dir, cache_limit=cache_limit, options=options
            )
            self._pid = os.getpid()
        return self._dataset
