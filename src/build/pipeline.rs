//! The paper's `ConstructPatchDataset`, per subject: frontal view → keypoints → keypoint-anchored
//! dense points → visible views → 64×64 patches → a [`SubjectInput`] (or a failed subject).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::anchor::KeypointGrid;
use super::detect::{detect_dog, read_keypoints_file, DogOptions, Keypoint};
use super::extract::extract_patch;
use super::image::GrayImage;
use super::psift::{detect_psift, PsiftOptions};
use super::subjects::SubjectSpec;
use super::timing::{Stage, Timings};
use crate::colmap::dense::{read_depth_map, read_fused_ply, read_fused_vis, DepthMap};
use crate::colmap::{read_model, Camera, Pose, Reconstruction};
use crate::error::{Error, Result};
use crate::format::{CameraRow, PATCH_BYTES};
use crate::writer::{PatchInput, PointInput, SubjectInput};

/// Options of the per-subject pipeline; every threshold has the paper's default.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct PipelineOptions {
    /// Keep dense points whose frontal projection is within this many pixels of a keypoint (5).
    pub anchor_threshold_px: f64,
    /// Drop points seen in fewer views (2).
    pub min_views: usize,
    /// A subject with fewer dense points is recorded as failed (100).
    pub min_dense_points: usize,
    /// The built-in detector's options.
    pub dog: DogOptions,
    /// Use PSIFT's detector with its adaptive threshold instead of `dog` (`None`: `dog`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub psift: Option<PsiftOptions>,
    /// Relative depth tolerance of the depth-map visibility test (0.01).
    pub depth_tolerance: f32,
}

impl Default for PipelineOptions {
    fn default() -> Self {
        PipelineOptions {
            anchor_threshold_px: 5.0,
            min_views: 2,
            min_dense_points: 100,
            dog: DogOptions::default(),
            psift: None,
            depth_tolerance: 0.01,
        }
    }
}

/// Where the inputs of one workspace are.
#[derive(Clone, Debug)]
pub struct Layout {
    /// Sparse model directory (binary or text).
    pub model: PathBuf,
    /// Image directory.
    pub images: PathBuf,
    /// The fused dense cloud.
    pub ply: PathBuf,
    /// Its visibility file, when present.
    pub vis: Option<PathBuf>,
    /// Depth maps directory, when present.
    pub depth_maps: Option<PathBuf>,
}

/// Finds the inputs of a COLMAP workspace: the dense workspace (`dense/sparse`, `dense/images`,
/// `dense/fused.ply`) when present — its image order is the one `.vis` indexes — else
/// `sparse/0` (or `sparse`) and `images`. Returns the reason when something is missing.
pub fn locate(workspace: &Path) -> std::result::Result<Layout, String> {
    let dense = workspace.join("dense");
    let (model, images) = if dense.join("sparse").is_dir() && dense.join("images").is_dir() {
        (dense.join("sparse"), dense.join("images"))
    } else if workspace.join("sparse").join("0").is_dir() {
        (workspace.join("sparse").join("0"), workspace.join("images"))
    } else if workspace.join("sparse").is_dir() {
        (workspace.join("sparse"), workspace.join("images"))
    } else {
        return Err(format!("no sparse model under {}", workspace.display()));
    };
    let ply = [dense.join("fused.ply"), workspace.join("fused.ply")]
        .into_iter()
        .find(|p| p.is_file())
        .ok_or_else(|| {
            format!(
                "no dense reconstruction (dense/fused.ply) under {}",
                workspace.display()
            )
        })?;
    let vis = Some(PathBuf::from(format!("{}.vis", ply.display()))).filter(|p| p.is_file());
    let depth_maps = Some(dense.join("stereo").join("depth_maps")).filter(|p| p.is_dir());
    Ok(Layout {
        model,
        images,
        ply,
        vis,
        depth_maps,
    })
}

/// What became of a subject.
#[derive(Clone, Debug)]
pub enum SubjectOutcome {
    /// Patches extracted.
    Ok(Box<SubjectInput>),
    /// Recorded as a failed subject with this reason.
    Failed(String),
}

