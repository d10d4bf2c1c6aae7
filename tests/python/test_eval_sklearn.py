"""Cross-checks `porepatch eval --distances` (SPEC.md §8) against scikit-learn and numpy.

Distances are written by numpy as CSV and as .npy (float32 and float64) and evaluated by the
CLI only (`POREPATCH_BIN`, default `target/debug/porepatch`). AUC is compared with
`roc_auc_score(y, -d)`, AP with `average_precision_score(y, -d)`, FPR at 95 % recall with a
numpy implementation of the SPEC definition and with `roc_curve(y, -d)`, and `--compat hardnet`
with a literal numpy port of DagnyT/hardnet's `ErrorRateAt95Recall` using a stable argsort.
Degenerate inputs must exit 2 with a message, never print NaN.
"""

import json
import math
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from sklearn.metrics import average_precision_score, roc_auc_score, roc_curve

REPO = Path(__file__).resolve().parents[2]
BIN = os.environ.get("POREPATCH_BIN", str(REPO / "target" / "debug" / "porepatch"))
RECALL = 0.95


def run_cli(*args):
    return subprocess.run([BIN, *map(str, args)], capture_output=True, text=True)


def evaluate(path, *extra):
    if "--bootstrap" not in extra:
        extra = ("--bootstrap", "0", *extra)
    proc = run_cli("eval", "--distances", path, "--json", *extra)
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    return json.loads(proc.stdout)


# ------------------------------------------------------------------ writers


def write_csv(path, d, y, labels=("0", "1")):
    # repr() of the float64 holding a float32 value identifies that float32 exactly.
    with open(path, "w") as f:
        f.write("distance,is_match\n")
        for x, m in zip(d, y):
            f.write(f"{float(x)!r},{labels[int(m)]}\n")
    return path


def write_npy(path, d, y, dtype):
    np.save(path, np.stack([np.asarray(d, np.float64), np.asarray(y, np.float64)], 1).astype(dtype))
    return path


def all_formats(tmp_path, name, d, y):
    return [
        write_csv(tmp_path / f"{name}.csv", d, y),
        write_csv(tmp_path / f"{name}-bool.csv", d, y, labels=("False", "True")),
        write_npy(tmp_path / f"{name}-f4.npy", d, y, np.float32),
        write_npy(tmp_path / f"{name}-f8.npy", d, y, np.float64),
    ]


# ------------------------------------------------------------------ references


def fpr_spec(d, y, recall=RECALL):
    """SPEC.md §8.1: d* = the ceil(r·P)-th smallest positive distance, FPR = #{neg ≤ d*} / N."""
    pos = np.sort(d[y == 1])
    k = min(max(int(math.ceil(recall * len(pos))), 1), len(pos))
    return float(np.mean(d[y == 0] <= pos[k - 1]))


def fpr_roc_curve(d, y, recall=RECALL):
    """FPR at the first ROC point whose TPR reaches `recall`.

    roc_curve(y, -d) emits one point per distinct score (tied scores form one step), and the
    point at threshold -t accepts every pair with d <= t. The first point with tpr >= 0.95 is
    therefore t = d* (fewer than ceil(0.95·P) positives lie strictly below d*, at least that many
    at or below it), and its fpr counts every negative tied with d* as accepted: exactly the
    SPEC definition. drop_intermediate=False keeps that point even when it is collinear with
    its neighbours (the default may drop it and report a later point instead).
    """
    fpr, tpr, _ = roc_curve(y, -d, drop_intermediate=False)
    return float(fpr[np.argmax(tpr >= recall)])


def error_rate_at_95_recall(labels, distances):
    """Literal port of DagnyT/hardnet `ErrorRateAt95Recall` (HardNet/code/EvalMetrics.py).

    The original receives scores and computes `distances = 1.0 / (scores + 1e-8)` (its callers
    pass `1 / (d + 1e-8)`, so that is d again); here the distances are passed directly, and
    np.argsort uses kind="stable" (the original's default quicksort is not stable).
    """
    recall_point = 0.95
    labels = labels[np.argsort(distances, kind="stable")]
    threshold_index = np.argmax(np.cumsum(labels) >= recall_point * np.sum(labels))
    FP = np.sum(labels[:threshold_index] == 0)
    TN = np.sum(labels[threshold_index:] == 0)
    return float(FP) / float(FP + TN)


