//! A deterministic, stable-Rust fuzz smoke test: valid COLMAP model, PLY, .vis and depth-map
//! bytes, mutated from a fixed seed (byte flips, interesting values, insertions, deletions,
//! truncations), must parse to `Ok` or `Err`, never panic. The cargo-fuzz targets under
//! `fuzz/` drive the same entry points with coverage guidance.

mod colmap_common;
mod fuzz_common;

use colmap_common::{small_model, Files};
use fuzz_common::{mutate, no_panic, scale, Rng};
use porepatch::colmap::write::{write_fused_ply, write_fused_vis, DensePoint};
use porepatch::colmap::{
    parse_depth_map, parse_fused_ply, parse_fused_vis, read_binary_from_bytes,
    read_text_from_bytes, Reconstruction,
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
        no_panic(ext, it, || {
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
        no_panic(name, it, || {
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
        no_panic("vis", it, || {
            let _ = parse_fused_vis("fused.ply.vis", &v, 5);
        });
    }
}