/// Runs the pipeline on one subject. Input problems (missing or malformed files, too few
/// points) become a failed subject with the reason; other I/O errors (a read that failed, not
/// a file that is wrong) and invalid options are errors, so the build stops and nothing about
/// the subject is recorded or cached.
pub fn build_subject(
    spec: &SubjectSpec,
    options: &PipelineOptions,
    timings: &Timings,
) -> Result<SubjectOutcome> {
    match run(spec, options, timings) {
        Ok(subject) => Ok(SubjectOutcome::Ok(Box::new(subject))),
        Err(Failure::Subject(reason)) => Ok(SubjectOutcome::Failed(reason)),
        Err(Failure::Fatal(e)) => Err(e),
    }
}

enum Failure {
    Subject(String),
    Fatal(Error),
}

impl From<Error> for Failure {
    fn from(e: Error) -> Self {
        match e {
            // A defect of the subject's own files (missing, truncated, malformed) makes the
            // subject fail, with the error (file, record, rule) as the reason.
            Error::Parse { .. } | Error::InvalidInput { .. } => Failure::Subject(e.to_string()),
            Error::Io { ref source, .. } if is_input_defect(source) => {
                Failure::Subject(e.to_string())
            }
            // Any other I/O error (EIO, a full disk, permissions, an interrupted network file
            // system) says nothing about the subject: it fails the build and is never recorded
            // or cached as a failed subject, so a re-run retries it.
            other => Failure::Fatal(other),
        }
    }
}

/// I/O errors that mean the input file itself is missing or malformed, not that reading it
/// failed for a passing reason.
pub(crate) fn is_input_defect(e: &std::io::Error) -> bool {
    use std::io::ErrorKind::*;
    matches!(
        e.kind(),
        NotFound | InvalidData | UnexpectedEof | IsADirectory | NotADirectory
    )
}

fn fail<T>(reason: impl Into<String>) -> std::result::Result<T, Failure> {
    Err(Failure::Subject(reason.into()))
}

/// One extracted patch: dense point index, where it was cut, its pixels.
type Cut = (usize, PatchInput, Box<[u8; PATCH_BYTES]>);

/// A dense point with what the pipeline needs.
struct Dense {
    xyz: [f64; 3],
    normal: Option<[f32; 3]>,
    rgb: [u8; 3],
}

