"""The `porepatch` Python package (tools/python, built by maturin) against what pyarrow reads
from the same store and what the CLI reports: zero-copy patches that stay valid, gathers,
labels, splits, pairs, tables, the manifest, errors and pickling."""

import gc
import json
import os
import pickle
import subprocess
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import porepatch

from pp_cli import object_path, require_bin, run_cli, shard_labels

REF = "demo"


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    require_bin()
    out = tmp_path_factory.mktemp("pkg") / "store"
    run_cli("demo", "--procedural", "--out", out, "--subjects", "6", "--ref", REF)
    return out


@pytest.fixture(scope="module")
def manifest(store):
    return json.loads(run_cli("info", store, REF, "--json").stdout)["manifest"]


@pytest.fixture(scope="module")
def ours(store, manifest):
    """Pixels (N×64×64) and labels of every shard, read with pyarrow."""
    patches, labels = [], []
    for shard in manifest["shards"]:
        batch = pa.ipc.open_file(pa.memory_map(str(object_path(store, shard["id"])))).get_batch(0)
        flat = np.frombuffer(batch.column("pixels").buffers()[1], dtype=np.uint8)
        patches.append(flat[: shard["rows"] * 4096].reshape(-1, 64, 64).copy())
        labels.extend(shard_labels(manifest, shard, batch))
    return np.concatenate(patches), np.array(labels, dtype=np.uint32)


@pytest.fixture(scope="module")
def ds(store):
    return porepatch.open(str(store), ref=REF)


def mapped_ranges(path: Path):
    """(start, end) of each mapping of `path` in this process (/proc/self/maps)."""
    out = []
    for line in Path("/proc/self/maps").read_text().splitlines():
        fields = line.split(maxsplit=5)
        if len(fields) == 6 and fields[5] == str(path):
            start, end = (int(x, 16) for x in fields[0].split("-"))
            out.append((start, end))
    return out


def test_patches_equal_pyarrow_and_borrow_the_shard_map(ds, ours, store, manifest):
    pixels, _ = ours
    assert len(ds) == len(pixels)
    rng = np.random.default_rng(1)
    for i in rng.integers(0, len(ds), 50):
        np.testing.assert_array_equal(ds[int(i)], pixels[i])
    np.testing.assert_array_equal(ds[-1], pixels[-1])
    p = ds[3]
    assert p.shape == (64, 64) and p.dtype == np.uint8
    assert not p.flags.writeable
    with pytest.raises(ValueError):
        p[0, 0] = 1
    # No copy: the data pointer lies inside a mapping of the first shard's object file.
    address = p.__array_interface__["data"][0]
    maps = mapped_ranges(object_path(store, manifest["shards"][0]["id"]).resolve())
    assert any(start <= address < end for start, end in maps), (hex(address), maps)
    assert ds[4].__array_interface__["data"][0] - address == 4096


def test_arrays_stay_valid_after_the_dataset_is_dropped(store, ours):
    pixels, _ = ours
    local = porepatch.open(str(store), ref=REF)
    kept = [local[i] for i in (0, 17, len(local) - 1)]
    del local
    gc.collect()
    for p, i in zip(kept, (0, 17, len(pixels) - 1)):
        np.testing.assert_array_equal(p, pixels[i])


def test_gathers_equal_the_patches_and_fill_out(ds, ours):
    pixels, _ = ours
    idx = np.array([5, 0, 5, len(ds) - 1, 42], dtype=np.int64)
    np.testing.assert_array_equal(ds.gather(idx), pixels[idx])
    np.testing.assert_array_equal(ds.gather(list(idx)), pixels[idx])
    np.testing.assert_array_equal(ds.gather(idx.astype(np.uint32)), pixels[idx])
    out = np.zeros((5, 64, 64), dtype=np.uint8)
    assert ds.gather(idx, out=out) is out
    np.testing.assert_array_equal(out, pixels[idx])
    with pytest.raises(ValueError, match="shape"):
        ds.gather(idx, out=np.zeros((4, 64, 64), dtype=np.uint8))
    with pytest.raises(IndexError):
        ds.gather([0, len(ds)])
    with pytest.raises(IndexError):
        ds.gather([-1])
    with pytest.raises(IndexError):
        ds[len(ds)]
    assert ds.gather(np.array([], dtype=np.int64)).shape == (0, 64, 64)


