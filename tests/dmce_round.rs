//! The pieces of a DMCE round that need no pycolmap: the sparse model as the builder's point
//! cloud (`write_sparse_as_fused`) and the build it feeds. The whole round, with pycolmap's
//! mapping, is `tests/python/test_dmce_round.py`.

use porepatch::build::subjects::read_subjects;
use porepatch::build::version::{build_version, BuildOptions};
use porepatch::colmap::dense::{read_fused_ply, read_fused_vis};
use porepatch::colmap::write::write_binary;
use porepatch::colmap::{read_model, TrackElement};
use porepatch::dmce::write_sparse_as_fused;
use porepatch::synth::{generate_workspace, SynthOptions};
use porepatch::{NoProgress, RefExpect, Store};

fn synth(dir: &std::path::Path) -> std::path::PathBuf {
    let options = SynthOptions {
        subjects: 1,
        seed: 21,
        width: 320,
        height: 400,
        dense_points: 2000,
        ..Default::default()
    };
    generate_workspace(dir, &options, &NoProgress).unwrap();
    dir.join("subjects.toml")
}

#[test]
fn sparse_points_become_vertices_with_track_visibility_and_view_facing_normals() {
    let dir = tempfile::tempdir().unwrap();
    let list = synth(&dir.path().join("ws"));
    let spec = &read_subjects(&list).unwrap()[0];
    let mut rec = read_model(spec.workspace.join("sparse").join("0")).unwrap();
    // One point seen once (left out at min_views 2) and one track naming an image twice.
    let ids: Vec<u64> = rec.points3d.keys().copied().collect();
    rec.points3d.get_mut(&ids[0]).unwrap().track.truncate(1);
    let dup = rec.points3d[&ids[1]].track[0];
    rec.points3d.get_mut(&ids[1]).unwrap().track.push(dup);

    let out = dir.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    let cloud = write_sparse_as_fused(&rec, &out, 2).unwrap();
    let kept: Vec<_> = rec
        .points3d
        .values()
        .filter(|p| {
            let mut images: Vec<u32> = p.track.iter().map(|t| t.image_id).collect();
            images.sort_unstable();
            images.dedup();
            images.len() >= 2
        })
        .collect();
    assert_eq!(cloud.points as usize, kept.len());
    assert_eq!(cloud.skipped as usize, rec.points3d.len() - kept.len());
    assert!(cloud.skipped >= 1);

    let ply = read_fused_ply(out.join("fused.ply")).unwrap();
    let vis = read_fused_vis(out.join("fused.ply.vis"), ply.len()).unwrap();
    assert_eq!(ply.len(), kept.len());
    for ((p, v), point) in ply.iter().zip(&vis).zip(&kept) {
        assert_eq!(p.xyz, point.xyz.map(|c| f64::from(c as f32)));
        // Visibility: the track's images as positions in the record order, once each.
        let mut expected: Vec<u32> = point
            .track
            .iter()
            .map(|t| {
                rec.image_order
                    .iter()
                    .position(|&id| id == t.image_id)
                    .unwrap() as u32
            })
            .collect();
        expected.sort_unstable();
        expected.dedup();
        assert_eq!(v, &expected);
        // The normal is a unit vector facing every camera that saw the point.
        let n = p.normal.expect("normals written");
        let len = n.iter().map(|c| c.powi(2)).sum::<f64>().sqrt();
        assert!((len - 1.0).abs() < 1e-5);
        for t in &point.track {
            let c = rec.images[&t.image_id].cam_from_world.center();
            let d: f64 = (0..3).map(|k| n[k] * (c[k] - point.xyz[k])).sum();
            assert!(d > 0.0, "normal faces away from image {}", t.image_id);
        }
    }

    // A track naming an image the model does not have is an error naming the point.
    rec.points3d
        .get_mut(&ids[2])
        .unwrap()
        .track
        .push(TrackElement {
            image_id: 9999,
            point2d_idx: 0,
        });
    let err = write_sparse_as_fused(&rec, &out, 2)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(&format!("point {}", ids[2])) && err.contains("9999"),
        "{err}"
    );
}

#[test]
fn the_builder_builds_a_version_from_the_sparse_cloud() {
    let dir = tempfile::tempdir().unwrap();
    let list = synth(&dir.path().join("ws"));
    let spec = read_subjects(&list).unwrap().remove(0);
    let rec = read_model(spec.workspace.join("sparse").join("0")).unwrap();
    // A workspace with only images, the sparse model and the cloud made from it.
    let ws = dir.path().join("next");
    std::fs::create_dir_all(ws.join("sparse").join("0")).unwrap();
    write_binary(&ws.join("sparse").join("0"), &rec).unwrap();
    std::fs::create_dir_all(ws.join("images")).unwrap();
    for e in std::fs::read_dir(spec.workspace.join("images")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), ws.join("images").join(e.file_name())).unwrap();
    }
    let cloud = write_sparse_as_fused(&rec, &ws, 2).unwrap();
    assert!(cloud.points > 100);
    let store = Store::create(dir.path().join("store"), porepatch::Encoding::Raw).unwrap();
    let next = porepatch::build::subjects::SubjectSpec {
        workspace: ws,
        frontal: None, // chosen from the view-facing normals
        ..spec
    };
    let options = BuildOptions {
        pairs: 200,
        ..Default::default()
    };
    let report = build_version(
        &store,
        &[next],
        &options,
        "next",
        RefExpect::Any,
        &NoProgress,
    )
    .unwrap();
    assert!(report.failed.is_empty(), "{:?}", report.failed);
    assert!(report.patches > 0);
}

#[test]
fn a_lone_cameras_file_is_read_with_the_model_checks() {
    let dir = tempfile::tempdir().unwrap();
    let list = synth(&dir.path().join("ws"));
    let spec = &read_subjects(&list).unwrap()[0];
    let model = spec.workspace.join("sparse").join("0");
    let rec = read_model(&model).unwrap();
    for f in ["cameras.bin", "cameras.txt"] {
        assert_eq!(
            porepatch::colmap::read_cameras(model.join(f)).unwrap(),
            rec.cameras
        );
    }
    // Truncated binary and a bad text record are errors naming the file.
    let bin = std::fs::read(model.join("cameras.bin")).unwrap();
    let cut = dir.path().join("cameras.bin");
    std::fs::write(&cut, &bin[..bin.len() - 3]).unwrap();
    let err = porepatch::colmap::read_cameras(&cut)
        .unwrap_err()
        .to_string();
    assert!(err.contains("cameras.bin"), "{err}");
    let txt = dir.path().join("cameras.txt");
    std::fs::write(&txt, "1 PINHOLE 640 480 500 500\n").unwrap();
    let err = porepatch::colmap::read_cameras(&txt)
        .unwrap_err()
        .to_string();
    assert!(err.contains("cameras.txt"), "{err}");
}
