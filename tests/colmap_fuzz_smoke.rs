//! A deterministic, stable-Rust fuzz smoke test: valid COLMAP model, PLY, .vis and depth-map
//! bytes, mutated from a fixed seed (byte flips, interesting values, insertions, deletions,
//! truncations), must parse to `Ok` or `Err`, never panic. The cargo-fuzz targets under
//! `fuzz/` drive the same entry points with coverage guidance.

mod colmap_common;
mod fuzz_common;

use colmap_common::{small_model, Files};
use fuzz_common::{bounded, mutate, scale, Recording, Rng};

#[global_allocator]
static ALLOCATOR: Recording = Recording;
use porepatch::colmap::write::{write_fused_ply, write_fused_vis, DensePoint};
use porepatch::colmap::{
    parse_depth_map, parse_fused_ply, parse_fused_vis, read_binary_from_bytes,
    read_text_from_bytes, ModelBytes, Reconstruction,
};

/// What a caller does with a parsed model: poses and projections must not panic either.
fn exercise(rec: &Reconstruction) {
    let _ = rec.cam_from_world_all();
    for p in rec.points3d.values() {
        for t in &p.track {
            let _ = rec.project(t.image_id, p.xyz);
        }
    }
    for (id, im) in &rec.images {
        let _ = rec.cam_from_world(*id);
        if let Some(cam) = rec.cameras.get(&im.camera_id) {
            for p in &im.points2d {
                let _ = cam.unproject(p.xy);
            }
        }
    }
}

fn fuzz_model(ext: &str, seed: u64, iterations: usize) {
    let base = Files::of(&small_model(), ext);
    let mut rng = Rng(seed);
    let mut ok = 0;
    for it in 0..iterations * scale() {
        let mut files = base.clone();
        let which = rng.below(5);
        let Some(target) = files.file_mut(which) else {
            continue;
        };
        mutate(&mut rng, target);
        let len: usize = (0..5).map(|i| files.bytes_of(i).len()).sum();
        bounded(ext, it, len, || {
            let parsed = if ext == "bin" {
                read_binary_from_bytes(&files.bytes())
            } else {
                read_text_from_bytes(&files.bytes())
            };
            if let Ok(rec) = parsed {
                ok += 1;
                exercise(&rec);
            }
        });
    }
    // Some mutations (a flipped colour or coordinate bit) leave a valid model.
    assert!(
        ok > 0,
        "no mutated {ext} model parsed: the mutations are too destructive"
    );
}

#[test]
fn binary_models_never_panic() {
    fuzz_model("bin", 0x5eed_0001, 12_000);
}

#[test]
fn text_models_never_panic() {
    fuzz_model("txt", 0x5eed_0002, 8_000);
}

fn dense_bytes() -> (Vec<u8>, Vec<u8>) {
    let dir = tempfile::tempdir().unwrap();
    let points: Vec<DensePoint> = (0..5)
        .map(|i| DensePoint {
            xyz: [i as f32, 1.0, 2.0],
            normal: [0.0, 0.0, 1.0],
            rgb: [i as u8, 2, 3],
        })
        .collect();
    write_fused_ply(&dir.path().join("fused.ply"), &points).unwrap();
    let vis: Vec<Vec<u32>> = (0..5).map(|i| (0..i).collect()).collect();
    write_fused_vis(&dir.path().join("fused.ply.vis"), &vis).unwrap();
    (
        std::fs::read(dir.path().join("fused.ply")).unwrap(),
        std::fs::read(dir.path().join("fused.ply.vis")).unwrap(),
    )
}

#[test]
fn ply_vis_and_depth_maps_never_panic() {
    let (ply, vis) = dense_bytes();
    let ascii = b"ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\n\
                  element vertex 3\nproperty float x\nproperty double y\nproperty float z\n\
                  property uchar red\nproperty uchar green\nproperty uchar blue\n\
                  property list uchar float extra\nend_header\n3 0 1 2\n1 2 3 4 5 6 0\n\
                  -1 -2 -3 7 8 9 2 0.5 0.25\n0 0 0 0 0 0 1 9\n"
        .to_vec();
    let mut depth = b"4&3&2&".to_vec();
    for i in 0..24 {
        depth.extend_from_slice(&(i as f32).to_le_bytes());
    }
    assert!(parse_fused_ply("a.ply", &ascii).is_ok());
    let mut rng = Rng(0x5eed_0003);
    for it in 0..8_000 * scale() {
        let (name, mut bytes) = match it % 4 {
            0 | 1 => ("ply", ply.clone()),
            2 => ("ascii ply", ascii.clone()),
            _ => ("depth", depth.clone()),
        };
        mutate(&mut rng, &mut bytes);
        bounded(name, it, bytes.len(), || {
            if name == "depth" {
                if let Ok(map) = parse_depth_map("d.bin", &bytes) {
                    let _ = map.get(map.height - 1, map.width - 1, map.channels - 1);
                }
            } else {
                let _ = parse_fused_ply("fused.ply", &bytes);
            }
        });
        let mut v = vis.clone();
        mutate(&mut rng, &mut v);
        bounded("vis", it, v.len(), || {
            let _ = parse_fused_vis("fused.ply.vis", &v, 5);
        });
    }
}

