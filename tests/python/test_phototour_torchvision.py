"""A real client of `porepatch export ubc`: torchvision's `datasets.PhotoTour` loads the export of
a demo version (synthetic faces, built by the real pipeline) under the name `liberty`, and its
patches, labels and matches must equal the version's exactly. Our side of the comparison is read
with pyarrow straight from the store's shard and table files, not through the Rust library.
Also: PIL sees mode "L" sheets, torchvision's stale `<root>/<name>.pt` cache is refused, and
export → import → export is byte-identical.
"""

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torchvision  # installed by .ci/run: this is the real client, never skipped
from PIL import Image

from pp_cli import object_path, run_cli, shard_labels

REF = "demo"
# torchvision's reader calls PIL's deprecated Image.getdata once per patch.
pytestmark = pytest.mark.filterwarnings("ignore:.*getdata is deprecated:DeprecationWarning")


@pytest.fixture(scope="module")
def store(synth_demo_store) -> Path:
    return synth_demo_store


@pytest.fixture(scope="module")
def ours(store):
    """Patches (N×64×64 u8), labels and pairs of the demo version, read with pyarrow."""
    manifest = json.loads(run_cli("info", store, REF, "--json").stdout)["manifest"]
    patches, labels = [], []
    for shard in manifest["shards"]:
        batch = pa.ipc.open_file(pa.memory_map(str(object_path(store, shard["id"])))).get_batch(0)
        flat = np.frombuffer(batch.column("pixels").buffers()[1], dtype=np.uint8)
        patches.append(flat[: shard["rows"] * 4096].reshape(-1, 64, 64))
        labels.extend(shard_labels(manifest, shard, batch))
    pairs = pq.read_table(object_path(store, manifest["tables"]["pairs"]["id"])).to_pydict()
    return np.concatenate(patches), np.array(labels), pairs


@pytest.fixture(scope="module")
def export(store, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ubc")
    run_cli("export", "ubc", store, REF, "--out", root / "liberty")
    return root


@pytest.fixture(scope="module")
def phototour(export):
    return torchvision.datasets.PhotoTour(str(export), name="liberty", download=False)


def test_pil_reads_mode_l_sheets_with_our_bytes(export, ours):
    patches = ours[0]
    sheet = Image.open(export / "liberty" / "patches0000.bmp")
    assert sheet.mode == "L" and sheet.size == (1024, 1024)
    pixels = np.array(sheet)
    for cell in range(min(256, len(patches))):
        r, c = divmod(cell, 16)
        assert np.array_equal(pixels[r * 64:(r + 1) * 64, c * 64:(c + 1) * 64], patches[cell])
    for f in (export / "liberty").glob("*.bmp"):
        assert f.stat().st_size == 1_049_654


def test_phototour_patches_labels_and_matches_equal_ours(phototour, ours):
    patches, labels, pairs = ours
    n = len(labels)
    assert n > 256, "the demo should need more than one sheet"
    data = phototour.data.numpy()
    # torchvision keeps lens["liberty"] cells, i.e. every cell of a smaller export.
    assert len(data) == 16 * 16 * ((n + 255) // 256)
    assert np.array_equal(data[:n], patches)
    assert not data[n:].any(), "padding cells must be black"
    assert np.array_equal(phototour.labels.numpy(), labels)  # an export of all: point id = label
    m = phototour.matches.numpy()
    want = len(pairs["patch_a"])
    assert want >= 100_000, "the demo's pairs table supplies m50_100000 (else it is sampled)"
    assert m.shape == (100_000, 3)
    assert np.array_equal(m[:, 0], np.array(pairs["patch_a"][:100_000]))
    assert np.array_equal(m[:, 1], np.array(pairs["patch_b"][:100_000]))
    assert np.array_equal(m[:, 2], np.array(pairs["is_match"][:100_000], dtype=np.int64))
    assert m[:, 2].sum() == 50_000


def test_phototour_test_mode_yields_pairs(phototour):
    phototour.train = False
    try:
        a, b, match = phototour[0]
        m = phototour.matches[0]
        assert bool(match) == bool(m[2])
        assert np.array_equal(a.numpy(), phototour.data[m[0]].numpy())
        assert np.array_equal(b.numpy(), phototour.data[m[1]].numpy())
    finally:
        phototour.train = True


def test_stale_cache_is_refused(export, store, phototour):
    # Loading wrote <root>/liberty.pt: re-exporting there must refuse, then remove it on request.
    cache = export / "liberty.pt"
    assert cache.exists()
    proc = run_cli("export", "ubc", store, REF, "--out", export / "liberty", "--force", check=False)
    assert proc.returncode == 2
    assert "liberty.pt" in proc.stderr and "--remove-stale-cache" in proc.stderr
    run_cli(
        "export", "ubc", store, REF, "--out", export / "liberty", "--force",
        "--remove-stale-cache",
    )
    assert not cache.exists()
    assert not [p.name for p in export.iterdir() if p.name.startswith(".")], "temp dirs left"


def test_import_then_export_is_byte_identical(export, phototour, tmp_path):
    src = export / "liberty"
    store2 = tmp_path / "store2"
    run_cli("import", "ubc", src, "--store", store2, "--ref", "liberty", "--name", "liberty")
    again = tmp_path / "again" / "liberty"
    run_cli("export", "ubc", store2, "liberty", "--out", again)
    names = sorted(p.name for p in src.iterdir())
    assert names == sorted(p.name for p in again.iterdir())
    for name in names:
        assert (src / name).read_bytes() == (again / name).read_bytes(), name
    # The imported version reads back in torchvision exactly as the original export does.
    a = torchvision.datasets.PhotoTour(str(again.parent), name="liberty", download=False)
    b = phototour  # the original export, already read (reading costs ~30 s)
    assert np.array_equal(a.data.numpy(), b.data.numpy())
    assert np.array_equal(a.labels.numpy(), b.labels.numpy())
    assert np.array_equal(a.matches.numpy(), b.matches.numpy())
