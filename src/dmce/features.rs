//! `porepatch features`: any descriptor into a COLMAP database, the first step of a DMCE round
//! (the ETH benchmark's protocol; `shared/reference/dmce-loop.md` §2.6).
//!
//! ```text
//! WS/images + sparse model ──► DoG keypoints per image ──► 64×64 patches ──► descriptor
//!     ──► exhaustive matching (mutual NN + ratio 0.8, ≥ 15) ──► database.db (COLMAP 4.2)
//! ```
//!
//! The sparse model supplies the cameras (intrinsics) and the image list; its poses and points
//! are not used. Keypoints are PSIFT's detector ([`KeypointDetector`], or fixed DoG options) in COLMAP's
//! pixel convention; those too close to the border for a whole patch are dropped. Images are
//! processed in parallel, then pairs; the database is written in one transaction to a temporary
//! file and renamed, so an interrupted run leaves nothing.

use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use super::matching::{match_descriptors, MatchOptions};
use crate::build::extract::extract_patch;
use crate::build::image::GrayImage;
use crate::build::pipeline::image_file;
use crate::build::psift::{KeypointDetector, PsiftOptions};
use crate::colmap::database_write::{write_database, ImageFeatures, PairMatches};
use crate::colmap::{model_dirs, read_cameras, read_model, Image, Pose, Reconstruction};
use crate::describe::Descriptor;
use crate::error::{Error, Result};
use crate::format::PATCH_BYTES;
use crate::progress::Progress;

/// Options of [`extract_and_match`].
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FeatureOptions {
    /// The keypoint detector (default: PSIFT's, [`PsiftOptions::default`]).
    pub detector: KeypointDetector,
    /// Keep at most this many keypoints per image (the strongest); `None` keeps all.
    pub max_keypoints: Option<usize>,
    /// The matcher.
    pub matching: MatchOptions,
    /// Replace an existing database instead of refusing.
    pub overwrite: bool,
}

impl Default for FeatureOptions {
    fn default() -> Self {
        FeatureOptions {
            detector: KeypointDetector::Psift(PsiftOptions::default()),
            max_keypoints: None,
            matching: MatchOptions::default(),
            overwrite: false,
        }
    }
}

/// What [`extract_and_match`] wrote, with the time of each stage.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FeatureReport {
    /// The sparse model the cameras and images came from.
    pub model: PathBuf,
    /// The database written.
    pub database: PathBuf,
    /// The descriptor's name and dimension.
    pub descriptor: String,
    /// Descriptor length.
    pub dim: usize,
    /// Whether descriptors were stored (SIFT-compatible u8 × 128 only).
    pub descriptors_stored: bool,
    /// Images.
    pub images: usize,
    /// Keypoints over all images.
    pub keypoints: u64,
    /// Image pairs matched (all of them).
    pub pairs: u64,
    /// Pairs with at least the minimum number of matches (written).
    pub matched_pairs: u64,
    /// Matches written.
    pub matches: u64,
    /// Seconds spent detecting and describing, matching, and writing.
    pub seconds: StageSeconds,
}

/// Wall-clock seconds per stage.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StageSeconds {
    /// Decoding, detection, extraction and description.
    pub describe: f64,
    /// Matching every pair.
    pub matching: f64,
    /// Writing the database.
    pub write: f64,
}

struct Described {
    features: ImageFeatures,
    descriptors: Vec<f32>,
}

/// The sparse model and image directory of a workspace (or a bare model directory whose images
/// are in `../images` or `images` beside it); without a model, the cameras of `cameras.txt` /
/// `cameras.bin` (in the workspace or `sparse/`) for the images of `images/`
/// ([`cameras_only`]).
fn locate(workspace: &Path) -> Result<(PathBuf, PathBuf, Reconstruction)> {
    let Some(model) = model_dirs(workspace).into_iter().next() else {
        return cameras_only(workspace);
    };
    let images = image_dir(workspace);
    if !images.is_dir() {
        return Err(Error::parse(
            workspace,
            "workspace",
            format_args!("no image directory {}", images.display()),
        ));
    }
    let rec = read_model(&model)?;
    Ok((model, images, rec))
}

