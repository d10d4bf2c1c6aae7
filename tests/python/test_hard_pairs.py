"""A derived version with mined hard pairs (format 2.1, `table:pairs_hard`, SPEC §4.5), read by
pyarrow, blake3 and jsonschema only, and its pairs recomputed independently with numpy."""

import json
import os
import subprocess
from pathlib import Path

import blake3
import jsonschema
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pp_cli import shard_labels

REPO = Path(__file__).resolve().parents[2]
BIN = os.environ.get("POREPATCH_BIN", str(REPO / "target" / "debug" / "porepatch"))
K = 3


def run_cli(*args):
    proc = subprocess.run([BIN, *map(str, args)], capture_output=True, text=True)
    assert proc.returncode == 0, f"porepatch {args}: {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    return proc


def obj(store: Path, object_id: str) -> bytes:
    data = (store / "objects" / object_id[:2] / object_id[2:]).read_bytes()
    assert blake3.blake3(data).hexdigest() == object_id
    return data


@pytest.fixture(scope="module")
def mined(tmp_path_factory):
    if not os.access(BIN, os.X_OK):
        pytest.fail(f"porepatch binary not found at {BIN}")
    store = tmp_path_factory.mktemp("hard") / "store"
    run_cli("demo", "--procedural", "--out", store, "--subjects", 4, "--labels", 60, "--views", 4)
    run_cli("mine", store, "demo", "--descriptor", "raw", "--k", K, "--ref", "demo-hard")
    base = json.loads(run_cli("info", store, "demo", "--json").stdout)
    derived = json.loads(run_cli("info", store, "demo-hard", "--json").stdout)
    return store, base, derived


def test_manifest_is_format_1_1_and_valid(mined):
    store, base, derived = mined
    raw = obj(store, derived["version"])
    manifest = json.loads(raw)
    schema = json.loads((REPO / "schema" / "manifest.schema.json").read_text())
    jsonschema.validate(manifest, schema)
    # 2.1 adds pairs_hard; a base that needs 2.2 (local-labels) keeps its later minor.
    want = "porepatch/2.2" if base["manifest"]["required_features"] else "porepatch/2.1"
    assert manifest["format"] == want
    assert manifest["required_features"] == base["manifest"]["required_features"]
    assert manifest["parents"] == [base["version"]]
    assert manifest["shards"] == base["manifest"]["shards"]
    for t in ("subjects", "cameras", "points", "pairs"):
        assert manifest["tables"][t] == base["manifest"]["tables"][t]
    assert "pairs_hard" not in base["manifest"]["tables"]
    rec = manifest["provenance"]["builder"]["options"]["hard_pairs"]
    assert rec == {"descriptor": "raw", "k": K, "split": "test", "scope": "subject", "positives": "next-in-label"}


def labels_and_pixels(store, manifest):
    labels, pixels = [], []
    for s in manifest["shards"]:
        batch = pa.ipc.open_file(pa.BufferReader(obj(store, s["id"]))).get_batch(0)
        labels.append(np.array(shard_labels(manifest, s, batch), dtype=np.uint32))
        pixels.append(np.frombuffer(batch.column("pixels").buffers()[1], dtype=np.uint8).reshape(-1, 64, 64))
    return np.concatenate(labels), np.concatenate(pixels)


def raw_descriptor(p):
    """`raw`: 2×2 mean to 32×32, zero mean, unit norm (float32 like the Rust code)."""
    x = p.astype(np.float32).reshape(32, 2, 32, 2).mean(axis=(1, 3)).ravel()
    x -= x.mean()
    n = np.linalg.norm(x)
    return x / n if n > 0 else x


def test_pairs_hard_table_matches_an_independent_miner(mined):
    store, base, derived = mined
    manifest = json.loads(obj(store, derived["version"]))
    ref = manifest["tables"]["pairs_hard"]
    assert ref["kind"] == "table:pairs_hard"
    table = pq.read_table(pa.BufferReader(obj(store, ref["id"])))
    expected_schema = json.loads((REPO / "schema" / "pairs_hard.arrow.json").read_text())
    assert [f.name for f in table.schema] == [f["name"] for f in expected_schema["fields"]]
    assert table.num_rows == ref["rows"]
    a = table.column("patch_a").to_numpy()
    b = table.column("patch_b").to_numpy()
    m = table.column("is_match").to_numpy(zero_copy_only=False)
    labels, pixels = labels_and_pixels(store, manifest)
    assert (a < b).all() and (m == (labels[a] == labels[b])).all()
    keys = a.astype(np.int64) * (1 << 32) + b
    assert (np.diff(keys) > 0).all(), "sorted and unique"

    # Recompute from the definition: per test subject, k nearest other-label patches and the
    # next patch of the label. Distances in float64 here: ties are rare for raw descriptors
    # of procedural patches, and near-ties are checked by distance, not by identity.
    subjects = pq.read_table(pa.BufferReader(obj(store, manifest["tables"]["subjects"]["id"])))
    start, expected_neg, got_pairs = 0, 0, set(zip(a.tolist(), b.tolist(), m.tolist()))
    for row in subjects.to_pylist():
        n = row["n_patches"]
        idx = np.arange(start, start + n)
        start += n
        if row["split"] != "test" or n == 0:
            continue
        x = np.stack([raw_descriptor(pixels[i]) for i in idx]).astype(np.float64)
        d = ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1)
        lab = labels[idx]
        def has(i, j, match):
            return (min(i, j), max(i, j), match) in got_pairs

        for i in range(n):
            other = lab != lab[i]
            order = np.argsort(d[i][other], kind="stable")[:K]
            kth = d[i][other][order[-1]]
            for j, dj in zip(idx[other][order], d[i][other][order]):
                # Rust ranks in float32: only a near-tie with the k-th may legitimately differ.
                assert has(idx[i], j, False) or abs(dj - kth) < 1e-5 * max(kth, 1e-12)
            same = idx[lab == lab[i]]
            if len(same) > 1:
                at = int(np.where(same == idx[i])[0][0])
                assert has(idx[i], same[(at + 1) % len(same)], True)
            expected_neg += len(order)
    assert expected_neg > 0
    assert (~m).sum() <= expected_neg


def test_verify_and_gc_keep_the_derived_version(mined):
    store, _, derived = mined
    run_cli("verify", store)
    run_cli("gc", store)
    obj(store, derived["manifest"]["tables"]["pairs_hard"]["id"])
