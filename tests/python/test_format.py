"""Cross-checks a store written by the `porepatch` CLI against independent readers.

The point of this suite is interoperability: a standard Arrow/Parquet/BLAKE3/JSON-Schema stack,
knowing nothing of the Rust code, must read a PorePatch version and agree with every number its
manifest states. Nothing here imports or calls the library except through the CLI.
"""

import collections
import json
import re
import shutil
from pathlib import Path

import blake3
import jsonschema
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pp_cli import object_path, require_bin, run_cli, shard_labels

REPO = Path(__file__).resolve().parents[2]
SCHEMA_DIR = REPO / "schema"
REF = "demo"
# Small enough to run in a second, big enough for several shards, a test split and pairs.
SUBJECTS, LABELS, VIEWS = 4, 200, 5
PATCH_BYTES = 64 * 64
TABLES = ("subjects", "cameras", "points", "pairs")


def b3(data: bytes) -> str:
    return blake3.blake3(data).hexdigest()


# ---------------------------------------------------------------------------------------------
# Fixtures: one store for the whole module (read-only tests); corruption tests work on copies.


@pytest.fixture(scope="module", params=["procedural", "built"])
def variant(request) -> str:
    return request.param


@pytest.fixture(scope="module")
def store(variant, tmp_path_factory) -> Path:
    """Every check runs on two stores: procedurally generated patches (fast, many shards), and a
    version the builder made from synthetic COLMAP workspaces (one subject fails on purpose)."""
    require_bin()
    base = tmp_path_factory.mktemp(variant)
    out = base / "demo.pp-store"
    if variant == "procedural":
        run_cli(
            "demo", "--procedural", "--out", out,
            "--subjects", SUBJECTS, "--labels", LABELS, "--views", VIEWS,
        )
    else:
        ws = base / "ws"
        run_cli(
            "synth", "--out", ws, "--subjects", 3, "--width", 240, "--height", 320,
            "--dense-points", 500, "--test-every", 2, "--fail-every", 3,
        )
        run_cli("build", "--workspace", ws, "--store", out, "--ref", REF, "--pairs", 2000)
    return out


@pytest.fixture(scope="module")
def info(store) -> dict:
    return json.loads(run_cli("info", store, REF, "--json").stdout)


@pytest.fixture(scope="module")
def version_id(info) -> str:
    return info["version"]


@pytest.fixture(scope="module")
def manifest_bytes(store, version_id) -> bytes:
    return object_path(store, version_id).read_bytes()


@pytest.fixture(scope="module")
def manifest(manifest_bytes) -> dict:
    return json.loads(manifest_bytes)


@pytest.fixture(scope="module")
def tables(store, manifest) -> dict:
    return {
        name: pq.read_table(object_path(store, manifest["tables"][name]["id"]))
        for name in TABLES
    }


@pytest.fixture(scope="module")
def shard_tables(store, manifest) -> list:
    """Each shard read with Arrow's own IPC file reader, in manifest order."""
    out = []
    for shard in manifest["shards"]:
        reader = pa.ipc.open_file(pa.memory_map(str(object_path(store, shard["id"]))))
        out.append(reader.get_batch(0) if reader.num_record_batches == 1 else None)
    return out


@pytest.fixture(scope="module")
def patch_labels(manifest, shard_tables) -> list:
    """Label of every dataset patch: index i is position i of the shards concatenated in
    manifest order (the manifest lists shards in dataset order)."""
    labels = []
    for shard, batch in zip(manifest["shards"], shard_tables):
        labels.extend(shard_labels(manifest, shard, batch))
    return labels


# ---------------------------------------------------------------------------------------------
# Arrow schema files (schema/*.arrow.json) mapped to pyarrow types.

SIMPLE_TYPES = {
    "uint8": pa.uint8(),
    "uint32": pa.uint32(),
    "uint64": pa.uint64(),
    "int32": pa.int32(),
    "float32": pa.float32(),
    "float64": pa.float64(),
    "utf8": pa.utf8(),
    "bool": pa.bool_(),
}


def arrow_type(name: str) -> pa.DataType:
    if name in SIMPLE_TYPES:
        return SIMPLE_TYPES[name]
    m = re.fullmatch(r"fixed_size_binary\[(\d+)\]", name)
    if m:
        return pa.binary(int(m.group(1)))
    m = re.fullmatch(r"list<(.+)>", name)
    if m:
        return pa.list_(arrow_type(m.group(1)))
    raise ValueError(f"unknown type name {name!r} in a schema file")


def expected_fields(schema_file: str) -> list:
    spec = json.loads((SCHEMA_DIR / schema_file).read_text())
    return [(f["name"], arrow_type(f["type"]), f["nullable"]) for f in spec["fields"]]


def actual_fields(schema: pa.Schema) -> list:
    return [(f.name, f.type, f.nullable) for f in schema]


# ---------------------------------------------------------------------------------------------
# Manifest and object ids.


def test_info_json_names_the_version(info, version_id, manifest):
    assert re.fullmatch(r"[0-9a-f]{64}", version_id)
    assert info["manifest"] == manifest