fn run(
    spec: &SubjectSpec,
    options: &PipelineOptions,
    timings: &Timings,
) -> std::result::Result<SubjectInput, Failure> {
    let layout = locate(&spec.workspace).map_err(Failure::Subject)?;
    let rec = timings.time(Stage::Read, || read_model(&layout.model))?;
    let ply = timings.time(Stage::Read, || read_fused_ply(&layout.ply))?;
    if ply.len() < options.min_dense_points {
        return fail(format!(
            "too small: {} dense points in {} (minimum {})",
            ply.len(),
            layout.ply.display(),
            options.min_dense_points
        ));
    }
    let dense: Vec<Dense> = ply
        .iter()
        .map(|p| Dense {
            xyz: p.xyz,
            normal: p.normal.map(|n| n.map(|v| v as f32)),
            rgb: p.rgb.unwrap_or([0, 0, 0]),
        })
        .collect();
    let vis = match &layout.vis {
        Some(path) => Some(timings.time(Stage::Read, || read_fused_vis(path, dense.len()))?),
        None => None,
    };
    let views = Views::new(&rec, &layout, vis, options, timings)?;
    let frontal = choose_frontal(&rec, spec, &dense)?;

    // Keypoints on the frontal image.
    let frontal_image = views.load_image(frontal, timings)?;
    let keypoints: Vec<Keypoint> = match &spec.keypoints {
        Some(path) => read_keypoints_file(path)?,
        None => match &options.psift {
            Some(p) => {
                timings
                    .time(Stage::Detect, || detect_psift(&frontal_image, p))?
                    .keypoints
            }
            None => timings.time(Stage::Detect, || detect_dog(&frontal_image, &options.dog)),
        },
    };
    drop(frontal_image);
    if keypoints.is_empty() {
        let name = rec.images.get(&frontal).map_or("?", |im| im.name.as_str());
        return fail(format!("no keypoints on the frontal image {name}"));
    }
    let grid = KeypointGrid::new(&keypoints, options.anchor_threshold_px as f32);

    // Keypoint-anchored points: frontal projection within the threshold of a keypoint, and the
    // point visible in the frontal view (a point behind the face can project near a keypoint).
    let anchored: Vec<(usize, f32)> = timings.time(Stage::Project, || {
        (0..dense.len())
            .into_par_iter()
            .filter_map(|i| {
                if !views.visible(i, frontal, &dense[i]) {
                    return None;
                }
                let [x, y] = views.project(frontal, dense[i].xyz)?;
                grid.nearest_within(x as f32, y as f32, options.anchor_threshold_px as f32)
                    .map(|(_, d)| (i, d))
            })
            .collect()
    });
    if anchored.is_empty() {
        return fail("no dense point projects within the anchor threshold of a frontal keypoint");
    }

    // Patches: one pass per image (decoded, used, dropped), images in parallel.
    let per_image: Vec<Vec<Cut>> = rec
        .image_order
        .par_iter()
        .map(|&image_id| -> std::result::Result<_, Failure> {
            let wanted: Vec<(usize, [f64; 2])> = timings.time(Stage::Project, || {
                anchored
                    .iter()
                    .filter(|(i, _)| views.visible(*i, image_id, &dense[*i]))
                    .filter_map(|&(i, _)| views.project(image_id, dense[i].xyz).map(|xy| (i, xy)))
                    .collect()
            });
            if wanted.is_empty() {
                return Ok(Vec::new());
            }
            let img = views.load_image(image_id, timings)?;
            Ok(timings.time(Stage::Extract, || {
                let mut out = Vec::with_capacity(wanted.len());
                for (i, [x, y]) in wanted {
                    let mut patch = Box::new([0u8; PATCH_BYTES]);
                    if extract_patch(&img, x, y, &mut patch) {
                        let meta = PatchInput {
                            point_id: i as u64,
                            image_id,
                            x: x as f32,
                            y: y as f32,
                        };
                        out.push((i, meta, patch));
                    }
                }
                out
            }))
        })
        .collect::<std::result::Result<_, _>>()?;

    // Points seen in enough distinct views.
    let mut views_of = vec![0usize; dense.len()];
    for list in &per_image {
        for (i, _, _) in list {
            views_of[*i] += 1;
        }
    }
    let mut subject = SubjectInput {
        id: spec.id.clone(),
        split: Some(spec.split),
        cameras: camera_rows(&rec, &spec.id)?,
        ..Default::default()
    };
    for &(i, dist) in &anchored {
        if views_of[i] >= options.min_views {
            let d = &dense[i];
            subject.points.push(PointInput {
                point_id: i as u64,
                xyz: d.xyz,
                normal: d.normal.unwrap_or([0.0; 3]),
                rgb: d.rgb,
                anchor_dist_px: dist,
            });
        }
    }
    if subject.points.is_empty() {
        return fail(format!(
            "no anchored point is seen in {} or more views",
            options.min_views
        ));
    }
    for (i, meta, patch) in per_image.into_iter().flatten() {
        if views_of[i] >= options.min_views {
            subject.patches.push(meta);
            subject.pixels.extend_from_slice(&patch[..]);
        }
    }
    Ok(subject)
}

/// The camera rows of a subject: every registered image with its composed pose.
fn camera_rows(rec: &Reconstruction, subject: &str) -> Result<Vec<CameraRow>> {
    rec.images
        .values()
        .map(|im| {
            let cam = rec.cameras.get(&im.camera_id).ok_or_else(|| {
                Error::input(
                    format!("image {}", im.image_id),
                    im.camera_id,
                    "camera not in the model",
                )
            })?;
            let pose = rec.cam_from_world(im.image_id)?;
            Ok(CameraRow {
                subject: subject.to_string(),
                image_id: im.image_id,
                name: im.name.clone(),
                model_id: cam.model.id(),
                model_name: cam.model.name().to_string(),
                width: cam.width,
                height: cam.height,
                params: cam.params.clone(),
                qvec: pose.qvec,
                tvec: pose.tvec,
            })
        })
        .collect()
}

