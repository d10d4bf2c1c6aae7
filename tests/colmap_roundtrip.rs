//! COLMAP reader round trips: this crate's writers, then its readers, give back the same
//! model (binary and text, with and without rigs), read_model's detection, pose composition,
//! and the dense files (fused.ply binary/ASCII, fused.ply.vis, depth maps).

mod colmap_common;

use colmap_common::{legacy_model, quat, small_model, Files};
use porepatch::colmap::write::{
    write_binary, write_fused_ply, write_fused_vis, write_text, DensePoint,
};
use porepatch::colmap::{
    parse_fused_ply, read_binary, read_binary_from_bytes, read_depth_map, read_fused_ply,
    read_fused_vis, read_model, read_text, read_text_from_bytes, FusedPoint, Pose,
};

fn close(a: &Pose, b: &Pose, tol: f64) -> bool {
    // q and -q are the same rotation.
    let dot: f64 = a.qvec.iter().zip(&b.qvec).map(|(x, y)| x * y).sum();
    let s = if dot < 0.0 { -1.0 } else { 1.0 };
    a.qvec
        .iter()
        .zip(&b.qvec)
        .all(|(x, y)| (x - s * y).abs() < tol)
        && a.tvec.iter().zip(&b.tvec).all(|(x, y)| (x - y).abs() < tol)
}

#[test]
fn binary_round_trip_with_rigs() {
    let rec = small_model();
    let dir = tempfile::tempdir().unwrap();
    write_binary(dir.path(), &rec).unwrap();
    assert!(dir.path().join("rigs.bin").is_file());
    assert!(dir.path().join("frames.bin").is_file());
    let back = read_binary(dir.path()).unwrap();
    assert_eq!(back, rec);
    assert_eq!(back.image_order, vec![3, 1, 2]);
}

#[test]
fn text_round_trip_with_rigs() {
    let rec = small_model();
    let dir = tempfile::tempdir().unwrap();
    write_text(dir.path(), &rec).unwrap();
    let back = read_text(dir.path()).unwrap();
    assert_eq!(back, rec);
    // Names with spaces survive (NAME is the rest of the line).
    assert_eq!(back.images[&3].name, "solo 0002.jpg");
}

#[test]
fn legacy_round_trips_and_stale_rig_files_are_removed() {
    let dir = tempfile::tempdir().unwrap();
    write_binary(dir.path(), &small_model()).unwrap();
    write_text(dir.path(), &small_model()).unwrap();
    let legacy = legacy_model();
    write_binary(dir.path(), &legacy).unwrap();
    write_text(dir.path(), &legacy).unwrap();
    for f in ["rigs.bin", "frames.bin", "rigs.txt", "frames.txt"] {
        assert!(!dir.path().join(f).exists(), "{f} left behind");
    }
    assert_eq!(read_binary(dir.path()).unwrap(), legacy);
    assert_eq!(read_text(dir.path()).unwrap(), legacy);
}

#[test]
fn from_bytes_equals_from_disk() {
    let rec = small_model();
    let bin = Files::of(&rec, "bin");
    let txt = Files::of(&rec, "txt");
    assert_eq!(read_binary_from_bytes(&bin.bytes()).unwrap(), rec);
    assert_eq!(read_text_from_bytes(&txt.bytes()).unwrap(), rec);
}

#[test]
fn read_model_prefers_binary_and_falls_back_to_text() {
    let dir = tempfile::tempdir().unwrap();
    let mut text_version = small_model();
    text_version.images.get_mut(&1).unwrap().name = "from-text.png".into();
    write_text(dir.path(), &text_version).unwrap();
    assert_eq!(read_model(dir.path()).unwrap(), text_version);
    write_binary(dir.path(), &small_model()).unwrap();
    assert_eq!(read_model(dir.path()).unwrap(), small_model());
}

#[test]
fn text_reader_accepts_crlf_tabs_comments_and_a_missing_last_points_line() {
    let cameras = "# c\r\n\r\n1\tPINHOLE 640 480 500 500 320 240\r\n";
    let images = "# i\n1 1 0 0 0 0 0 5 1 a.png\n100 200 -1\n2 1 0 0 0 0 0 6 1 b.png";
    let points = "# p\n";
    let rec = read_text_from_bytes(&porepatch::colmap::ModelBytes {
        cameras: cameras.as_bytes(),
        images: images.as_bytes(),
        points3d: points.as_bytes(),
        rigs: None,
        frames: None,
    })
    .unwrap();
    assert_eq!(rec.images.len(), 2);
    assert_eq!(rec.images[&1].points2d.len(), 1);
    assert!(rec.images[&2].points2d.is_empty());
    assert_eq!(rec.image_order, vec![1, 2]);
}

#[test]
fn cam_from_world_composes_rig_and_frame() {
    let rec = small_model();
    let all = rec.cam_from_world_all().unwrap();
    for (id, im) in &rec.images {
        let composed = rec.cam_from_world(*id).unwrap();
        assert!(close(&composed, &im.cam_from_world, 1e-12), "image {id}");
        assert_eq!(all[id], composed);
    }
    // Where frames exist they win over the stored pose.
    let mut moved = rec.clone();
    moved.images.get_mut(&2).unwrap().cam_from_world = Pose::IDENTITY;
    assert!(close(
        &moved.cam_from_world(2).unwrap(),
        &rec.images[&2].cam_from_world,
        1e-12
    ));
    // A legacy model uses the stored pose.
    let mut legacy = legacy_model();
    legacy.images.get_mut(&2).unwrap().cam_from_world = Pose::IDENTITY;
    assert_eq!(legacy.cam_from_world(2).unwrap(), Pose::IDENTITY);
    assert!(rec.cam_from_world(99).is_err());
}