/// The image directory `features` reads for `workspace`: `dense/images` beside a model in
/// `dense/sparse` (COLMAP's undistorted workspace), else `images`.
pub(crate) fn image_dir(workspace: &Path) -> PathBuf {
    match model_dirs(workspace).first() {
        Some(model) if model.ends_with("dense/sparse") => workspace.join("dense").join("images"),
        _ => workspace.join("images"),
    }
}

/// Image files `features` reads (what `GrayImage::load` decodes).
const IMAGE_EXTENSIONS: [&str; 3] = ["png", "jpg", "jpeg"];

/// A workspace with intrinsics but no sparse model yet: the images of `WS/images` in name order
/// get ids 1, 2, … and either the one camera of the cameras file or, with one camera per image,
/// the cameras in id order (the k-th image by name gets the k-th camera by id).
fn cameras_only(workspace: &Path) -> Result<(PathBuf, PathBuf, Reconstruction)> {
    let candidates = [workspace.to_path_buf(), workspace.join("sparse")];
    let Some(file) = candidates
        .iter()
        .flat_map(|d| ["cameras.bin", "cameras.txt"].map(|f| d.join(f)))
        .find(|p| p.is_file())
    else {
        return Err(Error::parse(
            workspace,
            "workspace",
            "no sparse model (cameras, images, points3D) and no cameras.txt or cameras.bin for \
             the intrinsics",
        ));
    };
    let cameras = read_cameras(&file)?;
    let images = workspace.join("images");
    let mut names: Vec<String> = std::fs::read_dir(&images)
        .map_err(|e| Error::io(&images, e))?
        .filter_map(|e| e.ok())
        .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
        .filter_map(|e| e.file_name().into_string().ok())
        .filter(|n| {
            let lower = n.to_ascii_lowercase();
            IMAGE_EXTENSIONS
                .iter()
                .any(|x| lower.ends_with(&format!(".{x}")))
        })
        .collect();
    names.sort();
    let camera_ids: Vec<u32> = cameras.keys().copied().collect();
    let image_count = names.len();
    let camera_of = |k: usize| match camera_ids.len() {
        1 => Ok(camera_ids[0]),
        n if n == image_count => Ok(camera_ids[k]),
        n => Err(Error::parse(
            &file,
            "cameras",
            format_args!(
                "{n} cameras for {image_count} images: give one camera for all images, or one \
                 per image (assigned in name order)"
            ),
        )),
    };
    let mut rec = Reconstruction {
        cameras,
        ..Default::default()
    };
    for (k, name) in names.into_iter().enumerate() {
        let image_id = u32::try_from(k + 1)
            .map_err(|_| Error::input("images", k + 1, "at most 2^32 − 1 images"))?;
        rec.image_order.push(image_id);
        let camera_id = camera_of(k)?;
        rec.images.insert(
            image_id,
            Image {
                image_id,
                cam_from_world: Pose::IDENTITY,
                camera_id,
                name,
                points2d: Vec::new(),
            },
        );
    }
    Ok((file, images, rec))
}

fn describe_image(
    rec: &Reconstruction,
    images: &Path,
    image_id: u32,
    descriptor: &dyn Descriptor,
    options: &FeatureOptions,
) -> Result<Described> {
    // The caller iterates over rec.images' keys: the image exists.
    let im = &rec.images[&image_id];
    let path = image_file(images, &im.name).ok_or_else(|| {
        Error::parse(
            images,
            format_args!("image {image_id}"),
            format_args!(
                "name {:?} is not a relative path inside the directory",
                im.name
            ),
        )
    })?;
    let img = GrayImage::load(&path)?;
    let mut keypoints = Vec::new();
    let mut pixels = Vec::new();
    let mut patch = [0u8; PATCH_BYTES];
    let mut detected = options.detector.detect(&img)?;
    if let Some(n) = options.max_keypoints {
        detected.truncate(n);
    }
    for k in detected {
        if extract_patch(&img, f64::from(k.x), f64::from(k.y), &mut patch) {
            keypoints.push([k.x, k.y, k.scale, 0.0]);
            pixels.extend_from_slice(&patch);
        }
    }
    let dim = descriptor.dim();
    let mut descriptors = vec![0f32; keypoints.len() * dim];
    let batch = descriptor.batch_size().max(1);
    for (src, dst) in pixels
        .chunks(batch * PATCH_BYTES)
        .zip(descriptors.chunks_mut(batch * dim))
    {
        descriptor.describe(src, dst)?;
    }
    let sift_descriptors = sift_compatible(descriptor).then(|| quantize_sift(&descriptors));
    Ok(Described {
        features: ImageFeatures {
            image_id,
            camera_id: im.camera_id,
            name: im.name.clone(),
            keypoints,
            sift_descriptors,
        },
        descriptors,
    })
}

