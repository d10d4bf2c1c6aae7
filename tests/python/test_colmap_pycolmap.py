"""Cross-checks the Rust COLMAP reader and camera models against pycolmap, i.e. COLMAP itself.

pycolmap synthesizes reconstructions (rigs of several cameras, frames, tracks, 2D points with
and without 3D points) for every camera model this crate supports, and writes each with
`write_binary` and `write_text`. The `colmap_dump` example (this crate's reader) parses both
and prints JSON; the tests assert that

* binary and text parse to identical structures, and `read_model` prefers binary;
* the structures equal pycolmap's own view (cameras, poses, names, points2D, tracks, rigs,
  frames, image record order);
* the crate's projection of every track's 3D point lands within 1e-6 px of the stored 2D
  observation and of pycolmap's own `Camera.img_from_cam`;
* a model COLMAP 4.x has but this crate cannot project is refused by id, naming the file.

The helper binary comes from $POREPATCH_COLMAP_DUMP, else it is built with
`cargo build --example colmap_dump` (a no-op when up to date).
"""

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import pycolmap  # pinned by .ci/run: a missing pycolmap must fail, not skip

REPO = Path(__file__).resolve().parents[2]
TOL_PX = 1e-6

# Extra (distortion) parameters per model: moderate, all non-zero, so every term is exercised.
DISTORTION = {
    "SIMPLE_PINHOLE": [],
    "PINHOLE": [],
    "SIMPLE_RADIAL": [-0.05],
    "RADIAL": [-0.05, 0.01],
    "OPENCV": [-0.05, 0.01, 0.002, -0.001],
    "OPENCV_FISHEYE": [0.05, -0.01, 0.002, -0.001],
    "FULL_OPENCV": [-0.05, 0.01, 0.002, -0.001, 0.003, 0.02, -0.004, 0.001],
    "FOV": [0.9],
    "SIMPLE_RADIAL_FISHEYE": [0.04],
    "RADIAL_FISHEYE": [0.04, -0.01],
    "THIN_PRISM_FISHEYE": [0.05, -0.01, 0.002, -0.001, 0.003, -0.0005, 0.001, -0.002],
    "RAD_TAN_THIN_PRISM_FISHEYE": [
        0.05, -0.01, 0.003, -0.001, 0.0005, -0.0001, 0.002, -0.001, 0.001, -0.0005, -0.002, 0.0003,
    ],
    # COLMAP 4.x models (ids 12–17).
    "SIMPLE_DIVISION": [-0.05],
    "DIVISION": [0.03],
    "SIMPLE_FISHEYE": [],
    "FISHEYE": [],
    "EUCM": [0.6, 1.1],
    "EQUIRECTANGULAR": [],
}
UNDISTORTED = {"SIMPLE_PINHOLE", "PINHOLE"}


@pytest.fixture(scope="session")
def dump_bin():
    env = os.environ.get("POREPATCH_COLMAP_DUMP")
    if env:
        path = Path(env)
        assert path.is_file(), f"POREPATCH_COLMAP_DUMP={env} does not exist"
        return path
    subprocess.run(
        ["cargo", "build", "--quiet", "--example", "colmap_dump"], cwd=REPO, check=True
    )
    # Where cargo put it: CARGO_TARGET_DIR when set (a target directory outside the checkout).
    target = Path(os.environ.get("CARGO_TARGET_DIR") or REPO / "target")
    path = target / "debug" / "examples" / "colmap_dump"
    assert path.is_file()
    return path


def run_dump(dump_bin, model_dir, fmt="auto"):
    out = subprocess.run(
        [str(dump_bin), str(model_dir), fmt], capture_output=True, text=True, timeout=120
    )
    return out


def dump(dump_bin, model_dir, fmt="auto"):
    out = run_dump(dump_bin, model_dir, fmt)
    assert out.returncode == 0, f"colmap_dump {model_dir} {fmt} failed: {out.stderr}"
    return json.loads(out.stdout)


def params_for(model_name):
    model = getattr(pycolmap.CameraModelId, model_name)
    cam = pycolmap.Camera.create_from_model_id(0, model, 500.0, 640, 480)
    params = np.array(cam.params, dtype=float)
    extra = list(cam.extra_params_idxs())
    values = DISTORTION.get(model_name, [0.01] * len(extra))
    assert len(values) == len(extra), model_name
    params[extra] = values
    return model, [float(v) for v in params]