/// A text model of one camera and one image whose other files are `rigs`, `frames`, `images`'
/// POINTS2D line and `points3d`, as given.
fn text_model(rigs: &str, frames: &str, points2d: &str, points3d: &str) -> Vec<Vec<u8>> {
    vec![
        b"1 PINHOLE 100 100 50 50 50 50\n".to_vec(),
        format!("1 1 0 0 0 0 0 0 1 a.png\n{points2d}\n").into_bytes(),
        points3d.as_bytes().to_vec(),
        rigs.as_bytes().to_vec(),
        frames.as_bytes().to_vec(),
    ]
}

fn read_text_model(files: &[Vec<u8>]) {
    let bytes = ModelBytes {
        cameras: &files[0],
        images: &files[1],
        points3d: &files[2],
        rigs: (!files[3].is_empty()).then_some(&files[3][..]),
        frames: (!files[4].is_empty()).then_some(&files[4][..]),
    };
    let _ = read_text_from_bytes(&bytes);
}

/// Inputs written to make a reader hold as much as it can per byte read: the peak stays within
/// SPEC.md §7's bound. Each is a few MB, so that the factor, not the constant, decides.
#[test]
fn crafted_inputs_stay_within_the_memory_bound() {
    const N: usize = 400_000;
    let many_sensors = format!("1 {} CAMERA 1{}\n", N + 1, " IMU 1 0".repeat(N));
    let many_data = format!("1 1 1 0 0 0 0 0 0 {N}{}\n", " IMU 1 1".repeat(N));
    let cases: Vec<(&str, Vec<Vec<u8>>)> = vec![
        (
            "rigs.txt sensors",
            text_model(&many_sensors, "1 1 1 0 0 0 0 0 0 0\n", "", ""),
        ),
        (
            "frames.txt data",
            text_model("1 1 CAMERA 1\n", &many_data, "", ""),
        ),
        (
            "images.txt points2d",
            text_model("", "", &"0 0 -1 ".repeat(N), ""),
        ),
        (
            "points3D.txt track",
            text_model(
                "",
                "",
                "",
                &format!("1 0 0 0 0 0 0 0{}\n", " 1 0".repeat(N)),
            ),
        ),
    ];
    for (what, files) in &cases {
        let len = files.iter().map(Vec::len).sum();
        bounded(what, 0, len, || read_text_model(files));
    }

    // rigs.bin: one rig of N + 1 sensors, none with a pose (9 bytes each).
    let mut rigs = 1u64.to_le_bytes().to_vec();
    rigs.extend(1u32.to_le_bytes());
    rigs.extend((N as u32 + 1).to_le_bytes());
    rigs.extend([1i32.to_le_bytes(), 1u32.to_le_bytes()].concat());
    for k in 0..N as u32 {
        rigs.extend([0i32.to_le_bytes(), k.to_le_bytes()].concat());
        rigs.push(0);
    }
    let base = Files::of(&small_model(), "bin");
    let files = ModelBytes {
        cameras: base.bytes_of(0),
        images: base.bytes_of(1),
        points3d: base.bytes_of(2),
        rigs: Some(&rigs),
        frames: Some(&0u64.to_le_bytes()),
    };
    bounded("rigs.bin sensors", 0, rigs.len(), || {
        let _ = read_binary_from_bytes(&files);
    });

    // PLY: the smallest vertices each format allows; .vis: empty lists.
    let ascii = format!(
        "ply\nformat ascii 1.0\nelement vertex {N}\nproperty float x\nproperty float y\nproperty float z\nend_header\n{}",
        "0 0 0\n".repeat(N)
    );
    bounded("fused.ply ascii", 0, ascii.len(), || {
        let _ = parse_fused_ply("fused.ply", ascii.as_bytes());
    });
    let mut binary = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {N}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
    .into_bytes();
    binary.resize(binary.len() + 12 * N, 0);
    bounded("fused.ply binary", 0, binary.len(), || {
        let _ = parse_fused_ply("fused.ply", &binary);
    });
    let chars = "ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty char x\nproperty char y\nproperty char z\nend_header\n\0\0\0\0\0\0\0\0\0";
    let refused = parse_fused_ply("fused.ply", chars.as_bytes()).unwrap_err();
    assert!(
        refused.to_string().contains("coordinates are float"),
        "{refused}"
    );
    let mut vis = (N as u64).to_le_bytes().to_vec();
    vis.resize(vis.len() + 4 * N, 0);
    bounded("fused.ply.vis", 0, vis.len(), || {
        let _ = parse_fused_vis("fused.ply.vis", &vis, N);
    });
}
