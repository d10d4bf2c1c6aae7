"""`porepatch.torch.StreamingPatchDataset`: the Rust stream as an IterableDataset — its batches are
the CLI's `stream-order` with the dataset's pixels, DataLoader workers (fork and spawn) yield the
steps in order, ranks are disjoint, and a state_dict resumes exactly on another topology."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

import porepatch
import porepatch.torch as ppt

from pp_cli import object_path, require_bin, run_cli

REF = "demo"


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    require_bin()
    out = tmp_path_factory.mktemp("pkg-stream") / "store"
    run_cli("demo", "--procedural", "--out", out, "--subjects", "6", "--labels", "300", "--ref", REF)
    return out


@pytest.fixture(scope="module")
def ds(store):
    return porepatch.open(str(store), ref=REF)


def cli_order(store, *flags):
    """`{(rank, step): indices}` as `porepatch stream-order` prints them."""
    out = run_cli("stream-order", store, REF, *flags).stdout
    rows = np.array([line.split() for line in out.splitlines()], dtype=np.int64)
    return rows  # position, index, rank, worker


def steps_of(rows, world, batch):
    """Per rank, the (steps, batch) indices in step order."""
    per = {}
    for r in range(world):
        mine = rows[rows[:, 2] == r]
        per[r] = mine[:, 1].reshape(-1, batch)
    return per


def test_batches_are_the_cli_order_with_the_datasets_pixels(store, ds):
    stream = ppt.StreamingPatchDataset(ds, 64, split="train", seed=7, world_size=3, rank=2)
    batches = list(stream)
    rows = cli_order(store, "--seed", "7", "--split", "train", "--world-size", "3",
                     "--batch-size", "64")
    want = steps_of(rows, 3, 64)[2]
    assert len(batches) == len(want) == len(ppt.StreamingPatchDataset(ds, 64, world_size=3, rank=2))
    got = np.stack([b["indices"].numpy() for b in batches])
    np.testing.assert_array_equal(got, want)
    assert [b["step"] for b in batches] == list(range(len(want)))
    b = batches[5]
    np.testing.assert_array_equal(b["patches"].numpy(), ds.gather_f32(b["indices"].numpy()))
    np.testing.assert_array_equal(b["labels"].numpy(), ds.labels[b["indices"].numpy()])
    assert b["patches"].dtype == torch.float32 and b["patches"].shape == (64, 1, 32, 32)
    train = set(ds.split("train").tolist())
    assert set(got.ravel().tolist()) <= train
    # The whole epoch is consumed: the state is the next epoch's start.
    assert (stream.state_dict()["epoch"], stream.state_dict()["samples_seen"]) == (1, 0)


def test_uint8_batches_and_other_normalizations(ds):
    b = next(iter(ppt.StreamingPatchDataset(ds, 32, dtype="uint8", seed=1)))
    assert b["patches"].dtype == torch.uint8 and b["patches"].shape == (32, 64, 64)
    np.testing.assert_array_equal(b["patches"].numpy(), ds.gather(b["indices"].numpy()))
    b = next(iter(ppt.StreamingPatchDataset(ds, 32, size=64, normalize="unit", seed=1)))
    np.testing.assert_array_equal(
        b["patches"].numpy(), ds.gather_f32(b["indices"].numpy(), 64, "unit"))


@pytest.mark.parametrize("context", ["fork", "spawn"])
def test_dataloader_workers_yield_the_steps_in_order(ds, context):
    stream = ppt.StreamingPatchDataset(ds, 128, seed=3)
    stream.set_epoch(2)
    want = [b["indices"] for b in stream]
    assert stream.epoch == 3  # the epoch ran to its end in this process
    # The parent has streamed (its pools exist) before the workers fork.
    stream.set_epoch(2)
    loader = ppt.StreamingDataLoader(stream, num_workers=2, multiprocessing_context=context,
                                     timeout=60)
    got = list(loader)
    assert [b["step"] for b in got] == list(range(len(want)))
    assert len(loader) == len(want)
    for w, g in zip(want, got):
        torch.testing.assert_close(g["indices"], w, rtol=0, atol=0)
        assert g["epoch"] == 2
    np.testing.assert_array_equal(got[-1]["patches"].numpy(),
                                  ds.gather_f32(got[-1]["indices"].numpy()))
    assert stream.state_dict()["epoch"] == 3, "the loader recorded every batch it yielded"


def test_ranks_are_disjoint_and_run_the_same_steps(ds):
    ranks = [list(ppt.StreamingPatchDataset(ds, 50, seed=2, world_size=3, rank=r)) for r in range(3)]
    assert len({len(r) for r in ranks}) == 1
    seen = np.concatenate([b["indices"].numpy() for r in ranks for b in r])
    assert len(set(seen.tolist())) == len(seen), "no sample twice in an epoch (tail=drop)"


def test_a_state_resumes_exactly_on_another_topology(store, ds):
    whole = [b["indices"].numpy() for b in ppt.StreamingPatchDataset(ds, 40, seed=5, world_size=2)]
    whole_r1 = [b["indices"].numpy() for b in ppt.StreamingPatchDataset(ds, 40, seed=5, world_size=2, rank=1)]
    first = ppt.StreamingPatchDataset(ds, 40, seed=5, world_size=2)
    loader = ppt.StreamingDataLoader(first, num_workers=2, timeout=60)
    taken = []
    for b in loader:
        taken.append(b["indices"].numpy())
        if len(taken) == 7:
            break
    state = json.loads(json.dumps(loader.state_dict()))  # it is JSON, as SPEC §9.3 states it
    assert (state["epoch"], state["samples_seen"]) == (0, 7 * 2 * 40)
    # Same topology: exactly the rest of the uninterrupted run.
    again = ppt.StreamingPatchDataset(ds, 40, seed=5, world_size=2)
    again.load_state_dict(state)
    rest = [b["indices"].numpy() for b in again]
    np.testing.assert_array_equal(np.concatenate(taken + rest), np.concatenate(whole))
    # One rank of 160 instead: the same positions, the rest of the global order.
    solo = ppt.StreamingPatchDataset(ds, 160, seed=5)
    solo.load_state_dict(state)
    samples = len(ppt.StreamingPatchDataset(ds, 1, seed=5))  # the epoch's order, one per step
    assert len(solo) == (samples - 7 * 80) // 160
    rest_solo = np.concatenate([b["indices"].numpy() for b in solo])
    interleaved = np.concatenate([np.concatenate([a, b]) for a, b in zip(whole, whole_r1)][7:])
    common = min(len(rest_solo), len(interleaved))  # the two step tails differ
    assert common > len(rest_solo) - 160
    np.testing.assert_array_equal(rest_solo[:common], interleaved[:common])
    # The CLI resumes from the same state to the same order.
    rows = cli_order(store, "--world-size", "1", "--batch-size", "160", "--from", json.dumps(state))
    np.testing.assert_array_equal(rows[:, 1], rest_solo)
    # set_epoch keeps a resumed position within its epoch, and leaves it for another.
    solo.load_state_dict(state)
    solo.set_epoch(0)
    assert solo.state_dict()["samples_seen"] == 7 * 80
    solo.set_epoch(1)
    assert solo.state_dict()["samples_seen"] == 0


def test_a_state_of_another_stream_is_refused_saying_what_differs(ds):
    stream = ppt.StreamingPatchDataset(ds, 40, seed=5)
    other = ppt.StreamingPatchDataset(ds, 40, seed=6, block_shards=2)
    with pytest.raises(porepatch.InputError, match=r"seed: state 6, stream 5.*block_shards"):
        stream.load_state_dict(other.state_dict())
    bad = dict(stream.state_dict(), version="0" * 64)
    with pytest.raises(porepatch.InputError, match="version"):
        stream.load_state_dict(bad)
    with pytest.raises(porepatch.InputError, match="porepatch-stream/1"):
        stream.load_state_dict(dict(stream.state_dict(), format="other/9"))
    with pytest.raises(porepatch.InputError, match="views"):
        ppt.StreamingPatchDataset(ds, 40, views=1)
    with pytest.raises(porepatch.InputError, match="batch_size"):
        ppt.StreamingDataLoader(stream, batch_size=4)


def test_a_point_stream_yields_distinct_labels_with_views_from_distinct_images(store, ds):
    stream = ppt.StreamingPatchDataset(ds, 16, views=2, seed=4, world_size=2, rank=1)
    images = shard_image_ids(store, ds)
    count = 0
    for b in stream:
        labels, idx = b["labels"].numpy(), b["indices"].numpy()
        assert len(set(labels.tolist())) == 16 and idx.shape == (32,)
        assert b["patches"].shape == (32, 1, 32, 32)
        np.testing.assert_array_equal(ds.labels[idx[:16]], labels)  # patch-major views
        np.testing.assert_array_equal(ds.labels[idx[16:]], labels)
        assert (images[idx[:16]] != images[idx[16:]]).all()
        count += 1
    assert count == len(stream) > 0


def shard_image_ids(store, ds):
    """The image of every patch, read from the shards with pyarrow."""
    import pyarrow as pa

    ids = []
    for shard in ds.manifest["shards"]:
        batch = pa.ipc.open_file(pa.memory_map(str(object_path(store, shard["id"])))).get_batch(0)
        ids.extend(batch.column("image_id").to_pylist())
    return np.array(ids, dtype=np.uint32)
