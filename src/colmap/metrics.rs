//! Reconstruction metrics of the ETH local-feature benchmark (Schönberger et al., CVPR 2017),
//! as the PorePatch paper reports them (Tables 4 and 6): registered images, sparse points,
//! observations, mean track length, observations per image, mean reprojection error, dense
//! points and the inlier pairs and matches of geometric verification. Each is computed as
//! COLMAP computes it (`Reconstruction::Compute*`, `model_analyzer`, the ETH scripts' SQL), so
//! the numbers equal pycolmap's on the same files.
//!
//! ```
//! use porepatch::colmap::{sparse_metrics, Reconstruction};
//! let m = sparse_metrics(&Reconstruction::default());
//! assert_eq!((m.registered_images, m.sparse_points, m.mean_track_length), (0, 0, 0.0));
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::database::{read_database_stats, DatabaseStats};
use super::dense::ply_vertex_count;
use super::{read_model, Reconstruction};
use crate::error::{Error, Result};

/// The sparse-model metrics of one reconstruction.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SparseMetrics {
    /// Registered images (`NumRegImages`: the images of the model).
    pub registered_images: u64,
    /// 3D points (`NumPoints3D`).
    pub sparse_points: u64,
    /// 2D points of registered images that observe a 3D point (`ComputeNumObservations`).
    pub observations: u64,
    /// Observations per 3D point (0 without points).
    pub mean_track_length: f64,
    /// Observations per registered image (0 without images).
    pub observations_per_image: f64,
    /// The unweighted mean over 3D points of their stored mean reprojection error (pixels),
    /// skipping points whose error is −1 (unknown); 0 when no point has one. This is COLMAP's
    /// `ComputeMeanReprojectionError`, a mean of per-point means, not a mean over observations.
    pub mean_reprojection_error: f64,
}

/// Computes [`SparseMetrics`] exactly as COLMAP does.
pub fn sparse_metrics(rec: &Reconstruction) -> SparseMetrics {
    let registered_images = rec.images.len() as u64;
    let sparse_points = rec.points3d.len() as u64;
    let observations: u64 = rec
        .images
        .values()
        .map(|im| {
            im.points2d
                .iter()
                .filter(|p| p.point3d_id.is_some())
                .count() as u64
        })
        .sum();
    let ratio = |num: u64, den: u64| {
        if den == 0 {
            0.0
        } else {
            num as f64 / den as f64
        }
    };
    let (error_sum, with_error) = rec
        .points3d
        .values()
        .filter(|p| p.error != -1.0)
        .fold((0.0f64, 0u64), |(s, n), p| (s + p.error, n + 1));
    SparseMetrics {
        registered_images,
        sparse_points,
        observations,
        mean_track_length: ratio(observations, sparse_points),
        observations_per_image: ratio(observations, registered_images),
        mean_reprojection_error: if with_error == 0 {
            0.0
        } else {
            error_sum / with_error as f64
        },
    }
}

/// Every metric of one reconstruction (`porepatch recon-metrics --json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReconMetrics {
    /// The sparse model the metrics are of.
    pub model: PathBuf,
    /// How many sparse models the workspace holds (the largest is measured, as ETH does).
    pub models: u64,
    /// The sparse metrics.
    #[serde(flatten)]
    pub sparse: SparseMetrics,
    /// Points of the fused dense cloud (the `element vertex` count of `fused.ply`), when the
    /// workspace has one.
    pub dense_points: Option<u64>,
    /// The fused cloud counted.
    pub dense_ply: Option<PathBuf>,
    /// Images, verified pairs with inliers and their inlier matches, from `database.db`.
    pub database: Option<DatabaseStats>,
}

/// Where the inputs of [`recon_metrics`] are.
#[derive(Clone, Debug, Default)]
pub struct MetricsInputs {
    /// The database; `None` = `database.db` in the workspace when there is one.
    pub database: Option<PathBuf>,
}

/// The sparse model directories of a workspace, in order: the workspace itself when it holds a
/// model, else `sparse/0`, `sparse/1`, … (numeric order) or `sparse`, else `dense/sparse`.
pub fn model_dirs(workspace: &Path) -> Vec<PathBuf> {
    let holds_model = |d: &Path| {
        ["bin", "txt"]
            .iter()
            .any(|ext| d.join(format!("images.{ext}")).is_file())
    };
    if holds_model(workspace) {
        return vec![workspace.to_path_buf()];
    }
    let sparse = workspace.join("sparse");
    let mut numbered: Vec<(u64, PathBuf)> = std::fs::read_dir(&sparse)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let index = e.file_name().to_str()?.parse::<u64>().ok()?;
            let path = e.path();
            holds_model(&path).then_some((index, path))
        })
        .collect();
    numbered.sort();
    if !numbered.is_empty() {
        return numbered.into_iter().map(|(_, p)| p).collect();
    }
    [sparse, workspace.join("dense").join("sparse")]
        .into_iter()
        .filter(|d| holds_model(d))
        .take(1)
        .collect()
}

/// The metrics of a COLMAP workspace or a bare sparse model directory: the sparse model with
/// the most registered images (the first on a tie), the dense points of `dense/fused.ply` (or
/// `fused.ply`) beside it, and the verification statistics of the database.
pub fn recon_metrics(workspace: &Path, inputs: &MetricsInputs) -> Result<ReconMetrics> {
    let dirs = model_dirs(workspace);
    let Some((first, rest)) = dirs.split_first() else {
        return Err(Error::parse(
            workspace,
            "workspace",
            "no sparse model (cameras, images, points3D as .bin or .txt) in it, in sparse/N, \
             sparse or dense/sparse",
        ));
    };
    let (mut model, mut rec) = (first.clone(), read_model(first)?);
    for dir in rest {
        let other = read_model(dir)?;
        if other.images.len() > rec.images.len() {
            (model, rec) = (dir.clone(), other);
        }
    }
    let dense_ply = [
        workspace.join("dense").join("fused.ply"),
        workspace.join("fused.ply"),
    ]
    .into_iter()
    .find(|p| p.is_file());
    let dense_points = dense_ply.as_deref().map(ply_vertex_count).transpose()?;
    let database = inputs
        .database
        .clone()
        .or_else(|| Some(workspace.join("database.db")).filter(|p| p.is_file()));
    let database = database.as_deref().map(read_database_stats).transpose()?;
    Ok(ReconMetrics {
        model,
        models: dirs.len() as u64,
        sparse: sparse_metrics(&rec),
        dense_points,
        dense_ply,
        database,
    })
}
