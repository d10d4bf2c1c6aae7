"""What the Python tests share: the CLI binary `.ci/run` built, run with its output captured, and
where a raw store keeps an object."""

import os
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
BIN = os.environ.get("POREPATCH_BIN", str(REPO / "target" / "debug" / "porepatch"))


def run_cli(*args, check=True):
    """Runs `porepatch ARGS`; with `check`, a non-zero exit fails the test with its output."""
    proc = subprocess.run([BIN, *map(str, args)], capture_output=True, text=True)
    if check and proc.returncode != 0:
        raise AssertionError(
            f"porepatch {' '.join(map(str, args))} exited {proc.returncode}\n"
            f"stdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
        )
    return proc


def object_path(store: Path, object_id: str) -> Path:
    """The file of object `object_id` in the raw store at `store`."""
    return store / "objects" / object_id[:2] / object_id[2:]


def require_bin():
    """Fails (never skips) when the CLI binary is missing."""
    import pytest

    if not os.access(BIN, os.X_OK):
        pytest.fail(f"porepatch binary not found at {BIN}: cargo build -p porepatch-cli")


def shard_labels(manifest: dict, shard: dict, batch) -> list:
    """Dataset-wide labels of a shard's rows (SPEC.md §3.1): the `label` column, plus the shard's
    `first_label` when the version requires `local-labels` (format 2.2)."""
    stored = batch.column("label").to_pylist()
    if "local-labels" in manifest.get("required_features", []):
        return [shard["first_label"] + v for v in stored]
    return stored
