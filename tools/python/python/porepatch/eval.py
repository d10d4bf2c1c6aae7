"""Descriptor evaluation (SPEC.md §8): the Rust evaluator's metrics on numpy arrays, and
``evaluate`` for any descriptor function — a torch model included.

    from porepatch.eval import evaluate, fpr_at_recall
    report = evaluate(ds, lambda x: model(torch.from_numpy(x)).detach().numpy())
    report["fpr95"], report["auc"], report["ap"]
    sift = describe(ds.gather(range(100)), "psift")     # (100, 512) float32, a built-in baseline

Distances are L2; smaller means "more likely the same point". The results equal
``porepatch eval`` on the same pairs (the same distance sums, the same metric code).
"""

from __future__ import annotations

from typing import Any, Callable, Dict

import numpy as np

from . import Dataset, InputError, _native

__all__ = ["fpr_at_recall", "roc_auc", "average_precision", "l2_distances", "describe", "evaluate"]


def _columns(distances: Any, is_match: Any):
    d = np.ascontiguousarray(distances, dtype=np.float32)
    m = np.ascontiguousarray(is_match, dtype=bool)
    if d.ndim != 1 or m.ndim != 1:
        raise InputError(f"distances and is_match must be 1-D, got {d.shape} and {m.shape}")
    return d, m


def fpr_at_recall(distances: Any, is_match: Any, recall: float = 0.95, compat: str = "exact") -> float:
    """The false positive rate at the threshold that accepts ``recall`` of the matching pairs.

    ``compat="exact"``: threshold = the ⌈recall·P⌉-th smallest matching distance, ties with it
    accepted. ``compat="hardnet"``: DagnyT/hardnet's ``ErrorRateAt95Recall`` (a stable sort,
    ties split by input order). ``compat="hynet"``: yuruntian/HyNet's ``cal_fpr95``, the
    definition behind the paper's FPR95 numbers (threshold one matching distance later than
    ``"exact"``)."""
    d, m = _columns(distances, is_match)
    return _native.fpr_at_recall(d, m, float(recall), str(compat))


def roc_auc(distances: Any, is_match: Any) -> float:
    """Area under the ROC curve of ``-distances`` (ties count one half); scikit-learn's
    ``roc_auc_score(is_match, -distances)``."""
    return _native.roc_auc(*_columns(distances, is_match))


def average_precision(distances: Any, is_match: Any) -> float:
    """Average precision of ``-distances``; scikit-learn's
    ``average_precision_score(is_match, -distances)``."""
    return _native.average_precision(*_columns(distances, is_match))


def l2_distances(descriptors: np.ndarray, a: Any, b: Any) -> np.ndarray:
    """``‖descriptors[a[i]] − descriptors[b[i]]‖`` for each i, float32, summed in coordinate
    order (as the Rust evaluator)."""
    x = np.ascontiguousarray(descriptors, dtype=np.float32)
    if x.ndim != 2:
        raise InputError(f"descriptors must be (n, d), got shape {x.shape}")
    return _native.l2_distances(x, np.ascontiguousarray(a, np.uint32), np.ascontiguousarray(b, np.uint32))


def describe(patches: Any, descriptor: str = "psift") -> np.ndarray:
    """Describes (n, 64, 64) uint8 patches with a built-in descriptor (``"raw"``, ``"sift"``,
    ``"rootsift"``, ``"psift"``, ``"psift-m3"``; SPEC.md §4): (n, dim) float32, computed in
    parallel in Rust, exactly as ``porepatch eval --descriptor`` does.

        x = ds.gather(ds.patches_of(ds.labels[0]))
        d = describe(x, "psift")                           # (k, 512)
    """
    x = np.ascontiguousarray(patches, dtype=np.uint8)
    if x.ndim != 3 or x.shape[1:] != (64, 64):
        raise InputError(f"patches must be (n, 64, 64) uint8, got shape {x.shape}")
    return _native.describe(x, descriptor)


def evaluate(
    ds: Dataset,
    describe_fn: Callable[[np.ndarray], Any],
    pairs: str = "random",
    *,
    recall: float = 0.95,
    batch_size: int = 1024,
) -> Dict[str, Any]:
    """Evaluates ``describe_fn`` on the version's verification pairs (``"random"``: table
    ``pairs``; ``"hard"``: the mined ``pairs_hard``).

    ``describe_fn`` maps a (n, 1, 32, 32) float32 batch (per-patch normalized, as
    :meth:`Dataset.gather_f32`) to (n, d) descriptors (a numpy array, or anything
    ``np.asarray`` takes: a CPU torch tensor). Each patch in a pair is described once.
    Returns ``fpr95`` (at ``recall``, exact), ``fpr95_hardnet``, ``auc``, ``ap``, ``pairs``,
    ``positives``, ``patches`` and ``dim``."""
    if pairs == "random":
        table = ds.pairs()
    elif pairs == "hard":
        table = ds.pairs_hard()
        if table is None:
            raise InputError(f"version {ds.id} has no pairs_hard table (mine hard pairs first: `porepatch mine`)")
    else:
        raise InputError(f"pairs = {pairs!r}: must be \"random\" or \"hard\"")
    unique, inverse = np.unique(np.concatenate([table["patch_a"], table["patch_b"]]), return_inverse=True)
    rows = []
    for start in range(0, len(unique), batch_size):
        x = ds.gather_f32(unique[start : start + batch_size])
        rows.append(np.asarray(describe_fn(x), dtype=np.float32).reshape(len(x), -1))
    descriptors = np.concatenate(rows) if rows else np.zeros((0, 1), np.float32)
    n = len(table)
    a, b = inverse[:n].astype(np.uint32), inverse[n:].astype(np.uint32)
    d = l2_distances(descriptors, a, b)
    m = table["is_match"]
    return {
        "fpr95": fpr_at_recall(d, m, recall, "exact"),
        "fpr95_hardnet": fpr_at_recall(d, m, recall, "hardnet"),
        "auc": roc_auc(d, m),
        "ap": average_precision(d, m),
        "pairs": int(n),
        "positives": int(np.count_nonzero(m)),
        "patches": int(len(unique)),
        "dim": int(descriptors.shape[1]),
    }
