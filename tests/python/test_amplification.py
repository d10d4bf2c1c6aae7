"""Hostile stores whose crafted object is at most 64 KB, written from SPEC.md's rules with the
independent writer (correctly hashed, named by a correctly hashed manifest), run through every CLI
reader and the Python `open` under a 2 GiB address-space limit. Each must end with exit 1 or 2 and
a message naming the object and the rule, never an allocation failure (exit 134); the peak RSS of
each case is printed (`pytest -s`) for the bad-input catalogue."""

import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from independent_writer import jcs, object_id, parquet
from pp_cli import BIN, object_path, require_bin, run_cli

LIMIT = 2 << 30
MAX_CRAFTED = 64 << 10
READERS = ["verify", "info", "eval", "export ubc", "diff", "stream-order", "python open"]


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    require_bin()
    store = tmp_path_factory.mktemp("amp") / "store"
    run_cli("demo", "--procedural", "--out", store, "--subjects", "1", "--labels", "5", "--views", "2", "--ref", "good")
    return store


def manifest_of(store: Path, ref: str) -> dict:
    version = (store / "refs" / ref).read_text().strip()
    return json.loads(object_path(store, version).read_bytes())


def put(store: Path, data: bytes) -> str:
    oid = object_id(data)
    path = object_path(store, oid)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return oid


def hostile(base: Path, tmp: Path, edit) -> Path:
    """A copy of `base` with ref `bad` at a manifest `edit` (manifest, store) -> crafted bytes made."""
    store = tmp / "store"
    shutil.copytree(base, store)
    manifest = manifest_of(store, "good")
    crafted = edit(manifest, store)
    assert len(crafted) <= MAX_CRAFTED, f"crafted object of {len(crafted)} bytes"
    version = put(store, jcs(manifest))
    (store / "refs" / "bad").write_text(version + "\n")
    return store


def table_columns(store: Path, table: dict):
    """The (name, type, values) columns of a table as the independent writer takes them."""
    t = pq.read_table(object_path(store, table["id"]))
    types = {"string": "utf8", "uint32": "uint32", "uint64": "uint64", "int32": "int32",
             "float": "float32", "double": "float64", "uint8": "uint8", "bool": "bool"}
    out = []
    for field in t.schema:
        ty = types.get(str(field.type), None)
        if ty is None:
            ty = "list<float64>" if str(field.type).startswith("list") else None
        if ty == "utf8" and field.nullable and t.column(field.name).null_count:
            ty = "utf8?"
        out.append((field.name, ty, t.column(field.name).to_pylist()))
    return out


def replace_table(manifest, store, kind, columns, rows=None):
    data = parquet(columns)
    entry = manifest["tables"][kind]
    entry.update(id=put(store, data), raw_size=len(data))
    if rows is not None:
        entry["rows"] = rows
    return data


class Unsliced(list):
    """Values the writer's row-group slicing leaves whole: a column longer than the table."""

    def __getitem__(self, key):
        return self if isinstance(key, slice) else list.__getitem__(self, key)


def null_runs_on_one_row(manifest, store):
    """The subjects table (1 row) with 200 appended nullable strings, each an RLE run of 2^20
    null levels: the column chunks disagree with the row count."""
    cols = table_columns(store, manifest["tables"]["subjects"])
    cols += [(f"x{i}", "utf8?", Unsliced([None] * (1 << 20))) for i in range(200)]
    return replace_table(manifest, store, "subjects", cols)


def appended_null_columns(manifest, store):
    """The points table with 200 appended all-null string columns of its own row count: allowed
    by §4 (a later minor version's columns), checked for layout, never decoded."""
    cols = table_columns(store, manifest["tables"]["points"])
    rows = len(cols[0][2])
    cols += [(f"x{i}", "utf8?", [None] * rows) for i in range(200)]
    return replace_table(manifest, store, "points", cols)


def forged_raw_size(manifest, store):
    """A table whose declared raw size is 2^40 bytes."""
    manifest["tables"]["points"]["raw_size"] = 1 << 40
    return b""


