//! One subject's COLMAP workspace: images, the exact sparse model and the dense cloud.

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::BufWriter;
use std::path::Path;

use rayon::prelude::*;

use crate::colmap::write::{
    write_binary, write_fused_ply, write_fused_vis, write_text, DensePoint,
};
use crate::colmap::{Image, Point2D, Point3D, Reconstruction, TrackElement};
use crate::error::{Error, Result};
use crate::progress::Progress;
use crate::rng::SplitMix64;

use super::noise::{hash, unit};
use super::render::frames;
use super::surface::SurfacePoint;
use super::{SynthFailure, SynthScene};

/// Accept a uniform `(x, y)` sample with probability `stretch / STRETCH_CAP`, which makes the
/// samples uniform per unit of *skin area* wherever the slope is below the cap (steeper skin is
/// seen only at grazing angles anyway).
const STRETCH_CAP: f64 = 3.0;

/// What was written for one subject.
pub(crate) struct Written {
    pub dense_points: usize,
}

/// Area-uniform random surface points, rounded to `f32` positions (what `fused.ply` stores) so
/// that every later check uses exactly the written coordinates.
fn sample_surface(scene: &SynthScene, seed: u64, count: usize) -> Vec<SurfacePoint> {
    let [x0, x1, y0, y1] = scene.shape.bounds();
    let mut rng = SplitMix64::new(seed);
    let mut out = Vec::with_capacity(count);
    let mut attempts = 0usize;
    while out.len() < count && attempts < count.saturating_mul(40).max(1000) {
        attempts += 1;
        let x = x0 + (x1 - x0) * unit(rng.next_u64());
        let y = y0 + (y1 - y0) * unit(rng.next_u64());
        let accept = unit(rng.next_u64()) * STRETCH_CAP;
        let Some(p) = scene.shape.point(x, y) else {
            continue;
        };
        let stretch = 1.0 / -p.normal[2];
        if accept < stretch {
            let xyz = p.xyz.map(|v| f64::from(v as f32));
            out.push(SurfacePoint {
                xyz,
                normal: p.normal,
            });
        }
    }
    out
}

/// The share of surface samples that at least two cameras frame and face (a pilot sample,
/// before any rendering; occlusion removes a little more, which the caller's margin covers).
/// Never below 5 %, so hostile rigs cannot ask for unbounded samples.
fn framed_share(scene: &SynthScene) -> f64 {
    let pilot = sample_surface(scene, hash(&[scene.seed, scene.index as u64, 4]), 2000);
    let framed = pilot
        .iter()
        .filter(|p| {
            scene
                .cameras
                .iter()
                .filter(|c| frames(c, p.xyz, p.normal).is_some())
                .count()
                >= 2
        })
        .count();
    (framed as f64 / pilot.len().max(1) as f64).clamp(0.05, 1.0)
}

/// A bit per camera: which cameras see each point.
fn update_visibility(
    scene: &SynthScene,
    view: &super::RenderedView,
    cam: usize,
    points: &[SurfacePoint],
    mask: &mut [u64],
) {
    mask.par_iter_mut()
        .zip(points.par_iter())
        .for_each(|(m, p)| {
            if scene.visible(cam, view, p.xyz, p.normal) {
                *m |= 1u64 << cam;
            }
        });
}

/// Renders and writes the whole workspace of `scene` under `dir`.
pub(crate) fn write_subject(
    scene: &SynthScene,
    dir: &Path,
    dense_target: usize,
    failure: Option<SynthFailure>,
    progress: &dyn Progress,
) -> Result<Written> {
    // Replace what an earlier run left, so a subject that now fails on purpose cannot keep a
    // stale model.
    for sub in ["images", "sparse", "dense"] {
        let p = dir.join(sub);
        if p.exists() {
            fs::remove_dir_all(&p).map_err(|e| Error::io(&p, e))?;
        }
    }
    let images_dir = dir.join("images");
    fs::create_dir_all(&images_dir).map_err(|e| Error::io(&images_dir, e))?;

    // Oversample: points seen by fewer than two cameras (outside every frame, hidden, grazing)
    // are dropped, and the first `dense_target` survivors (in sampling order) are kept. The
    // pilot's framed share, less 20 % for occlusion, sizes the draw (≈ 1.5× on this rig).
    let sparse_target = (dense_target / 10).clamp(200, 4000);
    let share = framed_share(scene);
    let oversample = |target: usize| (target as f64 / (0.8 * share)).ceil() as usize + 256;
    let dense_seed = hash(&[scene.seed, scene.index as u64, 1]);
    let dense_cand = sample_surface(scene, dense_seed, oversample(dense_target));
    let sparse_seed = hash(&[scene.seed, scene.index as u64, 2]);
    let sparse_cand = sample_surface(scene, sparse_seed, oversample(sparse_target));
    let mut dense_mask = vec![0u64; dense_cand.len()];
    let mut sparse_mask = vec![0u64; sparse_cand.len()];

    for cam in 0..scene.cameras.len() {
        let view = scene.render(cam)?;
        write_png(
            &images_dir.join(&scene.cameras[cam].name),
            view.width,
            view.height,
            &view.pixels,
        )?;
        update_visibility(scene, &view, cam, &dense_cand, &mut dense_mask);
        update_visibility(scene, &view, cam, &sparse_cand, &mut sparse_mask);
        progress.advance(1);
    }

    let seen = |m: &u64| m.count_ones() >= 2;
    let dense: Vec<(&SurfacePoint, u64)> = dense_cand
        .iter()
        .zip(dense_mask)
        .filter(|(_, m)| seen(m))
        .take(dense_target)
        .collect();
    let sparse: Vec<(&SurfacePoint, u64)> = sparse_cand
        .iter()
        .zip(sparse_mask)
        .filter(|(_, m)| seen(m))
        .take(sparse_target)
        .collect();

    let rec = reconstruction(scene, &sparse);
    let sparse_dir = dir.join("sparse").join("0");
    match failure {
        Some(SynthFailure::MissingSparse) => {}
        Some(SynthFailure::TruncatedSparse) => {
            // A crash mid-write: the binary model only, images.bin cut in half.
            write_binary(&sparse_dir, &rec)?;
            let path = sparse_dir.join("images.bin");
            let len = fs::metadata(&path).map_err(|e| Error::io(&path, e))?.len();
            let f = fs::OpenOptions::new()
                .write(true)
                .open(&path)
                .map_err(|e| Error::io(&path, e))?;
            f.set_len(len / 2).map_err(|e| Error::io(&path, e))?;
        }
        _ => {
            write_binary(&sparse_dir, &rec)?;
            write_text(&sparse_dir, &rec)?;
        }
    }
    if failure == Some(SynthFailure::MissingDense) {
        return Ok(Written { dense_points: 0 });
    }
    let points: Vec<DensePoint> = dense
        .iter()
        .map(|(p, _)| DensePoint {
            xyz: p.xyz.map(|v| v as f32),
            normal: p.normal.map(|v| v as f32),
            rgb: scene.skin.rgb(p.xyz[0], p.xyz[1]),
        })
        .collect();
    // Image indices of .vis are positions in the record order, which is camera order here.
    let vis: Vec<Vec<u32>> = dense.iter().map(|(_, m)| bits(*m)).collect();
    let dense_dir = dir.join("dense");
    write_fused_ply(&dense_dir.join("fused.ply"), &points)?;
    write_fused_vis(&dense_dir.join("fused.ply.vis"), &vis)?;
    Ok(Written {
        dense_points: points.len(),
    })
}