/// Whether COLMAP's SIFT matcher could use the descriptors (the built-in `sift`, 128-d).
fn sift_compatible(d: &dyn Descriptor) -> bool {
    d.name() == "sift" && d.dim() == 128
}

/// COLMAP's `FeatureDescriptorsToUnsignedByte`: `min(255, round(512·x))` of L2-normalized SIFT.
fn quantize_sift(values: &[f32]) -> Vec<u8> {
    values
        .iter()
        .map(|&v| (512.0 * v).round().clamp(0.0, 255.0) as u8)
        .collect()
}

/// Detects, describes and matches the images of a workspace and writes `database`:
///
/// ```text
/// WS/images + sparse model ──► keypoints per image ──► 64×64 patches ──► descriptor
///     ──► exhaustive matching (mutual NN + ratio 0.8, ≥ 15) ──► database.db (COLMAP 4.2)
/// ```
///
/// The sparse model supplies the cameras and the image list (its poses and points are not
/// used); keypoints too close to the border for a whole patch are dropped; the database is
/// written to a temporary file and renamed, so an interrupted run leaves nothing.
pub fn extract_and_match(
    workspace: &Path,
    descriptor: &dyn Descriptor,
    database: &Path,
    options: &FeatureOptions,
    progress: &dyn Progress,
) -> Result<FeatureReport> {
    options.detector.validate()?;
    options.matching.validate()?;
    if database.exists() && !options.overwrite {
        return Err(Error::input(
            "database",
            database.display(),
            "already exists (remove it, or pass --overwrite)",
        ));
    }
    let (model, images, rec) = locate(workspace)?;
    let ids: Vec<u32> = rec.images.keys().copied().collect();
    let start = Instant::now();
    progress.stage("describe", ids.len() as u64);
    let one = |&id: &u32| {
        let d = describe_image(&rec, &images, id, descriptor, options);
        progress.advance(1);
        d
    };
    let described: Vec<Described> = if descriptor.parallel() {
        ids.par_iter().map(one).collect::<Result<_>>()?
    } else {
        ids.iter().map(one).collect::<Result<_>>()?
    };
    let describe_s = start.elapsed().as_secs_f64();

    let start = Instant::now();
    let pairs: Vec<(usize, usize)> = (0..described.len())
        .flat_map(|a| (a + 1..described.len()).map(move |b| (a, b)))
        .collect();
    progress.stage("match", pairs.len() as u64);
    let dim = descriptor.dim();
    let matches: Vec<PairMatches> = pairs
        .par_iter()
        .map(|&(a, b)| {
            let (da, db) = (&described[a], &described[b]);
            let m = match_descriptors(&da.descriptors, &db.descriptors, dim, &options.matching);
            progress.advance(1);
            m.map(|matches| PairMatches {
                image_id1: da.features.image_id,
                image_id2: db.features.image_id,
                matches,
            })
        })
        .filter(|m| m.as_ref().map_or(true, |m| !m.matches.is_empty()))
        .collect::<Result<_>>()?;
    let matching_s = start.elapsed().as_secs_f64();

    let start = Instant::now();
    progress.stage("write", 1);
    let cameras: Vec<_> = rec.cameras.values().collect();
    let features: Vec<ImageFeatures> = described.into_iter().map(|d| d.features).collect();
    write_database(database, &cameras, &features, &matches, options.overwrite)?;
    progress.advance(1);
    Ok(FeatureReport {
        model,
        database: database.to_path_buf(),
        descriptor: descriptor.name().to_string(),
        dim,
        descriptors_stored: sift_compatible(descriptor),
        images: features.len(),
        keypoints: features.iter().map(|f| f.keypoints.len() as u64).sum(),
        pairs: pairs.len() as u64,
        matched_pairs: matches.len() as u64,
        matches: matches.iter().map(|m| m.matches.len() as u64).sum(),
        seconds: StageSeconds {
            describe: describe_s,
            matching: matching_s,
            write: start.elapsed().as_secs_f64(),
        },
    })
}
