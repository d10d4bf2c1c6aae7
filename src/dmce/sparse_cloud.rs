//! The builder's point cloud from a sparse model, for DMCE rounds without dense MVS (no CUDA):
//! the sparse points stand in for `fused.ply`, their tracks for `fused.ply.vis`.

use std::path::Path;

use serde::Serialize;

use crate::colmap::write::{write_fused_ply, write_fused_vis, DensePoint};
use crate::colmap::Reconstruction;
use crate::error::{Error, Result};

/// What [`write_sparse_as_fused`] wrote.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct SparseCloud {
    /// Vertices written (points with at least `min_views` distinct registered images).
    pub points: u64,
    /// Points left out for fewer views.
    pub skipped: u64,
}

/// Writes `dir/fused.ply` and `dir/fused.ply.vis` from the 3D points of `rec`:
///
/// - one vertex per point seen by at least `min_views` distinct images of `rec`, in point-id
///   order (so `point_id` in the built version is that rank, stable for one model);
/// - its normal: the normalized mean of the unit vectors from the point to the centres of the
///   cameras that observe it (a sparse point has no surface normal; this one faces the views
///   that saw it, which is what the builder's frontal-view choice needs);
/// - its visibility: the positions in `rec.image_order` of its track's images, ascending, each
///   once (SPEC: `.vis` indexes the record order of `images.bin`).
///
/// Fails if a track names an image that is not in `rec.image_order` (the model is inconsistent).
pub fn write_sparse_as_fused(
    rec: &Reconstruction,
    dir: &Path,
    min_views: usize,
) -> Result<SparseCloud> {
    let position: std::collections::HashMap<u32, u32> = rec
        .image_order
        .iter()
        .enumerate()
        .map(|(i, &id)| (id, i as u32))
        .collect();
    let mut points = Vec::new();
    let mut visibility = Vec::new();
    let mut skipped = 0u64;
    for (id, p) in &rec.points3d {
        let mut seen = Vec::with_capacity(p.track.len());
        let mut normal = [0f64; 3];
        for t in &p.track {
            let (Some(&pos), Some(image)) =
                (position.get(&t.image_id), rec.images.get(&t.image_id))
            else {
                return Err(Error::parse(
                    dir,
                    format_args!("point {id}"),
                    format_args!(
                        "track names image {} that the model does not list",
                        t.image_id
                    ),
                ));
            };
            if seen.contains(&pos) {
                continue;
            }
            seen.push(pos);
            let c = image.cam_from_world.center();
            let d = [c[0] - p.xyz[0], c[1] - p.xyz[1], c[2] - p.xyz[2]];
            let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            if len > 0.0 && len.is_finite() {
                (0..3).for_each(|k| normal[k] += d[k] / len);
            }
        }
        if seen.len() < min_views {
            skipped += 1;
            continue;
        }
        seen.sort_unstable();
        let len = (normal[0] * normal[0] + normal[1] * normal[1] + normal[2] * normal[2]).sqrt();
        let unit = |k: usize| {
            if len > 0.0 {
                (normal[k] / len) as f32
            } else {
                0.0
            }
        };
        points.push(DensePoint {
            xyz: [p.xyz[0] as f32, p.xyz[1] as f32, p.xyz[2] as f32],
            normal: [unit(0), unit(1), unit(2)],
            rgb: p.rgb,
        });
        visibility.push(seen);
    }
    write_fused_ply(&dir.join("fused.ply"), &points)?;
    write_fused_vis(&dir.join("fused.ply.vis"), &visibility)?;
    Ok(SparseCloud {
        points: points.len() as u64,
        skipped,
    })
}