def synthesize(model_name, seed_points=40):
    model, params = params_for(model_name)
    opts = pycolmap.SyntheticDatasetOptions()
    opts.num_rigs = 2
    opts.num_cameras_per_rig = 2
    opts.num_frames_per_rig = 3
    opts.num_points3D = seed_points
    opts.camera_width = 640
    opts.camera_height = 480
    opts.camera_model_id = model
    opts.camera_params = params
    return pycolmap.synthesize_dataset(opts)


def write_both(rec, root):
    dirs = {}
    for name in ("bin", "txt", "both"):
        d = root / name
        d.mkdir()
        dirs[name] = d
    rec.write_binary(str(dirs["bin"]))
    rec.write_text(str(dirs["txt"]))
    rec.write_binary(str(dirs["both"]))
    rec.write_text(str(dirs["both"]))
    return dirs


def wxyz(rigid):
    x, y, z, w = (float(v) for v in rigid.rotation.quat)
    return [w, x, y, z]


def pose_close(ours, rigid, tol):
    q = np.array(ours["qvec"])
    t = np.array(ours["tvec"])
    q_ref = np.array(wxyz(rigid))
    t_ref = np.array(rigid.translation, dtype=float)
    if np.dot(q, q_ref) < 0:
        q_ref = -q_ref
    return np.abs(q - q_ref).max() < tol and np.abs(t - t_ref).max() < tol


def sensor_key(s):
    return (int(s.type.value), int(s.id))


@pytest.fixture(scope="module", params=sorted(DISTORTION))
def model_case(request, tmp_path_factory, dump_bin):
    name = request.param
    rec = synthesize(name)
    dirs = write_both(rec, tmp_path_factory.mktemp(name.lower()))
    return name, rec, dirs, dump(dump_bin, dirs["bin"], "bin")


def test_binary_and_text_parse_identically(model_case, dump_bin):
    name, _, dirs, from_bin = model_case
    from_txt = dump(dump_bin, dirs["txt"], "txt")
    assert from_bin == from_txt, f"{name}: binary and text models parse differently"
    assert dump(dump_bin, dirs["both"]) == from_bin
    assert dump(dump_bin, dirs["txt"]) == from_bin


def test_structures_equal_pycolmap(model_case):
    name, rec, _, ours = model_case
    # Cameras.
    assert [c["camera_id"] for c in ours["cameras"]] == sorted(rec.cameras.keys())
    for c in ours["cameras"]:
        cam = rec.cameras[c["camera_id"]]
        assert c["model"] == cam.model.name == name
        assert c["model_id"] == int(cam.model.value)
        assert (c["width"], c["height"]) == (cam.width, cam.height)
        assert c["params"] == [float(v) for v in cam.params]
    # Images: names, cameras, poses, 2D points; record order = pycolmap's registered order.
    assert ours["image_order"] == [int(i) for i in rec.reg_image_ids()]
    assert [i["image_id"] for i in ours["images"]] == sorted(rec.images.keys())
    for im in ours["images"]:
        ref = rec.images[im["image_id"]]
        assert im["name"] == ref.name
        assert im["camera_id"] == ref.camera_id
        cfw = ref.cam_from_world()
        # images.bin stores what pycolmap composes; we read it exactly ...
        assert im["stored_cam_from_world"]["qvec"] == wxyz(cfw)
        assert im["stored_cam_from_world"]["tvec"] == [float(v) for v in cfw.translation]
        # ... and compose rig x frame ourselves to the same pose.
        assert pose_close(im["cam_from_world"], cfw, 1e-12), im["image_id"]
        expected = [
            [float(p.xy[0]), float(p.xy[1]), int(p.point3D_id) if p.has_point3D() else None]
            for p in ref.points2D
        ]
        assert im["points2D"] == expected
        assert any(p[2] is None for p in im["points2D"]), "synthetic model lacks free 2D points"
    # 3D points and tracks.
    assert [p["point3D_id"] for p in ours["points3D"]] == sorted(rec.points3D.keys())
    for p in ours["points3D"]:
        ref = rec.points3D[p["point3D_id"]]
        assert p["xyz"] == [float(v) for v in ref.xyz]
        assert p["rgb"] == [int(v) for v in ref.color]
        assert p["error"] == float(ref.error)
        assert p["track"] == [[e.image_id, e.point2D_idx] for e in ref.track.elements]
    # Rigs and frames.
    assert [r["rig_id"] for r in ours["rigs"]] == sorted(rec.rigs.keys())
    for r in ours["rigs"]:
        ref = rec.rigs[r["rig_id"]]
        assert tuple(r["ref_sensor"]) == sensor_key(ref.ref_sensor_id)
        ours_sensors = {tuple(s["sensor"]): s["sensor_from_rig"] for s in r["sensors"]}
        ref_sensors = {sensor_key(s): pose for s, pose in ref.non_ref_sensors.items()}
        assert set(ours_sensors) == set(ref_sensors)
        assert ours_sensors, "synthetic rigs should have non-reference sensors"
        for key, pose in ref_sensors.items():
            if pose is None:
                assert ours_sensors[key] is None
            else:
                assert ours_sensors[key]["qvec"] == wxyz(pose)
                assert ours_sensors[key]["tvec"] == [float(v) for v in pose.translation]
    assert [f["frame_id"] for f in ours["frames"]] == sorted(rec.frames.keys())
    for f in ours["frames"]:
        ref = rec.frames[f["frame_id"]]
        assert f["rig_id"] == ref.rig_id
        assert f["rig_from_world"]["qvec"] == wxyz(ref.rig_from_world)
        assert f["rig_from_world"]["tvec"] == [float(v) for v in ref.rig_from_world.translation]
        got = {tuple(d) for d in f["data"]}
        want = {(int(d.sensor_id.type.value), int(d.sensor_id.id), int(d.id)) for d in ref.data_ids}
        assert got == want