def cal_fpr95(labels, distances):
    """Literal port of yuruntian/HyNet `cal_fpr95` (utils.py) from its distances on: torch.sort
    of the positives, the threshold at 0-based index ceil(0.95·P), negatives with d ≤ thr."""
    import torch  # pinned by .ci/run

    dist = torch.from_numpy(np.asarray(distances, dtype=np.float32))
    pair_sim = torch.from_numpy(1 - np.asarray(labels))
    dist_pos = dist[pair_sim == 0]
    dist_neg = dist[pair_sim != 0]
    dist_pos, _ = torch.sort(dist_pos)
    loc_thr = int(np.ceil(dist_pos.numel() * 0.95))
    thr = dist_pos[loc_thr]  # IndexError past the last positive, as in HyNet
    return float(dist_neg.le(thr).sum()) / dist_neg.numel()


# ------------------------------------------------------------------ inputs


def random_input(seed, n):
    rng = np.random.default_rng(seed)
    y = (rng.random(n) < 0.5).astype(np.int64)
    y[0], y[1] = 1, 0
    d = (rng.random(n) + 0.7 * (1 - y)).astype(np.float32)
    return d, y


def tie_heavy_input(seed, n):
    rng = np.random.default_rng(seed)
    y = (rng.random(n) < 0.4).astype(np.int64)
    y[0], y[1] = 1, 0
    d = (rng.integers(0, 6, n) / 4 + 0.25 * (1 - y) * rng.integers(0, 2, n)).astype(np.float32)
    d[rng.random(n) < 0.05] = -0.0  # -0.0 ties with +0.0, as in numpy comparisons
    return d, y


CASES = [("random", random_input, s, n) for s, n in [(1, 5000), (2, 37), (3, 2)]] + [
    ("ties", tie_heavy_input, s, n) for s, n in [(4, 3000), (5, 41), (6, 500)]
]


@pytest.mark.parametrize("kind,make,seed,n", CASES, ids=[f"{c[0]}-{c[3]}" for c in CASES])
def test_metrics_match_sklearn_and_numpy(tmp_path, kind, make, seed, n):
    d, y = make(seed, n)
    d64 = d.astype(np.float64)
    paths = all_formats(tmp_path, kind, d, y)
    results = [evaluate(p) for p in paths]
    for r in results[1:]:
        assert r == results[0], "CSV, bool CSV, npy f4 and npy f8 must agree"
    r = results[0]
    assert (r["positives"], r["negatives"]) == (int(y.sum()), int(n - y.sum()))
    assert r["fpr95"] == fpr_spec(d64, y)
    assert r["fpr95"] == fpr_roc_curve(d64, y)
    assert r["auc"] == pytest.approx(roc_auc_score(y, -d64), abs=1e-12)
    assert r["ap"] == pytest.approx(average_precision_score(y, -d64), abs=1e-12)
    for path in paths:
        hard = evaluate(path, "--compat", "hardnet")
        assert hard["compat"] == "hardnet"
        assert hard["fpr95"] == error_rate_at_95_recall(y, d64)
        assert hard["fpr95"] <= r["fpr95"]
        positives = int(y.sum())
        if int(np.ceil(positives * 0.95)) < positives:
            hy = evaluate(path, "--compat", "hynet")
            assert hy["compat"] == "hynet"
            assert hy["fpr95"] == cal_fpr95(y, d)
            assert hy["fpr95"] >= r["fpr95"]
        else:
            with pytest.raises(IndexError):
                cal_fpr95(y, d)
            proc = run_cli("eval", "--distances", path, "--json", "--compat", "hynet")
            assert proc.returncode == 2 and "past the last" in proc.stderr, proc.stderr