def reference_f32(patches: np.ndarray, size: int) -> np.ndarray:
    """SPEC.md §6.2 in numpy: exact 2×2 means for 32, then per-patch standardization."""
    x = patches.astype(np.float64)
    if size == 32:
        x = x.reshape(-1, 32, 2, 32, 2).mean(axis=(2, 4))
    mean = x.mean(axis=(1, 2), keepdims=True)
    std = x.std(axis=(1, 2), keepdims=True)
    z = np.where(std > 0, (x - mean) / np.where(std > 0, std, 1), 0.0)
    return z.astype(np.float32)[:, None]


def test_gather_f32_follows_the_formula(ds, ours):
    pixels, _ = ours
    idx = np.arange(0, len(ds), 7)
    for size in (32, 64):
        got = ds.gather_f32(idx, size=size)
        assert got.shape == (len(idx), 1, size, size) and got.dtype == np.float32
        np.testing.assert_allclose(got, reference_f32(pixels[idx], size), atol=2e-5)
    unit = ds.gather_f32(idx[:3], size=64, normalize="unit")
    np.testing.assert_allclose(unit[:, 0], pixels[idx[:3]] / 255.0, atol=1e-7)
    raw = ds.gather_f32(idx[:3], size=64, normalize="none")
    np.testing.assert_array_equal(raw[:, 0], pixels[idx[:3]].astype(np.float32))
    out = np.empty((3, 1, 32, 32), dtype=np.float32)
    assert ds.gather_f32(idx[:3], out=out) is out
    with pytest.raises(ValueError, match="normalize"):
        ds.gather_f32(idx, normalize="zscore")
    with pytest.raises(ValueError, match="size"):
        ds.gather_f32(idx, size=48)


def test_labels_splits_pairs_and_tables_equal_pyarrow(ds, ours, store, manifest):
    _, labels = ours
    np.testing.assert_array_equal(ds.labels, labels)
    assert ds.num_labels == labels.max() + 1
    for label in (0, 7, ds.num_labels - 1):
        np.testing.assert_array_equal(ds.patches_of(label), np.flatnonzero(labels == label))
    with pytest.raises(IndexError):
        ds.patches_of(ds.num_labels)
    subjects = pq.read_table(object_path(store, manifest["tables"]["subjects"]["id"]))
    assert ds.subjects().equals(subjects)
    assert ds.points().equals(pq.read_table(object_path(store, manifest["tables"]["points"]["id"])))
    assert ds.cameras().num_rows == manifest["tables"]["cameras"]["rows"]
    # Splits: the patches of the subjects in each split, in shard order.
    by_subject = {s["subject"]: s for s in manifest["shards"]}
    starts = np.cumsum([0] + [s["rows"] for s in manifest["shards"]])
    for split in ("train", "test"):
        want = []
        for row in subjects.to_pylist():
            if row["split"] == split and row["id"] in by_subject:
                k = manifest["shards"].index(by_subject[row["id"]])
                want.extend(range(starts[k], starts[k + 1]))
        np.testing.assert_array_equal(ds.split(split), np.array(sorted(want), dtype=np.uint32))
    assert len(ds.split("all")) == len(ds)
    with pytest.raises(ValueError):
        ds.split("validation")
    pairs = pq.read_table(object_path(store, manifest["tables"]["pairs"]["id"])).to_pydict()
    got = ds.pairs()
    np.testing.assert_array_equal(got["patch_a"], pairs["patch_a"])
    np.testing.assert_array_equal(got["patch_b"], pairs["patch_b"])
    np.testing.assert_array_equal(got["is_match"], pairs["is_match"])
    assert ds.pairs_hard() is None
    assert ds.manifest == manifest
    info = ds.info()
    assert info["id"] == ds.id and info["patches"] == len(ds) and info["shards"] == len(manifest["shards"])


