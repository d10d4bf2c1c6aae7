"""SPEC.md §5.1: another implementation reproduces the version id. `independent_writer.py`
(SPEC.md and schema/ only, no crate code) imports the same UBC directory as `porepatch import
ubc` and must compute the same object bytes and the same version id."""

import io
import os
import re
import subprocess
import time
from pathlib import Path

import pyarrow.parquet as pq

from independent_writer import es_number, import_ubc, jcs

REPO = Path(__file__).resolve().parents[2]
BIN = os.environ.get("POREPATCH_BIN", str(REPO / "target" / "debug" / "porepatch"))
EPOCH = 1_700_000_000


def cli(*args, env=None):
    proc = subprocess.run([BIN, *map(str, args)], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, f"porepatch {args}: {proc.stderr}"
    return proc.stdout


def crate_version() -> str:
    text = (REPO / "Cargo.toml").read_text()
    return re.search(r'\[workspace\.package\]\s*version = "([^"]+)"', text).group(1)


def test_numbers_follow_ecmascript():
    cases = {0.0: "0", 5.0: "5", -1.5: "-1.5", 0.1: "0.1", 1e21: "1e+21", 1e20: "100000000000000000000",
             1e-6: "0.000001", 1e-7: "1e-7", 1.5e-7: "1.5e-7", 5e-324: "5e-324",
             1.7976931348623157e308: "1.7976931348623157e+308", 333333333.3333333: "333333333.3333333",
             9007199254740992.0: "9007199254740992", 4.35: "4.35", 0.002: "0.002", 7: "7"}
    for x, want in cases.items():
        assert es_number(x) == want, (x, es_number(x), want)
    assert jcs({"b": [1, 2.5, "\u001f\n\u00e9/"], "a": {"\u00e9": 1, "z": None}}) == \
        '{"a":{"z":null,"é":1},"b":[1,2.5,"\\u001f\\né/"]}'.encode()


def test_python_writer_reproduces_the_rust_version_id(tmp_path):
    env = dict(os.environ, SOURCE_DATE_EPOCH=str(EPOCH))
    cli("demo", "--procedural", "--out", tmp_path / "src", "--subjects", 2, "--labels", 60,
        "--views", 3, env=env)
    ubc = tmp_path / "ubc"
    cli("export", "ubc", tmp_path / "src", "demo", "--out", ubc, "--pairs", 80, env=env)
    store = tmp_path / "imported"
    cli("import", "ubc", ubc, "--store", store, "--ref", "ubc", env=env)
    rust_version = (store / "refs" / "ubc").read_text().strip()

    created = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(EPOCH))
    version, objects, tables = import_ubc(ubc, created, crate_version())
    for oid, data in objects.items():
        path = store / "objects" / oid[:2] / oid[2:]
        assert path.exists(), f"the Python writer made object {oid} ({len(data)} bytes) that Rust did not"
        assert path.read_bytes() == data
    assert version == rust_version
    # The Python-written tables are ordinary Parquet to pyarrow.
    points = pq.read_table(io.BytesIO(tables["points"]))
    assert points.num_rows == 2 * 60 and points.schema.field("label").type == "uint32"
    pairs = pq.read_table(io.BytesIO(tables["pairs"])).to_pydict()
    assert len(pairs["patch_a"]) == 80 and sum(pairs["is_match"]) == 40