/// The frontal view: named in the subject list, else the camera whose viewing direction is
/// closest to the opposite of the mean point normal (it looks at the face straight on).
fn choose_frontal(
    rec: &Reconstruction,
    spec: &SubjectSpec,
    dense: &[Dense],
) -> std::result::Result<u32, Failure> {
    if let Some(name) = &spec.frontal {
        return rec
            .images
            .values()
            .find(|im| &im.name == name)
            .map(|im| im.image_id)
            .ok_or_else(|| {
                Failure::Subject(format!("frontal image {name:?} is not in the sparse model"))
            });
    }
    match frontal_by_normals(rec, dense.iter().filter_map(|d| d.normal).map(|n| n.map(f64::from)))? {
        Some(id) => Ok(id),
        None => fail("no frontal image given, and the dense points have no normals (or the model no images) to choose one"),
    }
}

/// The image whose viewing direction is closest to the opposite of the mean of `normals` (the
/// camera that looks at the surface straight on); ties go to the lowest image id. `None` when
/// the normals cancel out or there are no images.
pub fn frontal_by_normals(
    rec: &Reconstruction,
    normals: impl Iterator<Item = [f64; 3]>,
) -> Result<Option<u32>> {
    let mut mean = [0f64; 3];
    for n in normals {
        for k in 0..3 {
            mean[k] += n[k];
        }
    }
    let norm = (mean[0] * mean[0] + mean[1] * mean[1] + mean[2] * mean[2]).sqrt();
    if norm.is_nan() || norm <= 0.0 {
        return Ok(None);
    }
    let mut best: Option<(f64, u32)> = None;
    for im in rec.images.values() {
        let r = rec.cam_from_world(im.image_id)?.rotation_matrix();
        // Viewing direction in world coordinates = Rᵀ · (0, 0, 1) = third row of R.
        let dir = [r[(2, 0)], r[(2, 1)], r[(2, 2)]];
        let score = -(dir[0] * mean[0] + dir[1] * mean[1] + dir[2] * mean[2]) / norm;
        if best.is_none_or(|(s, _)| score > s) {
            best = Some((score, im.image_id));
        }
    }
    Ok(best.map(|(_, id)| id))
}

/// Per-image projection and visibility.
struct Views<'a> {
    rec: &'a Reconstruction,
    layout: &'a Layout,
    /// Per dense point, the image ids that see it (from `.vis`), sorted.
    vis: Option<Vec<Vec<u32>>>,
    /// Depth maps by image id, when the workspace has them and there is no `.vis`.
    depth: BTreeMap<u32, DepthMap>,
    depth_tolerance: f32,
    /// Camera-from-world pose (rig × frame composed) and camera of every image.
    cameras: BTreeMap<u32, (Pose, &'a Camera)>,
}

impl<'a> Views<'a> {
    fn new(
        rec: &'a Reconstruction,
        layout: &'a Layout,
        vis: Option<Vec<Vec<u32>>>,
        options: &PipelineOptions,
        timings: &Timings,
    ) -> std::result::Result<Self, Failure> {
        let vis = match vis {
            Some(lists) => Some(vis_to_image_ids(lists, &rec.image_order, &layout.ply)?),
            None => None,
        };
        let mut depth = BTreeMap::new();
        if vis.is_none() {
            if let Some(dir) = &layout.depth_maps {
                for im in rec.images.values() {
                    let Some(path) = image_file(dir, &format!("{}.geometric.bin", im.name)) else {
                        continue; // load_image fails the subject on such a name
                    };
                    if path.is_file() {
                        depth.insert(
                            im.image_id,
                            timings.time(Stage::Read, || read_depth_map(&path))?,
                        );
                    }
                }
            }
        }
        let mut cameras = BTreeMap::new();
        for im in rec.images.values() {
            let cam = rec.cameras.get(&im.camera_id).ok_or_else(|| {
                Failure::Subject(format!(
                    "image {} names camera {}, not in the model",
                    im.image_id, im.camera_id
                ))
            })?;
            cameras.insert(im.image_id, (rec.cam_from_world(im.image_id)?, cam));
        }
        Ok(Views {
            rec,
            layout,
            vis,
            depth,
            depth_tolerance: options.depth_tolerance,
            cameras,
        })
    }

    /// Pixel position of a world point in an image, if it is in front of the camera and inside
    /// the image.
    fn project(&self, image_id: u32, xyz: [f64; 3]) -> Option<[f64; 2]> {
        let (pose, cam) = self.cameras.get(&image_id)?;
        let xy = cam.project(pose.apply(xyz))?;
        let inside =
            xy[0] >= 0.0 && xy[1] >= 0.0 && xy[0] < cam.width as f64 && xy[1] < cam.height as f64;
        inside.then_some(xy)
    }

