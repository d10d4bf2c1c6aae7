"""One DMCE round end to end (`porepatch dmce`): two candidates' features, pycolmap 4.2.1
mapping through `tools/dmce_map.py`, metrics, the selection rule, and the next version built
from the winner's sparse reconstructions with the round recorded in its provenance.

Candidates here are built-in descriptors (the CI CLI is built without libtorch); the choice
must be the one `porepatch select` makes from the same tables, each table must equal
`recon-metrics` (and pycolmap) on the models the round made, and the manifest must name the
winner, its parent and how the point cloud was made.
"""

import json
import sys

import pycolmap
import pytest

from pp_cli import REPO, require_bin, run_cli

MAPPER = f"{sys.executable} {REPO / 'tools' / 'dmce_map.py'}"


@pytest.fixture(scope="module")
def round_(tmp_path_factory):
    require_bin()
    root = tmp_path_factory.mktemp("dmce")
    ws, store = root / "ws", root / "store"
    run_cli("synth", "--out", ws, "--subjects", "2", "--seed", "8", "--width", "320", "--height", "400")
    run_cli("build", "--workspace", ws, "--store", store, "--ref", "v1")
    out = run_cli(
        "dmce", "--workspace", ws, "--store", store, "--from", "v1",
        "--candidates", "sift,raw", "--ref", "v2", "--label", "v2",
        "--target-keypoints", "1000", "--pairs", "1000", "--mapper", MAPPER, "--json",
    )
    return root, json.loads(out.stdout)


def test_the_choice_is_the_selection_rule_over_the_round_tables(round_):
    root, report = round_
    cands = report["round"]["candidates"]
    assert [c["name"] for c in cands] == ["sift", "raw"]
    files = []
    for c in cands:
        assert len(c["table"]["subjects"]) == 2
        assert all(v > 0 for v in c["seconds"].values())
        f = root / f"{c['name']}.json"
        f.write_text(json.dumps(c["table"]))
        files.append(f"{c['name']}={f}")
    selected = json.loads(run_cli("select", *files, "--json").stdout)
    assert selected["overall"]["winner"] == report["round"]["selection"]["winner"]
    # No dense clouds (CPU pycolmap): sparse points are the point cloud.
    assert report["round"]["selection"]["steps"][0]["criterion"] == "sparse_points_as_cloud"


def test_round_tables_equal_recon_metrics_and_pycolmap(round_):
    root, report = round_
    for i, c in enumerate(report["round"]["candidates"]):
        for j, row in enumerate(c["table"]["subjects"]):
            work = root / "ws" / "dmce" / f"c{i}" / f"s{j}"
            ours = json.loads(run_cli("recon-metrics", work, "--json").stdout)
            assert row["sparse_points"] == ours["sparse_points"]
            assert row["inlier_pairs"] == ours["database"]["inlier_pairs"]
            model = pycolmap.Reconstruction(ours["model"])
            assert ours["sparse_points"] == model.num_points3D()
            assert ours["registered_images"] == model.num_reg_images()
            assert ours["registered_images"] >= 12, f"{c['name']} s{j}: {ours}"


def test_next_version_records_the_winner_and_the_round(round_):
    root, report = round_
    winner = report["round"]["selection"]["winner"]
    nxt = report["next"]
    assert nxt["failed"] == [] and nxt["patches"] > 0
    info = json.loads(run_cli("info", root / "store", "v2", "--json").stdout)
    v1 = json.loads(run_cli("info", root / "store", "v1", "--json").stdout)
    manifest = info["manifest"]
    gen = manifest["provenance"]["generator"]
    assert gen["name"] == winner and gen["architecture"] == "handcrafted"
    assert gen["trained_on"] is None and gen["weights_blake3"] is None  # built-in winner
    assert manifest["parents"] == [v1["version"]]
    dmce = manifest["provenance"]["builder"]["options"]["dmce"]
    assert dmce["selected"] == winner and dmce["candidates"] == ["sift", "raw"]
    assert "sparse points" in dmce["point_cloud"]
    # The cloud of each subject is the winner's largest model's points with ≥ 2 views.
    w = [c["name"] for c in report["round"]["candidates"]].index(winner)
    total = 0
    for j in range(2):
        nxt_ws = root / "ws" / "dmce" / "next" / f"s{j}"
        model = pycolmap.Reconstruction(nxt_ws / "sparse" / "0")
        total += sum(1 for p in model.points3D.values() if len({e.image_id for e in p.track.elements}) >= 2)
        assert (nxt_ws / "fused.ply.vis").is_file()
        assert len(list((nxt_ws / "images").iterdir())) == 16
    assert report["cloud"]["points"] == total
    assert w in (0, 1)


def test_a_failing_mapper_is_exit_3_naming_it(round_, tmp_path):
    root, _ = round_
    out = run_cli(
        "dmce", "--workspace", root / "ws", "--store", root / "store", "--from", "v1",
        "--candidates", "raw", "--ref", "v3", "--target-keypoints", "300",
        "--work", tmp_path / "w", "--mapper", "false", check=False,
    )
    assert out.returncode == 3, out.stderr
    assert "false" in out.stderr
    refs = run_cli("log", root / "store").stdout
    assert "v3" not in refs