def test_all_equal_distances(tmp_path):
    n = 2000
    d = np.full(n, 0.5, np.float32)
    y = (np.arange(n) % 2 == 0).astype(np.int64)
    path = write_npy(tmp_path / "equal.npy", d, y, np.float32)
    exact = evaluate(path)
    assert exact["fpr95"] == 1.0 == fpr_spec(d, y) == fpr_roc_curve(d, y)
    assert exact["auc"] == 0.5 == roc_auc_score(y, -d)
    assert exact["ap"] == pytest.approx(average_precision_score(y, -d))
    hard = evaluate(path, "--compat", "hardnet")
    assert hard["fpr95"] == error_rate_at_95_recall(y, d) == 0.949


def test_other_recall_and_bootstrap(tmp_path):
    d, y = random_input(9, 4000)
    path = write_csv(tmp_path / "r.csv", d, y)
    d64 = d.astype(np.float64)
    r = evaluate(path, "--recall", "0.8")
    assert r["recall"] == 0.8
    assert r["fpr95"] == fpr_spec(d64, y, 0.8) == fpr_roc_curve(d64, y, 0.8)
    assert r["ci95"] is None, "--bootstrap 0: no interval"

    def boot(seed):
        return evaluate(path, "--bootstrap", "300", "--seed", seed)["ci95"]

    lo, hi = boot(3)
    assert lo <= evaluate(path)["fpr95"] <= hi and lo < hi
    assert boot(3) == [lo, hi], "same seed, same interval"
    assert boot(4) != [lo, hi]
    text = run_cli("eval", "--distances", path, "--bootstrap", "50").stdout
    for column in ("descriptor", "pairs", "FPR95 (%)", "95 % CI", "AUC", "AP", "patches/s"):
        assert column in text, text


DEGENERATE = {
    "no-positives": (np.array([0.1, 0.2, 0.3], np.float32), np.array([0, 0, 0]), "0 positives"),
    "no-negatives": (np.array([0.1, 0.2], np.float32), np.array([1, 1]), "0 negatives"),
    "empty": (np.zeros(0, np.float32), np.zeros(0, np.int64), "0 positives"),
}


@pytest.mark.parametrize("name", sorted(DEGENERATE))
@pytest.mark.parametrize("compat", ["exact", "hardnet", "hynet"])
def test_degenerate_inputs_exit_2(tmp_path, name, compat):
    d, y, message = DEGENERATE[name]
    for path in all_formats(tmp_path, name, d, y):
        proc = run_cli("eval", "--distances", path, "--json", "--compat", compat)
        assert proc.returncode == 2, proc.stdout + proc.stderr
        assert message in proc.stderr and "nan" not in proc.stdout.lower(), proc.stderr


def test_bad_files_exit_2_naming_file_and_place(tmp_path):
    nan = tmp_path / "nan.csv"
    nan.write_text("distance,is_match\n0.1,1\nnan,0\n")
    fortran = tmp_path / "fortran.npy"
    np.save(fortran, np.asfortranarray(np.array([[0.1, 1.0], [0.2, 0.0], [0.3, 1.0]])))
    big = tmp_path / "big.npy"
    np.save(big, np.array([[0.1, 1.0], [0.2, 0.0]], dtype=">f8"))
    shape = tmp_path / "shape.npy"
    np.save(shape, np.zeros((4, 3), np.float32))
    label = tmp_path / "label.npy"
    np.save(label, np.array([[0.1, 1.0], [0.2, 0.5]], np.float32))
    header = tmp_path / "header.csv"
    header.write_text("d,label\n0.1,1\n")
    cases = [
        (nan, "line 3"),
        (fortran, "fortran_order"),
        (big, "big-endian"),
        (shape, "not N×2"),
        (label, "row 1"),
        (header, "line 1"),
    ]
    for path, where in cases:
        proc = run_cli("eval", "--distances", path)
        assert proc.returncode == 2, proc.stdout + proc.stderr
        assert path.name in proc.stderr and where in proc.stderr, proc.stderr