    /// Does `image_id` see dense point `i`? The `.vis` file when present, else the image's
    /// depth map, else in front of the camera and facing it.
    fn visible(&self, i: usize, image_id: u32, point: &Dense) -> bool {
        if let Some(vis) = &self.vis {
            return vis
                .get(i)
                .is_some_and(|ids| ids.binary_search(&image_id).is_ok());
        }
        let Some((pose, cam)) = self.cameras.get(&image_id) else {
            return false;
        };
        let cam_point = pose.apply(point.xyz);
        if cam_point[2] <= 0.0 {
            return false;
        }
        if let Some(map) = self.depth.get(&image_id) {
            let Some([x, y]) = self.project(image_id, point.xyz) else {
                return false;
            };
            // Depth maps may be smaller than the image: scale the pixel position.
            let col = (x / cam.width as f64 * map.width as f64) as usize;
            let row = (y / cam.height as f64 * map.height as f64) as usize;
            return map.get(row, col, 0).is_some_and(|d| {
                d > 0.0 && ((cam_point[2] as f32 - d).abs() <= self.depth_tolerance * d)
            });
        }
        match point.normal {
            Some(n) => {
                let c = pose.center();
                let to_cam = [
                    c[0] - point.xyz[0],
                    c[1] - point.xyz[1],
                    c[2] - point.xyz[2],
                ];
                f64::from(n[0]) * to_cam[0]
                    + f64::from(n[1]) * to_cam[1]
                    + f64::from(n[2]) * to_cam[2]
                    > 0.0
            }
            None => true,
        }
    }

    /// Decodes an image and checks its size against its camera.
    fn load_image(
        &self,
        image_id: u32,
        timings: &Timings,
    ) -> std::result::Result<GrayImage, Failure> {
        let (Some(im), Some((_, cam))) =
            (self.rec.images.get(&image_id), self.cameras.get(&image_id))
        else {
            return fail(format!("image {image_id} is not in the model"));
        };
        let Some(path) = image_file(&self.layout.images, &im.name) else {
            return fail(format!(
                "image {image_id} is named {:?}: an image name must be a relative path inside \
                 the image directory (no root, no `..`)",
                im.name
            ));
        };
        if !path.is_file() {
            return fail(format!("image file {} is missing", path.display()));
        }
        let img = timings.time(Stage::Decode, || GrayImage::load(&path))?;
        if u64::from(img.width) != cam.width || u64::from(img.height) != cam.height {
            return fail(format!(
                "image {} is {}x{}, its camera {} says {}x{}",
                path.display(),
                img.width,
                img.height,
                im.camera_id,
                cam.width,
                cam.height
            ));
        }
        Ok(img)
    }
}

/// `dir/name` for an image name read from the sparse model, or `None` when the name could leave
/// `dir`: it must be a non-empty relative path of plain components (COLMAP names images by
/// their path under the image directory, e.g. `cam_00.png` or `left/0001.jpg`).
pub(crate) fn image_file(dir: &Path, name: &str) -> Option<PathBuf> {
    use std::path::Component;
    let relative = Path::new(name);
    let plain = relative
        .components()
        .all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
    (plain
        && relative
            .components()
            .any(|c| matches!(c, Component::Normal(_))))
    .then(|| dir.join(relative))
}

/// Turns `.vis` image indices (positions in the model's image record order) into sorted image
/// ids, rejecting indices past the end.
fn vis_to_image_ids(
    lists: Vec<Vec<u32>>,
    order: &[u32],
    ply: &Path,
) -> std::result::Result<Vec<Vec<u32>>, Failure> {
    let mut out = Vec::with_capacity(lists.len());
    for (p, list) in lists.into_iter().enumerate() {
        let mut ids = Vec::with_capacity(list.len());
        for idx in list {
            let id = order.get(idx as usize).ok_or_else(|| {
                Failure::Subject(format!(
                    "{}.vis: point {p}: image index {idx}, but the model has {} images",
                    ply.display(),
                    order.len()
                ))
            })?;
            ids.push(*id);
        }
        ids.sort_unstable();
        out.push(ids);
    }
    Ok(out)
}
