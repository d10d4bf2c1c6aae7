"""`porepatch features` writes a database that COLMAP (pycolmap 4.2.1) reads, verifies and maps.

A synthetic subject (16 views of a textured face) goes through `porepatch features`; pycolmap
opens the database, its keypoints and matches are the ones the report counts, pycolmap's
geometric verification and incremental mapping run on it, and the largest model registers the
subject's images. `recon-metrics` of the mapped workspace then equals pycolmap's numbers.
"""

import json
import sqlite3

import numpy as np
import pytest

import pycolmap  # pinned by .ci/run: a missing pycolmap must fail, not skip

from pp_cli import require_bin, run_cli


@pytest.fixture(scope="module")
def subject(tmp_path_factory):
    require_bin()
    root = tmp_path_factory.mktemp("features")
    run_cli("synth", "--out", root / "ws", "--subjects", "1", "--seed", "3")
    return root / "ws" / "s000"


def features(ws, db, *extra, target="1500"):
    # PSIFT's detector (the default) aiming at 1500 keypoints per 480×640 view: the paper's
    # 10,000 is for 7.1 MP images, and exhaustive matching is quadratic in it.
    out = run_cli("features", "--workspace", ws, "--db", db, "--json", "--target-keypoints", target, *extra)
    return json.loads(out.stdout)


def test_database_is_what_pycolmap_reads(subject, tmp_path):
    db_path = tmp_path / "database.db"
    report = features(subject, db_path, "--descriptor", "sift")
    assert report["images"] == 16 and report["descriptors_stored"]
    db = pycolmap.Database.open(str(db_path))
    try:
        assert db.num_images() == 16 and db.num_cameras() >= 1
        assert db.num_keypoints() == report["keypoints"]
        assert db.num_matches() == report["matches"]
        assert db.num_matched_image_pairs() == report["matched_pairs"] > 0
        for image in db.read_all_images():
            kp = np.asarray(db.read_keypoints(image.image_id))
            cam = db.read_camera(image.camera_id)
            # COLMAP's convention: pixel centres at +0.5, and whole 64×64 patches inside.
            assert kp[:, 0].min() >= 32 and kp[:, 0].max() <= cam.width - 32
            assert kp[:, 1].min() >= 32 and kp[:, 1].max() <= cam.height - 32
            assert db.read_descriptors(image.image_id).data.shape == (len(kp), 128)
        pair_ids, matches = db.read_all_matches()
        for pair_id, m in zip(pair_ids, matches):
            id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
            assert id1 < id2 and len(m) >= 15
            n1, n2 = db.num_keypoints_for_image(id1), db.num_keypoints_for_image(id2)
            assert m[:, 0].max() < n1 and m[:, 1].max() < n2
            assert len(set(m[:, 0])) == len(m) and len(set(m[:, 1])) == len(m), "mutual NN"
    finally:
        db.close()


def test_pycolmap_verifies_and_maps_the_subject(subject, tmp_path):
    db_path = tmp_path / "database.db"
    report = features(subject, db_path, "--descriptor", "sift")
    pycolmap.geometric_verification(str(db_path))
    options = pycolmap.IncrementalPipelineOptions()
    options.ba_refine_focal_length = False
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
    options.num_threads = 2
    out = tmp_path / "sparse"
    out.mkdir()
    models = pycolmap.incremental_mapping(str(db_path), str(subject / "images"), str(out), options)
    assert models, "pycolmap made no model"
    largest = max(models.values(), key=lambda r: r.num_reg_images())
    assert largest.num_reg_images() == report["images"], largest.summary()
    assert largest.num_points3D() > 100

    # recon-metrics of the mapped workspace: pycolmap's own numbers and the ETH SQL.
    (tmp_path / "database.db").rename(tmp_path / "db-moved.db")
    ours = json.loads(
        run_cli(
            "recon-metrics", tmp_path, "--db", tmp_path / "db-moved.db", "--json"
        ).stdout
    )
    assert ours["registered_images"] == largest.num_reg_images()
    assert ours["sparse_points"] == largest.num_points3D()
    assert ours["observations"] == largest.compute_num_observations()
    assert ours["mean_reprojection_error"] == pytest.approx(
        largest.compute_mean_reprojection_error(), rel=1e-9
    )
    sql = sqlite3.connect(tmp_path / "db-moved.db")
    pairs, inliers = sql.execute(
        "SELECT count(*), sum(rows) FROM two_view_geometries WHERE rows > 0"
    ).fetchone()
    sql.close()
    assert ours["database"] == {"images": 16, "inlier_pairs": pairs, "inlier_matches": inliers}
    assert pairs > 0


def test_non_sift_descriptors_are_matched_but_not_stored(subject, tmp_path):
    db_path = tmp_path / "raw.db"
    report = features(subject, db_path, "--descriptor", "raw", "--max-keypoints", "400")
    assert report["dim"] == 1024 and not report["descriptors_stored"]
    db = pycolmap.Database.open(str(db_path))
    try:
        assert db.num_descriptors() == 0
        assert db.num_keypoints() == report["keypoints"] <= 16 * 400
        assert db.num_matches() == report["matches"] > 0
    finally:
        db.close()
    # An existing database is refused without --overwrite, and left as it was.
    before = db_path.read_bytes()
    out = run_cli("features", "--workspace", subject, "--db", db_path, check=False)
    assert out.returncode == 2 and "already exists" in out.stderr
    assert db_path.read_bytes() == before
    features(subject, db_path, "--descriptor", "sift", "--overwrite")
    db = pycolmap.Database.open(str(db_path))
    try:
        assert db.num_descriptors() == db.num_keypoints() > 0
    finally:
        db.close()


def test_a_workspace_with_only_cameras_txt(subject, tmp_path):
    """No sparse model yet: the intrinsics from cameras.txt, the images from images/."""
    import shutil

    ws = tmp_path / "ws"
    shutil.copytree(subject / "images", ws / "images")
    shutil.copy(subject / "sparse" / "0" / "cameras.txt", ws / "cameras.txt")
    full, bare = tmp_path / "full.db", tmp_path / "bare.db"
    features(subject, full, "--descriptor", "sift", target="300")
    report = features(ws, bare, "--descriptor", "sift", target="300")
    assert report["images"] == 16 and report["model"].endswith("cameras.txt")
    a, b = pycolmap.Database.open(str(full)), pycolmap.Database.open(str(bare))
    try:
        by_name = lambda db: {im.name: im for im in db.read_all_images()}  # noqa: E731
        fa, fb = by_name(a), by_name(b)
        assert sorted(fa) == sorted(fb)
        for name, im in fb.items():
            # The k-th image by name has the k-th camera by id: the synthetic rig's own pairing.
            assert b.read_camera(im.camera_id).params.tolist() == a.read_camera(fa[name].camera_id).params.tolist()
            assert (np.asarray(b.read_keypoints(im.image_id)) == np.asarray(a.read_keypoints(fa[name].image_id))).all()
        assert b.num_matches() == a.num_matches()
    finally:
        a.close()
        b.close()
    # Two cameras for sixteen images cannot be assigned: exit 2, saying how to fix it.
    lines = [l for l in (ws / "cameras.txt").read_text().splitlines() if l and not l.startswith("#")]
    (ws / "cameras.txt").write_text("\n".join(lines[:2]) + "\n")
    out = run_cli("features", "--workspace", ws, "--db", tmp_path / "x.db", check=False)
    assert out.returncode == 2 and "2 cameras for 16 images" in out.stderr, out.stderr
