"""`porepatch.torch` and `porepatch.eval` with real torch: DataLoader workers under fork and
spawn, the point-batch sampler's guarantees (also across two gloo processes), and the metrics
against scikit-learn and the CLI."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from sklearn.metrics import average_precision_score, roc_auc_score
from torch.utils.data import DataLoader

import porepatch
import porepatch.eval as ppe
import porepatch.torch as ppt

from pp_cli import REPO, require_bin, run_cli

REF = "demo"


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    require_bin()
    out = tmp_path_factory.mktemp("pkg-torch") / "store"
    run_cli("demo", "--procedural", "--out", out, "--subjects", "6", "--labels", "300", "--ref", REF)
    return out


@pytest.fixture(scope="module")
def ds(store):
    return porepatch.open(str(store), ref=REF)


@pytest.mark.parametrize("context", ["fork", "spawn"])
def test_dataloader_workers_yield_every_index_once(ds, context):
    subset = np.arange(0, len(ds), 5)
    # The parent has run parallel gathers (its thread pool exists) before the workers start:
    # a forked worker must not wait on the parent's pool threads, which it does not have.
    ds.gather_f32(subset[:256])
    data = ppt.PatchDataset(ds, subset)
    order = np.random.default_rng(3).permutation(len(data))
    loader = DataLoader(
        data, batch_size=256, sampler=order.tolist(), num_workers=2, multiprocessing_context=context,
        timeout=60,
    )
    patches, labels = zip(*loader)
    got = torch.cat(patches).numpy()
    want = ds.gather_f32(subset[order])
    np.testing.assert_array_equal(got, want)  # every index once, in the sampler's order
    np.testing.assert_array_equal(torch.cat(labels).numpy(), ds.labels[subset[order]])


def test_batch_sampler_batches_are_gathered_whole(ds):
    sampler = ppt.PointBatchSampler(ds, batch_size=32, seed=4)
    loader = DataLoader(ppt.PatchDataset(ds), batch_sampler=sampler, num_workers=2)
    rows = sampler.batches()
    assert len(rows) == len(sampler) > 3
    for (x, labels), row in zip(loader, rows):
        np.testing.assert_array_equal(x.numpy(), ds.gather_f32(row))
        assert labels.tolist() == ds.labels[row].tolist()
    # ppt.collate hands the gathered batch over as it is; the default collate restacks it.
    fast = DataLoader(ppt.PatchDataset(ds), batch_sampler=sampler, num_workers=2, collate_fn=ppt.collate)
    for (x, labels), (y, ly) in zip(fast, loader):
        assert torch.equal(x, y) and torch.equal(labels, ly)
    assert ppt.collate([(torch.zeros(1, 2, 2), 3)])[1].tolist() == [3]


def test_point_batches_keep_the_samplers_guarantees(ds):
    s = ppt.PointBatchSampler(ds, batch_size=40, views=2, seed=9)
    labels = ds.labels
    train = set(ds.split("train").tolist())
    seen = []
    for step, batch in enumerate(s):
        b = np.array(batch)
        assert len(b) == 80
        a, p = b[:40], b[40:]
        assert (labels[a] == labels[p]).all() and len(set(labels[a].tolist())) == 40
        assert (a != p).all() and set(b.tolist()) <= train
        np.testing.assert_array_equal(s.labels(step), labels[a])
        seen.extend(b.tolist())
    assert len(seen) == len(set(seen)), "hynet: each patch at most once per epoch"
    again = ppt.PointBatchSampler(ds, batch_size=40, views=2, seed=9)
    np.testing.assert_array_equal(again.batches(), s.batches())
    s.set_epoch(1)
    assert not np.array_equal(s.batches(), again.batches())
    with pytest.raises(ValueError):
        ppt.PointBatchSampler(ds, batch_size=40, mode="sosnet")
    # Ranks given explicitly split each global batch: disjoint points, the same step count.
    r0 = ppt.PointBatchSampler(ds, batch_size=20, seed=9, rank=0, world_size=2)
    r1 = ppt.PointBatchSampler(ds, batch_size=20, seed=9, rank=1, world_size=2)
    assert len(r0) == len(r1)
    for x, y in zip(r0.batches(), r1.batches()):
        assert not set(labels[x].tolist()) & set(labels[y].tolist())


def _ddp_worker(rank, store, port, out):
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    ds = porepatch.open(store, ref=REF)
    s = ppt.PointBatchSampler(ds, batch_size=16, seed=5)  # rank and world from torch.distributed
    steps = torch.tensor([len(s)])
    dist.all_reduce(steps, op=dist.ReduceOp.MAX)
    assert int(steps) == len(s), "every rank runs the same number of batches"
    np.save(os.path.join(out, f"rank{rank}.npy"), s.batches())
    stream = ppt.StreamingPatchDataset(ds, 64, seed=5)  # also from torch.distributed
    assert (stream.rank, stream.world_size) == (rank, 2)
    np.save(os.path.join(out, f"stream{rank}.npy"), np.stack([b["indices"] for b in stream]))
    dist.destroy_process_group()


def test_two_gloo_processes_partition_points_and_streams_with_no_overlap(store, ds, tmp_path):
    import socket

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    mp.start_processes(_ddp_worker, args=(str(store), port, str(tmp_path)), nprocs=2, start_method="spawn")
    r0, r1 = (np.load(tmp_path / f"rank{r}.npy") for r in (0, 1))
    assert r0.shape == r1.shape
    labels = ds.labels
    for x, y in zip(r0, r1):
        assert not set(labels[x].tolist()) & set(labels[y].tolist())
    # Together they are the one-process global batches' points, split.
    local = ppt.PointBatchSampler(ds, batch_size=16, seed=5, rank=0, world_size=2)
    np.testing.assert_array_equal(local.batches(), r0)
    # The stream's ranks: the same steps, disjoint, each as a one-process rank would be.
    s0, s1 = (np.load(tmp_path / f"stream{r}.npy") for r in (0, 1))
    assert s0.shape == s1.shape and not set(s0.ravel().tolist()) & set(s1.ravel().tolist())
    one = ppt.StreamingPatchDataset(ds, 64, seed=5, rank=1, world_size=2)
    np.testing.assert_array_equal(np.stack([b["indices"] for b in one]), s1)


def test_metrics_equal_scikit_learn():
    rng = np.random.default_rng(2)
    m = rng.random(5000) < 0.5
    d = np.where(m, rng.normal(1.0, 0.4, 5000), rng.normal(1.6, 0.5, 5000)).astype(np.float32)
    d[:50] = d[50:100]  # ties
    assert ppe.roc_auc(d, m) == pytest.approx(roc_auc_score(m, -d), abs=1e-12)
    assert ppe.average_precision(d, m) == pytest.approx(average_precision_score(m, -d), abs=1e-12)
    pos = np.sort(d[m])
    threshold = pos[int(np.ceil(0.95 * len(pos))) - 1]
    assert ppe.fpr_at_recall(d, m) == pytest.approx(np.mean(d[~m] <= threshold), abs=1e-15)
    hynet = pos[int(np.ceil(0.95 * len(pos)))]  # HyNet's cal_fpr95: 0-based index ceil(0.95·P)
    assert ppe.fpr_at_recall(d, m, compat="hynet") == pytest.approx(
        np.mean(d[~m] <= hynet), abs=1e-15
    )
    with pytest.raises(porepatch.InputError):
        ppe.fpr_at_recall(d, m, recall=1.5)


def test_evaluate_equals_the_cli(ds, store):
    # The `raw` descriptor is the per-patch normalized 32×32 pixels / 32.
    report = ppe.evaluate(ds, lambda x: x.reshape(len(x), -1) / 32)
    cli = json.loads(run_cli("eval", store, REF, "--descriptor", "raw", "--json").stdout)
    assert report["pairs"] == len(ds.pairs())
    for key, theirs in (("fpr95", "fpr95"), ("auc", "auc"), ("ap", "ap")):
        assert report[key] == cli[theirs], (key, report[key], cli[theirs])
    with pytest.raises(porepatch.InputError, match="pairs_hard"):
        ppe.evaluate(ds, lambda x: x.reshape(len(x), -1), pairs="hard")


def test_the_example_training_script_lowers_fpr95(synth_demo_store):
    # The synthetic demo (faces rendered, reconstructed and built), as the Rust example trains on.
    store = synth_demo_store
    script = REPO / "examples" / "python" / "train_hardnet.py"
    proc = subprocess.run(
        [sys.executable, str(script), str(store), REF, "--steps", "200"],
        capture_output=True, text=True, timeout=900,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["steps"] == 200
    assert result["fpr95_after"] < 0.7 * result["fpr95_before"], result
