"""`porepatch recon-metrics` equals pycolmap's (i.e. COLMAP's) own computation.

pycolmap synthesizes reconstructions; the tests make them uneven (per-point reprojection errors,
some unknown = −1, observations deleted so track lengths differ), write them as COLMAP
workspaces (`sparse/0`, `sparse/1`, a bare model directory, `dense/fused.ply`) and a
`database.db` through pycolmap's own Database writer, and compare every number of
`recon-metrics --json` with `Reconstruction.compute_*`, `Database.num_inlier_matches` and the
ETH benchmark's SQL run through Python's sqlite3.
"""

import json
import sqlite3
import struct

import numpy as np
import pytest

import pycolmap  # pinned by .ci/run: a missing pycolmap must fail, not skip

from pp_cli import require_bin, run_cli


def uneven_reconstruction(frames, points, seed):
    opts = pycolmap.SyntheticDatasetOptions()
    opts.num_rigs = 1
    opts.num_cameras_per_rig = 1
    opts.num_frames_per_rig = frames
    opts.num_points3D = points
    rec = pycolmap.synthesize_dataset(opts)
    rng = np.random.default_rng(seed)
    ids = sorted(rec.points3D.keys())
    for pid in ids:
        rec.points3D[pid].error = float(rng.uniform(0.1, 2.0))
    for pid in ids[:3]:
        rec.points3D[pid].error = -1.0  # unknown: COLMAP skips it in the mean
    # Shorten some tracks (keeping at least two observations each).
    for pid in ids[3 : len(ids) // 2]:
        el = rec.points3D[pid].track.elements[0]
        if rec.points3D[pid].track.length() > 2:
            rec.delete_observation(el.image_id, el.point2D_idx)
    return rec


def expected(rec):
    return {
        "registered_images": rec.num_reg_images(),
        "sparse_points": rec.num_points3D(),
        "observations": rec.compute_num_observations(),
        "mean_track_length": rec.compute_mean_track_length(),
        "observations_per_image": rec.compute_mean_observations_per_reg_image(),
        "mean_reprojection_error": rec.compute_mean_reprojection_error(),
    }


def write_ply(path, n):
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
    path.write_bytes(header.encode() + struct.pack(f"<{3 * n}f", *range(3 * n)))


def metrics(*args):
    require_bin()
    return json.loads(run_cli("recon-metrics", *args, "--json").stdout)


def assert_sparse_equal(ours, rec):
    for key, value in expected(rec).items():
        if isinstance(value, float):
            assert ours[key] == pytest.approx(value, rel=1e-12, abs=1e-12), key
        else:
            assert ours[key] == value, key


def test_largest_model_of_a_workspace_equals_pycolmap(tmp_path):
    big = uneven_reconstruction(frames=7, points=80, seed=1)
    small = uneven_reconstruction(frames=4, points=50, seed=2)
    assert big.compute_mean_reprojection_error() > 0.1
    assert len({p.track.length() for p in big.points3D.values()}) > 1
    for index, rec in [(0, small), (1, big)]:
        d = tmp_path / "sparse" / str(index)
        d.mkdir(parents=True)
        rec.write_binary(str(d))
    ours = metrics(tmp_path)
    assert ours["models"] == 2
    assert ours["model"].endswith("sparse/1"), "the model with the most images is measured"
    assert_sparse_equal(ours, big)
    assert ours["dense_points"] is None and ours["database"] is None


def test_bare_model_dir_text_and_binary_agree(tmp_path):
    rec = uneven_reconstruction(frames=5, points=40, seed=3)
    (tmp_path / "bin").mkdir()
    (tmp_path / "txt").mkdir()
    rec.write_binary(str(tmp_path / "bin"))
    rec.write_text(str(tmp_path / "txt"))
    from_bin = metrics(tmp_path / "bin")
    assert_sparse_equal(from_bin, rec)
    from_txt = metrics(tmp_path / "txt")
    # The text format rounds; the counts are exact, the means agree closely.
    for key in ("registered_images", "sparse_points", "observations"):
        assert from_txt[key] == from_bin[key]
    assert from_txt["mean_reprojection_error"] == pytest.approx(
        from_bin["mean_reprojection_error"], rel=1e-6
    )


def test_dense_points_and_database_statistics(tmp_path):
    rec = uneven_reconstruction(frames=6, points=40, seed=4)
    (tmp_path / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(str(tmp_path / "sparse" / "0"))
    (tmp_path / "dense").mkdir()
    write_ply(tmp_path / "dense" / "fused.ply", 1234)
    db_path = tmp_path / "database.db"
    db = pycolmap.Database.open(str(db_path))
    for c in rec.cameras.values():
        db.write_camera(c, use_camera_id=True)
    for r in rec.rigs.values():
        db.write_rig(r, use_rig_id=True)
    for f in rec.frames.values():
        db.write_frame(f, use_frame_id=True)
    for im in rec.images.values():
        db.write_image(im, use_image_id=True)
    ids = sorted(rec.images.keys())
    rng = np.random.default_rng(5)
    pairs = [(a, b) for i, a in enumerate(ids) for b in ids[i + 1 :]]
    for k, (a, b) in enumerate(pairs):
        tvg = pycolmap.TwoViewGeometry()
        # Every third pair failed verification (a row with no inliers, as COLMAP leaves it).
        n = 0 if k % 3 == 0 else int(rng.integers(15, 200))
        tvg.inlier_matches = np.stack([np.arange(n), np.arange(n)], axis=1).astype(np.uint32)
        db.write_two_view_geometry(a, b, tvg)
    num_inlier_matches, num_all_pairs = db.num_inlier_matches(), db.num_verified_image_pairs()
    db.close()

    ours = metrics(tmp_path)
    assert_sparse_equal(ours, rec)
    assert ours["dense_points"] == 1234
    assert ours["dense_ply"].endswith("dense/fused.ply")
    sql = sqlite3.connect(db_path)
    eth_pairs, eth_matches = sql.execute(
        "SELECT count(*), sum(rows) FROM two_view_geometries WHERE rows > 0"
    ).fetchone()
    (images,) = sql.execute("SELECT count(*) FROM images").fetchone()
    sql.close()
    assert ours["database"] == {
        "images": images,
        "inlier_pairs": eth_pairs,
        "inlier_matches": eth_matches,
    }
    assert eth_matches == num_inlier_matches
    assert eth_pairs < num_all_pairs == len(pairs), "the rows = 0 pairs are not inlier pairs"
    # --db names the database explicitly (here from another directory).
    moved = tmp_path / "elsewhere.db"
    db_path.rename(moved)
    assert metrics(tmp_path)["database"] is None
    assert metrics(tmp_path, "--db", moved)["database"]["inlier_matches"] == eth_matches


def test_hostile_inputs_fail_naming_the_file(tmp_path):
    require_bin()
    rec = uneven_reconstruction(frames=4, points=20, seed=6)
    rec.write_binary(str(tmp_path))
    (tmp_path / "fused.ply").write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 99999999\n"
        b"property float x\nproperty float y\nproperty float z\nend_header\n" + b"\0" * 12
    )
    out = run_cli("recon-metrics", tmp_path, check=False)
    assert out.returncode != 0 and "fused.ply" in out.stderr and "truncated" in out.stderr
    (tmp_path / "fused.ply").unlink()
    (tmp_path / "database.db").write_bytes(b"not a database, just bytes" * 100)
    out = run_cli("recon-metrics", tmp_path, check=False)
    assert out.returncode != 0 and "database.db" in out.stderr, out.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    out = run_cli("recon-metrics", empty, check=False)
    assert out.returncode != 0 and "no sparse model" in out.stderr, out.stderr