def test_projection_matches_observations_and_pycolmap(model_case):
    name, rec, _, ours = model_case
    images = {im["image_id"]: im for im in ours["images"]}
    observations = sum(len(p.track.elements) for p in rec.points3D.values())
    assert len(ours["projections"]) == observations > 0
    worst_obs = worst_ref = 0.0
    for pr in ours["projections"]:
        assert pr["xy"] is not None, f"{name}: no projection for {pr}"
        xy = np.array(pr["xy"])
        obs = np.array(images[pr["image_id"]]["points2D"][pr["point2D_idx"]][:2])
        image = rec.images[pr["image_id"]]
        cam_point = image.cam_from_world() * rec.points3D[pr["point3D_id"]].xyz
        ref = rec.cameras[image.camera_id].img_from_cam(cam_point)
        assert ref is not None
        worst_obs = max(worst_obs, float(np.abs(xy - obs).max()))
        worst_ref = max(worst_ref, float(np.abs(xy - np.asarray(ref).ravel()).max()))
    # pycolmap synthesizes each observation as COLMAP's own projection, so both hold for every
    # model; for the undistorted ones the stored observation alone is the reference.
    assert worst_obs < TOL_PX, f"{name}: projection is {worst_obs} px from the observations"
    if name not in UNDISTORTED:
        assert worst_ref < TOL_PX, f"{name}: projection is {worst_ref} px from pycolmap's"


def test_every_pycolmap_model_is_covered():
    names = {m.name for m in pycolmap.CameraModelId.__members__.values() if m.value >= 0}
    assert names == set(DISTORTION), "a camera model pycolmap knows is not tested here"


def test_unknown_model_id_is_refused(tmp_path, dump_bin):
    dirs = write_both(synthesize("PINHOLE", seed_points=5), tmp_path)
    cameras = bytearray((dirs["bin"] / "cameras.bin").read_bytes())
    cameras[12:16] = (18).to_bytes(4, "little", signed=True)  # u64 count, u32 id, i32 model
    (dirs["bin"] / "cameras.bin").write_bytes(bytes(cameras))
    out = run_dump(dump_bin, dirs["bin"], "bin")
    assert out.returncode == 2, out.stdout[:200]
    assert "cameras.bin" in out.stderr and "unsupported camera model 18" in out.stderr, out.stderr


def test_legacy_model_without_rigs_uses_stored_poses(tmp_path, dump_bin):
    rec = synthesize("OPENCV", seed_points=10)
    full = tmp_path / "full"
    full.mkdir()
    rec.write_binary(str(full))
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    for f in ("cameras.bin", "images.bin", "points3D.bin"):
        shutil.copy(full / f, legacy / f)
    ours = dump(dump_bin, legacy, "bin")
    assert ours["rigs"] == [] and ours["frames"] == []
    ref = pycolmap.Reconstruction(str(legacy))
    for im in ours["images"]:
        assert im["cam_from_world"] == im["stored_cam_from_world"]
        assert pose_close(im["cam_from_world"], ref.images[im["image_id"]].cam_from_world(), 1e-12)
    # Everything else matches the model with rigs.
    with_rigs = dump(dump_bin, full, "bin")
    for key in ("cameras", "points3D", "image_order", "projections"):
        a, b = ours[key], with_rigs[key]
        if key == "projections":
            a = [p["xy"] for p in a]
            b = [p["xy"] for p in b]
            assert np.abs(np.array(a) - np.array(b)).max() < 1e-9
        else:
            assert a == b, key