def test_errors_are_typed_and_name_what_failed(store, manifest, tmp_path):
    with pytest.raises(porepatch.NotFoundError, match="nope") as e:
        porepatch.open(str(store), ref="nope")
    assert isinstance(e.value, LookupError) and isinstance(e.value, porepatch.Error)
    with pytest.raises(porepatch.Error):
        porepatch.open(str(tmp_path / "no-store"), ref=REF)
    with pytest.raises(porepatch.InputError):
        porepatch.open(str(store), ref=REF, cache_limit="lots")
    # A damaged shard: an IntegrityError naming it when a patch of it is read.
    copy = tmp_path / "copy"
    subprocess.run(["cp", "-r", str(store), str(copy)], check=True)
    victim = manifest["shards"][1]
    path = object_path(copy, victim["id"])
    with open(path, "r+b") as f:
        f.truncate(victim["raw_size"] // 2)
    broken = porepatch.open(str(copy), ref=REF)
    first = manifest["shards"][0]["rows"]
    broken[0]  # the intact shard still reads
    with pytest.raises(porepatch.IntegrityError, match=victim["id"]):
        broken[first]


def test_a_dataset_pickles_as_its_store_and_version(ds):
    back = pickle.loads(pickle.dumps(ds))
    assert back.id == ds.id and len(back) == len(ds)
    np.testing.assert_array_equal(back[9], ds[9])
    assert "porepatch.Dataset" in repr(ds)


@pytest.fixture(scope="module")
def s3_endpoint():
    """The S3 server `.ci/run` started, or one started here (moto_server from this venv)."""
    endpoint = os.environ.get("POREPATCH_TEST_S3_ENDPOINT")
    if endpoint:
        yield endpoint
        return
    import socket
    import sys
    import time
    import urllib.request

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    server = Path(sys.executable).parent / "moto_server"
    proc = subprocess.Popen([str(server), "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    endpoint = f"http://127.0.0.1:{port}"
    for _ in range(150):
        try:
            urllib.request.urlopen(endpoint + "/", timeout=2)
            break
        except OSError:
            time.sleep(0.2)
    else:
        proc.kill()
        pytest.fail(f"moto_server did not answer on {endpoint}")
    yield endpoint
    proc.kill()


def test_a_remote_store_opens_by_url_through_its_cache(store, ds, s3_endpoint, tmp_path):
    import urllib.request

    bucket = f"pp-python-{os.getpid()}"
    urllib.request.urlopen(urllib.request.Request(f"{s3_endpoint}/{bucket}", method="PUT"), timeout=10)
    settings = {"endpoint": s3_endpoint, "allow_http": "true", "access_key_id": "testing",
                "secret_access_key": "testing", "region": "us-east-1"}
    flags = [a for k, v in settings.items() for a in ("--store-option", f"{k}={v}")]
    url = f"s3://{bucket}/pp"
    run_cli(*flags, "--cache-dir", tmp_path / "push-cache", "push", store, url, REF)
    remote = porepatch.open(url, ref=REF, cache_dir=str(tmp_path / "cache"), cache_limit="256m",
                            options=settings)
    assert remote.id == ds.id and len(remote) == len(ds)
    idx = np.arange(0, len(ds), 97)
    np.testing.assert_array_equal(remote.gather(idx), ds.gather(idx))
    np.testing.assert_array_equal(remote[len(ds) - 1], ds[len(ds) - 1])
    np.testing.assert_array_equal(remote.labels, ds.labels)
    assert remote.points().equals(ds.points())
    back = pickle.loads(pickle.dumps(remote))
    np.testing.assert_array_equal(back[5], ds[5])
    # Streamed by two DataLoader workers sharing the cache: the local stream's batches.
    import porepatch.torch as ppt

    local = [b["indices"] for b in ppt.StreamingPatchDataset(ds, 256, seed=2)]
    loader = ppt.StreamingDataLoader(ppt.StreamingPatchDataset(remote, 256, seed=2),
                                     num_workers=2, timeout=60)
    streamed = list(loader)
    assert len(streamed) == len(local)
    for got, want in zip(streamed, local):
        np.testing.assert_array_equal(got["indices"].numpy(), want.numpy())
    np.testing.assert_array_equal(streamed[3]["patches"].numpy(),
                                  ds.gather_f32(local[3].numpy()))
    with pytest.raises(porepatch.Error):
        porepatch.open(f"s3://{bucket}/elsewhere", ref=REF, cache_dir=str(tmp_path / "c2"),
                       options={**settings, "retries": "0"})
