"""Type stubs of the native module (the documented API is ``porepatch.Dataset``)."""

from typing import List, Optional, Tuple

import numpy as np

__version__: str

class ShardPixels:
    """Keeps one shard's memory map alive: the base of arrays borrowing its pixels."""

class Dataset:
    def __len__(self) -> int: ...
    def patch(self, i: int) -> np.ndarray: ...
    def gather(self, indices: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray: ...
    def gather_f32(
        self,
        indices: np.ndarray,
        size: int = 32,
        normalize: str = "per_patch",
        out: Optional[np.ndarray] = None,
    ) -> np.ndarray: ...
    def labels(self) -> np.ndarray: ...
    def num_labels(self) -> int: ...
    def patches_of(self, label: int) -> np.ndarray: ...
    def split(self, name: str) -> np.ndarray: ...
    def pairs(self, hard: bool = False) -> Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]]: ...
    def table_bytes(self, name: str) -> Optional[bytes]: ...
    def manifest_json(self) -> str: ...
    @property
    def id(self) -> str: ...
    @property
    def num_shards(self) -> int: ...

class PointBatchSampler:
    def __init__(
        self,
        dataset: Dataset,
        split: str = "train",
        batch_size: int = 512,
        views: int = 2,
        mode: str = "hynet",
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
    ) -> None: ...
    def __len__(self) -> int: ...
    def batch(self, epoch: int, step: int) -> Tuple[np.ndarray, np.ndarray]: ...
    def epoch(self, epoch: int) -> np.ndarray: ...

class BatchPixels:
    """Owns one streamed batch's pixels: the base of its array; hands them back when freed."""

class Stream:
    def __init__(
        self,
        dataset: Dataset,
        state: str,
        options: str,
        *,
        world_size: int = 1,
        rank: int = 0,
        workers: int = 1,
        worker: Optional[int] = None,
        batch_size: int = 1024,
        dtype: str = "float32",
        size: int = 32,
        normalize: str = "per_patch",
        prefetch: int = 2,
    ) -> None: ...
    @property
    def steps(self) -> int: ...
    def state(self) -> str: ...
    def next(
        self,
    ) -> Optional[Tuple[int, int, np.ndarray, np.ndarray, np.ndarray, str]]: ...

def check_stream_state(dataset: Dataset, state: str, options: str) -> None: ...

def fpr_at_recall(distances: np.ndarray, is_match: np.ndarray, recall: float, compat: str) -> float: ...
def roc_auc(distances: np.ndarray, is_match: np.ndarray) -> float: ...
def average_precision(distances: np.ndarray, is_match: np.ndarray) -> float: ...
def l2_distances(descriptors: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray: ...

def open(
    store: str,
    reference: str,
    cache_dir: Optional[str] = None,
    cache_limit: Optional[str] = None,
    settings: List[Tuple[str, str]] = ...,
) -> Dataset: ...