def test_version_id_is_blake3_of_manifest(manifest_bytes, version_id):
    assert b3(manifest_bytes) == version_id


def test_manifest_is_canonical_json(manifest_bytes, manifest):
    canonical = json.dumps(
        manifest, sort_keys=True, separators=(",", ":"), ensure_ascii=False
    ).encode()
    assert manifest_bytes == canonical


def test_manifest_validates_against_json_schema(manifest):
    schema = json.loads((SCHEMA_DIR / "manifest.schema.json").read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    errors = list(jsonschema.Draft202012Validator(schema).iter_errors(manifest))
    assert not errors, [f"{list(e.path)}: {e.message}" for e in errors]


def test_every_object_hashes_to_its_name(store, manifest, version_id):
    found = set()
    for path in (store / "objects").glob("*/*"):
        object_id = path.parent.name + path.name
        assert b3(path.read_bytes()) == object_id, path
        found.add(object_id)
    referenced = {version_id} | {s["id"] for s in manifest["shards"]}
    referenced |= {manifest["tables"][t]["id"] for t in TABLES}
    assert found == referenced


def test_raw_sizes_match_object_files(store, manifest):
    refs = list(manifest["shards"]) + [manifest["tables"][t] for t in TABLES]
    for ref in refs:
        assert object_path(store, ref["id"]).stat().st_size == ref["raw_size"], ref["kind"]


# ---------------------------------------------------------------------------------------------
# Shards (Arrow IPC files).


def test_shards_hold_exactly_one_record_batch(store, manifest, variant):
    # One shard per successful subject (none is over the size cap here).
    assert len(manifest["shards"]) == (SUBJECTS if variant == "procedural" else 2)
    for shard in manifest["shards"]:
        reader = pa.ipc.open_file(pa.memory_map(str(object_path(store, shard["id"]))))
        assert reader.num_record_batches == 1, shard["id"]


def test_shard_schema_matches_schema_file(shard_tables):
    want = expected_fields("shard.arrow.json")
    for batch in shard_tables:
        assert actual_fields(batch.schema) == want


def test_shard_rows_and_labels_match_manifest(manifest, shard_tables):
    for shard, batch in zip(manifest["shards"], shard_tables):
        assert batch.num_rows == shard["rows"]
        labels = shard_labels(manifest, shard, batch)
        lo, hi = shard["first_label"], shard["first_label"] + shard["labels"]
        assert all(lo <= label < hi for label in labels)
        assert len(set(labels)) == shard["labels"]


def test_shard_rows_sorted_by_label_then_image(shard_tables):
    for batch in shard_tables:
        keys = list(zip(batch.column("label").to_pylist(), batch.column("image_id").to_pylist()))
        assert keys == sorted(keys)


def test_shard_pixels_are_aligned_and_zero_copy(store, manifest):
    """A reader memory-maps a shard and gets the pixel column without copying: the buffer
    must point into the mapping, 64-byte aligned (SPEC.md §3, Arrow IPC alignment)."""
    for shard in manifest["shards"]:
        path = str(object_path(store, shard["id"]))
        mapped = pa.memory_map(path)
        batch = pa.ipc.open_file(mapped).get_batch(0)
        mapped.seek(0)
        whole = mapped.read_buffer()  # zero-copy view of the whole mapping
        pixels = batch.column("pixels").buffers()[1]
        assert pixels.address % 64 == 0
        assert whole.address <= pixels.address
        assert pixels.address + pixels.size <= whole.address + whole.size
        assert pixels.size >= shard["rows"] * PATCH_BYTES


def test_patch_bytes_readable_through_buffer_protocol(store, manifest):
    shard = manifest["shards"][0]
    path = object_path(store, shard["id"])
    batch = pa.ipc.open_file(pa.memory_map(str(path))).get_batch(0)
    pixels = batch.column("pixels")
    data = memoryview(pixels.buffers()[1])
    raw = path.read_bytes()
    for row in (0, 1, shard["rows"] // 2, shard["rows"] - 1):
        patch = data[row * PATCH_BYTES : (row + 1) * PATCH_BYTES]
        assert len(patch) == PATCH_BYTES
        assert bytes(patch) == pixels[row].as_py()
        # The patch bytes sit verbatim in the file (no compression, no re-encoding).
        assert bytes(patch) in raw


def test_patch_bytes_readable_with_numpy(store, manifest):
    import numpy as np  # pinned by .ci/run: a missing numpy must fail, not skip
    shard = manifest["shards"][-1]
    batch = pa.ipc.open_file(pa.memory_map(str(object_path(store, shard["id"])))).get_batch(0)
    pixels = batch.column("pixels")
    flat = np.frombuffer(pixels.buffers()[1], dtype=np.uint8)
    for row in (0, shard["rows"] - 1):
        patch = flat[row * PATCH_BYTES : (row + 1) * PATCH_BYTES]
        assert patch.nbytes == PATCH_BYTES
        assert patch.reshape(64, 64).tobytes() == pixels[row].as_py()


# ---------------------------------------------------------------------------------------------
# Metadata tables (Parquet).


@pytest.mark.parametrize("name", TABLES)
def test_table_schema_and_rows(name, manifest, tables):
    table = tables[name]
    assert actual_fields(table.schema) == expected_fields(f"{name}.arrow.json")
    assert table.num_rows == manifest["tables"][name]["rows"]


def test_points_labels_are_dense(tables):
    labels = tables["points"].column("label").to_pylist()
    assert labels == list(range(len(labels)))


def test_points_n_views_match_shard_patch_counts(tables, patch_labels):
    counts = collections.Counter(patch_labels)
    n_views = tables["points"].column("n_views").to_pylist()
    assert [counts[label] for label in range(len(n_views))] == n_views
    assert set(counts) == set(range(len(n_views)))


def test_subjects_n_patches_equal_their_shard_rows(manifest, tables):
    rows_by_subject = collections.Counter()
    for shard in manifest["shards"]:
        rows_by_subject[shard["subject"]] += shard["rows"]
    subjects = tables["subjects"].to_pylist()
    assert [s["id"] for s in subjects] == sorted(s["id"] for s in subjects)
    for s in subjects:
        assert s["n_patches"] == rows_by_subject[s["id"]], s["id"]


def test_stats_recomputed_from_tables(variant, manifest, tables):
    subjects = tables["subjects"].to_pylist()
    rows_by_subject = collections.Counter()
    for shard in manifest["shards"]:
        rows_by_subject[shard["subject"]] += shard["rows"]
    by_split = collections.Counter()
    for s in subjects:
        by_split[s["split"]] += rows_by_subject[s["id"]]
    stats = {
        "subjects_ok": sum(s["status"] == "ok" for s in subjects),
        "subjects_failed": sum(s["status"] == "failed" for s in subjects),
        "dense_points": tables["points"].num_rows,
        "patches_total": sum(rows_by_subject.values()),
        "patches_train": by_split["train"],
        "patches_test": by_split["test"],
        "patches_holdout": by_split["holdout"],
    }
    assert stats == manifest["stats"]
    # The demo's own shape, so a silently empty version cannot pass the line above.
    if variant == "procedural":
        assert stats["patches_total"] == SUBJECTS * LABELS * VIEWS
    else:
        assert (stats["subjects_ok"], stats["subjects_failed"]) == (2, 1)
        assert stats["patches_total"] > 1000
    assert stats["patches_test"] > 0


def test_pairs_are_valid_test_split_pairs(manifest, tables, patch_labels):
    # Subject of every dataset patch, from the shard order.
    patch_subject = []
    for shard in manifest["shards"]:
        patch_subject.extend([shard["subject"]] * shard["rows"])
    split = {s["id"]: s["split"] for s in tables["subjects"].to_pylist()}
    pairs = tables["pairs"]
    a = pairs.column("patch_a").to_pylist()
    b = pairs.column("patch_b").to_pylist()
    match = pairs.column("is_match").to_pylist()
    assert len(a) > 0
    total = len(patch_labels)
    for i, (pa_, pb, m) in enumerate(zip(a, b, match)):
        assert pa_ < total and pb < total, i
        assert m == (patch_labels[pa_] == patch_labels[pb]), i
        assert split[patch_subject[pa_]] == "test" and split[patch_subject[pb]] == "test", i
        assert m == (i % 2 == 0), i  # SPEC.md §4.4: positives at even rows, negatives at odd
    assert sum(match) * 2 == len(match)


# ---------------------------------------------------------------------------------------------
# verify and error reporting on damaged copies.


def test_verify_passes_on_fresh_store(store):
    proc = run_cli("verify", store)
    assert proc.stdout.startswith("ok"), proc.stdout


def flip_middle_byte(path: Path):
    path.chmod(0o644)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def object_of_kind(kind, manifest, version_id) -> str:
    if kind == "shard":
        return manifest["shards"][1]["id"]  # not the first, so order bugs would show
    if kind == "manifest":
        return version_id
    return manifest["tables"][kind.removeprefix("table:")]["id"]


@pytest.mark.parametrize("kind", ["shard", *[f"table:{t}" for t in TABLES], "manifest"])
def test_verify_reports_flipped_byte(kind, store, manifest, version_id, tmp_path):
    object_id = object_of_kind(kind, manifest, version_id)
    copy = tmp_path / "copy"
    shutil.copytree(store, copy)
    flip_middle_byte(object_path(copy, object_id))
    proc = run_cli("verify", copy, check=False)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    bad = [line for line in proc.stdout.splitlines() if object_id in line]
    assert bad, proc.stdout
    assert any(re.search(rf"(^|\s){re.escape(kind)}(\s|:|$)", line) for line in bad), bad


def test_info_on_truncated_manifest_fails_cleanly(store, version_id, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(store, copy)
    path = object_path(copy, version_id)
    path.chmod(0o644)
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.truncate(size // 2)
    proc = run_cli("info", copy, REF, check=False)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "manifest" in proc.stderr
    assert version_id in proc.stderr
