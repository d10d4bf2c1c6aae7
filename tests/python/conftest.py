"""Fixtures shared by the Python test modules."""

import pytest

from pp_cli import require_bin, run_cli


@pytest.fixture(scope="session")
def synth_demo_store(tmp_path_factory):
    """`porepatch demo` (synthetic faces rendered, reconstructed and built; ref "demo"), built
    once per run: read-only for its users."""
    require_bin()
    base = tmp_path_factory.mktemp("synth-demo")
    out = base / "store"
    run_cli("demo", "--out", out, "--workspace", base / "ws", "--ref", "demo")
    return out