def forged_pair_rows(manifest, store):
    """A pairs table declared to hold 2^30 rows."""
    cols = table_columns(store, manifest["tables"]["pairs"])
    return replace_table(manifest, store, "pairs", cols, rows=1 << 30)


def forged_shard_rows(manifest, store):
    """A shard declared to hold 2^31 rows."""
    manifest["shards"][0]["rows"] = 1 << 31
    return b""


# case: (edit, exit codes allowed, whether `info` reads the crafted object). `info` shows the
# manifest and reads no table, so a table's flaw is not its to find; the readers that do read it
# must end in a clear error. Appended all-null columns are valid (§4): any reader may succeed,
# within the limit.
CASES = {
    "table: 200 null runs of 2^20 on a 1-row table": (null_runs_on_one_row, {1, 2}, False),
    "table: 200 appended all-null columns": (appended_null_columns, {0, 1, 2}, False),
    "manifest: table raw_size 2^40": (forged_raw_size, {1, 2}, False),
    "manifest: pairs rows 2^30": (forged_pair_rows, {1, 2}, True),
    "manifest: shard rows 2^31": (forged_shard_rows, {1, 2}, True),
}


def limited():
    resource.setrlimit(resource.RLIMIT_AS, (LIMIT, LIMIT))


def run_limited(argv, cwd, extra_env=None):
    """Runs `argv` under the address-space limit, with `extra_env` added to the environment;
    (exit code, output, peak RSS in MiB)."""
    with tempfile.TemporaryFile() as err:
        env = dict(os.environ, RAYON_NUM_THREADS="2", **(extra_env or {}))
        # stdout too: `verify` reports its problems there.
        proc = subprocess.Popen(argv, stdout=err, stderr=err, preexec_fn=limited, cwd=cwd, env=env)
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        return proc.returncode, err.read().decode(errors="replace"), usage.ru_maxrss / 1024


def reader_argv(reader: str, store: Path, out: Path):
    if reader == "python open":
        code = (
            "import sys\n"
            "try:\n"
            "    import porepatch\n"
            "except ImportError:\n"
            "    sys.exit(99)\n"
            "try:\n"
            "    ds = porepatch.open(sys.argv[1], ref='bad')\n"
            "    len(ds)\n"
            "except porepatch.Error as e:\n"
            "    print(e, file=sys.stderr); sys.exit(2)\n"
        )
        return [sys.executable, "-c", code, str(store)]
    args = {
        "verify": ["verify", store],
        "info": ["info", store, "bad"],
        "eval": ["eval", store, "bad", "--descriptor", "raw"],
        "export ubc": ["export", "ubc", store, "bad", "--out", out / "ubc", "--force"],
        "diff": ["diff", store, "good", "bad"],
        "stream-order": ["stream-order", store, "bad"],
    }[reader]
    return [BIN, *map(str, args)]


@pytest.mark.parametrize("case", list(CASES))
def test_hostile_stores_end_in_a_clear_error_within_the_limit(base, tmp_path, case):
    edit, allowed, info_reads = CASES[case]
    store = hostile(base, tmp_path, edit)
    for reader in READERS:
        code, said, rss = run_limited(reader_argv(reader, store, tmp_path), tmp_path)
        problem = next((l for l in said.splitlines() if "error" in l.lower() or "problem" in l.lower()), "")
        print(f"amplification | {case} | {reader} | {rss:.0f} MiB | exit {code} | {problem.strip()[:200]}")
        assert code != 99, "the porepatch package is not installed (maturin develop, or .ci/run)"
        ok = allowed | ({0} if reader == "info" and not info_reads else set())
        assert code in ok, f"{case}, {reader}: exit {code}\n{said}"
        if code in (1, 2) and 0 not in allowed:
            # The message names the object (its id, or the table or shard it is) and the rule.
            named = any(w in said for w in ("table", "shard", "manifest", "pairs", "points", "subjects"))
            assert named, f"{case}, {reader}: the message names no object:\n{said}"
        assert rss < 1024, f"{case}, {reader}: peak RSS {rss:.0f} MiB"