/// The set bits of `m`, ascending.
fn bits(m: u64) -> Vec<u32> {
    (0..64).filter(|b| m & (1u64 << b) != 0).collect()
}

/// The exact sparse model: every point's observations are its projections; each image also
/// gets some keypoints without a 3D point, shuffled in among the others as real features are.
fn reconstruction(scene: &SynthScene, points: &[(&SurfacePoint, u64)]) -> Reconstruction {
    let mut rec = Reconstruction::default();
    let mut entries: Vec<Vec<([f64; 2], Option<u64>)>> = vec![Vec::new(); scene.cameras.len()];
    for (k, (p, m)) in points.iter().enumerate() {
        for cam in bits(*m) {
            if let Some(xy) = scene.cameras[cam as usize].project(p.xyz) {
                entries[cam as usize].push((xy, Some(k as u64 + 1)));
            }
        }
    }
    let mut tracks: BTreeMap<u64, Vec<TrackElement>> = BTreeMap::new();
    for (cam, list) in scene.cameras.iter().zip(entries.iter_mut()) {
        let mut rng = SplitMix64::new(hash(&[
            scene.seed,
            scene.index as u64,
            3,
            u64::from(cam.image_id),
        ]));
        for _ in 0..list.len() / 8 {
            let x = f64::from(cam.width) * unit(rng.next_u64());
            let y = f64::from(cam.height) * unit(rng.next_u64());
            list.push(([x, y], None));
        }
        for i in (1..list.len()).rev() {
            list.swap(i, rng.below(i as u64 + 1) as usize);
        }
        let mut points2d = Vec::with_capacity(list.len());
        for (idx, (xy, id)) in list.iter().enumerate() {
            if let Some(id) = id {
                tracks.entry(*id).or_default().push(TrackElement {
                    image_id: cam.image_id,
                    point2d_idx: idx as u32,
                });
            }
            points2d.push(Point2D {
                xy: *xy,
                point3d_id: *id,
            });
        }
        rec.cameras.insert(cam.image_id, cam.colmap_camera());
        rec.images.insert(
            cam.image_id,
            Image {
                image_id: cam.image_id,
                cam_from_world: cam.cam_from_world,
                camera_id: cam.image_id,
                name: cam.name.clone(),
                points2d,
            },
        );
        rec.image_order.push(cam.image_id);
    }
    for (k, (p, _)) in points.iter().enumerate() {
        let id = k as u64 + 1;
        rec.points3d.insert(
            id,
            Point3D {
                point3d_id: id,
                xyz: p.xyz,
                rgb: scene.skin.rgb(p.xyz[0], p.xyz[1]),
                error: 0.0,
                track: tracks.remove(&id).unwrap_or_default(),
            },
        );
    }
    rec
}

/// Writes an 8-bit greyscale PNG.
pub(crate) fn write_png(path: &Path, width: u32, height: u32, pixels: &[u8]) -> Result<()> {
    let file = File::create(path).map_err(|e| Error::io(path, e))?;
    let mut enc = png::Encoder::new(BufWriter::new(file), width, height);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    let io = |e: png::EncodingError| Error::io(path, std::io::Error::other(e));
    let mut w = enc.write_header().map_err(io)?;
    w.write_image_data(pixels).map_err(io)?;
    w.finish().map_err(io)
}