#[test]
fn compose_matches_matrix_product() {
    let a = Pose {
        qvec: quat([1.0, 2.0, 3.0], 0.7),
        tvec: [1.0, -2.0, 0.5],
    };
    let b = Pose {
        qvec: quat([-1.0, 0.5, 0.2], 1.1),
        tvec: [0.3, 0.2, -0.1],
    };
    let p = [0.4, -0.7, 2.0];
    let direct = a.apply(b.apply(p));
    let composed = a.compose(&b).apply(p);
    for k in 0..3 {
        assert!((direct[k] - composed[k]).abs() < 1e-12);
    }
}

#[test]
fn projection_reproduces_observations() {
    let rec = small_model();
    for p in rec.points3d.values() {
        for t in &p.track {
            let xy = rec.project(t.image_id, p.xyz).unwrap();
            let obs = rec.images[&t.image_id].points2d[t.point2d_idx as usize].xy;
            assert!((xy[0] - obs[0]).abs() < 1e-9 && (xy[1] - obs[1]).abs() < 1e-9);
        }
    }
    // Behind the camera (the centre minus the viewing direction): no projection.
    let pose = rec.cam_from_world(1).unwrap();
    let c = pose.center();
    let view = pose.rotation().inverse() * nalgebra::Vector3::new(0.0, 0.0, 1.0);
    let behind = [c[0] - view.x, c[1] - view.y, c[2] - view.z];
    assert_eq!(rec.project(1, behind), None);
    assert_eq!(rec.project(99, [0.0; 3]), None);
}

fn dense_points() -> Vec<DensePoint> {
    (0..5)
        .map(|i| {
            let f = i as f32;
            DensePoint {
                xyz: [f, -f * 0.5, 1.0 + f],
                normal: [0.0, 0.6, 0.8],
                rgb: [i as u8, 100, 255],
            }
        })
        .collect()
}

#[test]
fn fused_ply_and_vis_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let ply = dir.path().join("fused.ply");
    let vis = dir.path().join("fused.ply.vis");
    let points = dense_points();
    write_fused_ply(&ply, &points).unwrap();
    let visibility: Vec<Vec<u32>> = (0..points.len() as u32).map(|i| (0..i).collect()).collect();
    write_fused_vis(&vis, &visibility).unwrap();
    let back = read_fused_ply(&ply).unwrap();
    let expected: Vec<FusedPoint> = points.iter().copied().map(FusedPoint::from).collect();
    assert_eq!(back, expected);
    assert_eq!(read_fused_vis(&vis, back.len()).unwrap(), visibility);
}

#[test]
fn ascii_ply_with_extra_properties_lists_and_elements() {
    let text = "ply\r\nformat ascii 1.0\r\ncomment made by hand\r\nelement camera 1\r\n\
                property float f\r\nproperty list uchar int ids\r\nelement vertex 2\r\n\
                property double y\r\nproperty short junk\r\nproperty float x\r\n\
                property list uint float extra\r\nproperty float z\r\nproperty uchar red\r\n\
                property uchar green\r\nproperty uchar blue\r\nend_header\r\n\
                1.5 3 7 8 9\r\n2.5 -4 1.25 2 0.5 0.25 3.5 1 2 3\r\n-1 0 -2 0 -3 255 0 7\r\n";
    let points = parse_fused_ply("hand.ply", text.as_bytes()).unwrap();
    assert_eq!(
        points,
        vec![
            FusedPoint {
                xyz: [1.25, 2.5, 3.5],
                normal: None,
                rgb: Some([1, 2, 3])
            },
            FusedPoint {
                xyz: [-2.0, -1.0, -3.0],
                normal: None,
                rgb: Some([255, 0, 7])
            },
        ]
    );
}

#[test]
fn binary_ply_big_endian_doubles_without_colour() {
    let mut bytes = b"ply\nformat binary_big_endian 1.0\nelement face 1\nproperty list uchar int vertex_indices\nelement vertex 2\nproperty double x\nproperty double y\nproperty double z\nproperty int8 skip\nproperty float nx\nproperty float ny\nproperty float nz\nend_header\n".to_vec();
    bytes.push(3);
    for i in [0i32, 1, 2] {
        bytes.extend_from_slice(&i.to_be_bytes());
    }
    for v in 0..2 {
        for c in 0..3 {
            bytes.extend_from_slice(&(f64::from(v * 3 + c) + 0.5).to_be_bytes());
        }
        bytes.push(0xff);
        for n in [1.0f32, 0.0, 0.0] {
            bytes.extend_from_slice(&n.to_be_bytes());
        }
    }
    let points = parse_fused_ply("be.ply", &bytes).unwrap();
    assert_eq!(points.len(), 2);
    assert_eq!(points[1].xyz, [3.5, 4.5, 5.5]);
    assert_eq!(points[0].normal, Some([1.0, 0.0, 0.0]));
    assert_eq!(points[0].rgb, None);
}

#[test]
fn depth_map_reads_planes() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a.png.geometric.bin");
    let (w, h, c) = (3usize, 2usize, 2usize);
    let mut bytes = format!("{w}&{h}&{c}&").into_bytes();
    for i in 0..w * h * c {
        bytes.extend_from_slice(&(i as f32).to_le_bytes());
    }
    std::fs::write(&path, &bytes).unwrap();
    let map = read_depth_map(&path).unwrap();
    assert_eq!((map.width, map.height, map.channels), (w, h, c));
    // index = c·W·H + row·W + col
    assert_eq!(map.get(1, 2, 1), Some((w * h + w + 2) as f32));
    assert_eq!(map.get(0, 0, 0), Some(0.0));
    assert_eq!(map.get(2, 0, 0), None);
    assert_eq!(map.get(0, 3, 0), None);
    assert_eq!(map.get(0, 0, 2), None);
}
