//! Reading a sparse model from a directory (binary or text, detected), and the checks both
//! readers share: per-record rules (finite numbers, parameter counts) and the cross-file rules
//! (an image names a known camera, a track names a known image and an existing 2D point that
//! points back at it, a 2D point names a known 3D point, rigs and frames are consistent).

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};

use super::rigs::SENSOR_CAMERA;
use super::{Camera, Pose, Reconstruction, SensorId};
use crate::error::{Error, Result};

/// The files of one sparse model, held in memory (for fuzzing, tests and callers that have
/// the bytes already). `rigs` and `frames` are `None` for models written before COLMAP 3.12;
/// both or neither must be given.
#[derive(Clone, Copy, Debug, Default)]
pub struct ModelBytes<'a> {
    /// `cameras.bin` / `cameras.txt`.
    pub cameras: &'a [u8],
    /// `images.bin` / `images.txt`.
    pub images: &'a [u8],
    /// `points3D.bin` / `points3D.txt`.
    pub points3d: &'a [u8],
    /// `rigs.bin` / `rigs.txt`, if present.
    pub rigs: Option<&'a [u8]>,
    /// `frames.bin` / `frames.txt`, if present.
    pub frames: Option<&'a [u8]>,
}

/// The file names errors carry (full paths when read from a directory).
#[derive(Clone, Debug)]
pub(crate) struct ModelNames {
    pub cameras: PathBuf,
    pub images: PathBuf,
    pub points3d: PathBuf,
    pub rigs: PathBuf,
    pub frames: PathBuf,
}

impl ModelNames {
    /// `dir/<stem>.<ext>` for the five files.
    pub fn new(dir: &Path, ext: &str) -> Self {
        ModelNames {
            cameras: dir.join(format!("cameras.{ext}")),
            images: dir.join(format!("images.{ext}")),
            points3d: dir.join(format!("points3D.{ext}")),
            rigs: dir.join(format!("rigs.{ext}")),
            frames: dir.join(format!("frames.{ext}")),
        }
    }
}

/// The bare file name of `path`, for messages that mention another file.
pub(crate) fn short(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string())
}

/// Reads the five model files of `names` from disk (`rigs`/`frames` only where present) and
/// hands their bytes to `parse`.
pub(crate) fn read_files(
    names: &ModelNames,
    parse: impl FnOnce(&ModelNames, &ModelBytes<'_>) -> Result<Reconstruction>,
) -> Result<Reconstruction> {
    let read = |p: &Path| std::fs::read(p).map_err(|e| Error::io(p, e));
    let optional = |p: &Path| -> Result<Option<Vec<u8>>> {
        match std::fs::read(p) {
            Ok(b) => Ok(Some(b)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(Error::io(p, e)),
        }
    };
    let cameras = read(&names.cameras)?;
    let images = read(&names.images)?;
    let points3d = read(&names.points3d)?;
    let rigs = optional(&names.rigs)?;
    let frames = optional(&names.frames)?;
    let files = ModelBytes {
        cameras: &cameras,
        images: &images,
        points3d: &points3d,
        rigs: rigs.as_deref(),
        frames: frames.as_deref(),
    };
    parse(names, &files)
}

/// Reads a lone cameras file (`cameras.txt` or `cameras.bin`, by extension) with the same checks
/// as [`read_model`]: the intrinsics of a workspace that has no sparse model yet.
pub fn read_cameras(path: impl AsRef<Path>) -> Result<BTreeMap<u32, Camera>> {
    let path = path.as_ref();
    let binary = path.extension().is_some_and(|e| e == "bin");
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut names = ModelNames::new(dir, if binary { "bin" } else { "txt" });
    names.cameras = path.to_path_buf();
    let cameras = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    // No images and no points: a text file with no records, a binary one with a zero count.
    let empty: &[u8] = if binary { &[0u8; 8] } else { b"" };
    let files = ModelBytes {
        cameras: &cameras,
        images: empty,
        points3d: empty,
        rigs: None,
        frames: None,
    };
    let rec = if binary {
        super::read_binary::parse_binary(&names, &files)?
    } else {
        super::read_text::parse_text(&names, &files)?
    };
    Ok(rec.cameras)
}

/// Reads the sparse model in `dir`: binary (`cameras.bin`, `images.bin`, `points3D.bin`, plus
/// `rigs.bin`/`frames.bin` where present) when all three binary files exist, otherwise text
/// (`*.txt`). Binary is preferred when both are there, as COLMAP does.
pub fn read_model(dir: impl AsRef<Path>) -> Result<Reconstruction> {
    let dir = dir.as_ref();
    let complete = |ext: &str| {
        let n = ModelNames::new(dir, ext);
        [n.cameras, n.images, n.points3d]
            .iter()
            .all(|p| p.is_file())
    };
    if complete("bin") {
        super::read_binary::read_binary(dir)
    } else if complete("txt") {
        super::read_text::read_text(dir)
    } else if !dir.is_dir() {
        Err(Error::io(
            dir,
            std::io::Error::new(std::io::ErrorKind::NotFound, "model directory not found"),
        ))
    } else {
        let missing: Vec<String> = ["bin", "txt"]
            .iter()
            .flat_map(|ext| {
                let n = ModelNames::new(dir, ext);
                [n.cameras, n.images, n.points3d]
                    .into_iter()
                    .filter(|p| !p.is_file())
                    .map(|p| short(&p))
                    .collect::<Vec<_>>()
            })
            .collect();
        Err(Error::parse(
            dir,
            "sparse model",
            format_args!(
                "no complete COLMAP model (cameras, images, points3D as .bin or .txt): missing {}",
                missing.join(", ")
            ),
        ))
    }
}

/// Per-camera rules: a parameter count that matches the model, finite parameters.
pub(crate) fn check_camera(c: &Camera) -> std::result::Result<(), String> {
    let expected = c.model.num_params();
    if c.params.len() != expected {
        return Err(format!(
            "camera model {} takes {expected} parameters, found {}",
            c.model.name(),
            c.params.len()
        ));
    }
    if let Some((i, p)) = c.params.iter().enumerate().find(|(_, p)| !p.is_finite()) {
        return Err(format!("parameter {i} is {p}, not a finite number"));
    }
    Ok(())
}

/// Pose rules: finite quaternion of usable (non-zero) norm and finite translation.
pub(crate) fn check_pose(p: &Pose, what: &str) -> std::result::Result<(), String> {
    if let Some(v) = p.qvec.iter().chain(&p.tvec).find(|v| !v.is_finite()) {
        return Err(format!("{what} has a non-finite value {v}"));
    }
    let norm = p.qvec.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !(norm > 1e-6 && norm.is_finite()) {
        return Err(format!(
            "{what} quaternion {:?} has norm {norm}, not a rotation",
            p.qvec
        ));
    }
    Ok(())
}

/// A finite-coordinates rule for points.
pub(crate) fn check_finite(values: &[f64], what: &str) -> std::result::Result<(), String> {
    match values.iter().find(|v| !v.is_finite()) {
        Some(v) => Err(format!("{what} {values:?} has a non-finite value {v}")),
        None => Ok(()),
    }
}

/// The cross-file rules. Per-record rules and duplicate ids were checked while parsing.
pub(crate) fn validate(rec: &Reconstruction, names: &ModelNames) -> Result<()> {
    let cameras_file = short(&names.cameras);
    let images_file = short(&names.images);
    let points_file = short(&names.points3d);

    for im in rec.images.values() {
        if !rec.cameras.contains_key(&im.camera_id) {
            return Err(Error::parse(
                &names.images,
                format_args!("image {}", im.image_id),
                format_args!("camera_id {} not in {cameras_file}", im.camera_id),
            ));
        }
    }

    // Every track element names an existing 2D point that names this 3D point back, at most
    // once over all tracks.
    let mut observed: HashMap<(u32, u32), u64> = HashMap::new();
    for p in rec.points3d.values() {
        let record = format_args!("point3D {}", p.point3d_id).to_string();
        for (k, t) in p.track.iter().enumerate() {
            let Some(im) = rec.images.get(&t.image_id) else {
                return Err(Error::parse(
                    &names.points3d,
                    &record,
                    format_args!(
                        "track element {k}: image_id {} not in {images_file}",
                        t.image_id
                    ),
                ));
            };
            let Some(p2) = im.points2d.get(t.point2d_idx as usize) else {
                return Err(Error::parse(
                    &names.points3d,
                    &record,
                    format_args!(
                        "track element {k}: point2D_idx {} out of range: image {} has {} points2D",
                        t.point2d_idx,
                        t.image_id,
                        im.points2d.len()
                    ),
                ));
            };
            if p2.point3d_id != Some(p.point3d_id) {
                let named = p2
                    .point3d_id
                    .map_or("no 3D point".to_string(), |v| format!("point3D {v}"));
                return Err(Error::parse(
                    &names.points3d,
                    &record,
                    format_args!(
                        "track element {k}: image {} point2D {} names {named} in {images_file}, \
                         not this point",
                        t.image_id, t.point2d_idx
                    ),
                ));
            }
            if observed
                .insert((t.image_id, t.point2d_idx), p.point3d_id)
                .is_some()
            {
                return Err(Error::parse(
                    &names.points3d,
                    &record,
                    format_args!(
                        "track element {k}: image {} point2D {} is listed twice",
                        t.image_id, t.point2d_idx
                    ),
                ));
            }
        }
    }
    for im in rec.images.values() {
        for (j, p2) in im.points2d.iter().enumerate() {
            let Some(id) = p2.point3d_id else { continue };
            if !rec.points3d.contains_key(&id) {
                return Err(Error::parse(
                    &names.images,
                    format_args!("image {}", im.image_id),
                    format_args!("point2D {j}: point3D_id {id} not in {points_file}"),
                ));
            }
            let listed = u32::try_from(j)
                .ok()
                .is_some_and(|j| observed.contains_key(&(im.image_id, j)));
            if !listed {
                return Err(Error::parse(
                    &names.images,
                    format_args!("image {}", im.image_id),
                    format_args!(
                        "point2D {j}: names point3D {id}, whose track in {points_file} does not \
                         list this observation"
                    ),
                ));
            }
        }
    }
    validate_rigs(rec, names)
}

/// Rig and frame rules: both files or neither; frames name known rigs and sensors of their
/// rig; rigs name known cameras; every image is in exactly one frame under its own camera,
/// with a known sensor_from_rig pose.
fn validate_rigs(rec: &Reconstruction, names: &ModelNames) -> Result<()> {
    let rigs_file = short(&names.rigs);
    let frames_file = short(&names.frames);
    let cameras_file = short(&names.cameras);
    for rig in rec.rigs.values() {
        let mut seen = HashSet::new();
        for s in rig
            .ref_sensor
            .iter()
            .chain(rig.sensors.iter().map(|(s, _)| s))
        {
            if !seen.insert(*s) {
                return Err(Error::parse(
                    &names.rigs,
                    format_args!("rig {}", rig.rig_id),
                    format_args!("sensor {} listed twice", sensor_label(s)),
                ));
            }
            if s.sensor_type == SENSOR_CAMERA && !rec.cameras.contains_key(&s.id) {
                return Err(Error::parse(
                    &names.rigs,
                    format_args!("rig {}", rig.rig_id),
                    format_args!("sensor CAMERA {} not in {cameras_file}", s.id),
                ));
            }
        }
    }
    // As in COLMAP, a model with neither rigs nor frames is a legacy model whose images carry
    // their own poses; any other model must place every image in a frame.
    if rec.rigs.is_empty() && rec.frames.is_empty() {
        return Ok(());
    }
    let mut image_frame: HashMap<u32, u32> = HashMap::new();
    for f in rec.frames.values() {
        let record = format!("frame {}", f.frame_id);
        let Some(rig) = rec.rigs.get(&f.rig_id) else {
            return Err(Error::parse(
                &names.frames,
                &record,
                format_args!("rig_id {} not in {rigs_file}", f.rig_id),
            ));
        };
        for (sensor, data_id) in &f.data {
            if !rig.has_sensor(*sensor) {
                return Err(Error::parse(
                    &names.frames,
                    &record,
                    format_args!(
                        "data {data_id} comes from sensor {} which is not in rig {}",
                        sensor_label(sensor),
                        f.rig_id
                    ),
                ));
            }
            if sensor.sensor_type != SENSOR_CAMERA {
                continue;
            }
            let Ok(image_id) = u32::try_from(*data_id) else {
                return Err(Error::parse(
                    &names.frames,
                    &record,
                    format_args!("image data id {data_id} exceeds the u32 image id range"),
                ));
            };
            if let Some(other) = image_frame.insert(image_id, f.frame_id) {
                return Err(Error::parse(
                    &names.frames,
                    &record,
                    format_args!("image {image_id} is already in frame {other}"),
                ));
            }
            if let Some(im) = rec.images.get(&image_id) {
                if im.camera_id != sensor.id {
                    return Err(Error::parse(
                        &names.frames,
                        &record,
                        format_args!(
                            "image {image_id} is listed under CAMERA {}, but its camera_id is {}",
                            sensor.id, im.camera_id
                        ),
                    ));
                }
                if rig.sensor_from_rig(*sensor).is_none() {
                    return Err(Error::parse(
                        &names.rigs,
                        format_args!("rig {}", rig.rig_id),
                        format_args!(
                            "sensor CAMERA {} has no sensor_from_rig pose, but frame {} holds \
                             image {image_id} from it",
                            sensor.id, f.frame_id
                        ),
                    ));
                }
            }
        }
    }
    for im in rec.images.values() {
        if !image_frame.contains_key(&im.image_id) {
            return Err(Error::parse(
                &names.images,
                format_args!("image {}", im.image_id),
                format_args!("not in any frame of {frames_file}"),
            ));
        }
    }
    Ok(())
}

/// `CAMERA 3`, `IMU 1`, `type 7 id 2`.
pub(crate) fn sensor_label(s: &SensorId) -> String {
    match super::rigs::sensor_type_name(s.sensor_type) {
        Some(name) => format!("{name} {}", s.id),
        None => format!("type {} id {}", s.sensor_type, s.id),
    }
}

/// Fails unless rigs and frames are both present or both absent.
pub(crate) fn check_rig_files(names: &ModelNames, files: &ModelBytes<'_>) -> Result<()> {
    match (files.rigs.is_some(), files.frames.is_some()) {
        (true, false) => Err(Error::parse(
            &names.frames,
            "file",
            format_args!(
                "missing, but {} exists (COLMAP writes both)",
                short(&names.rigs)
            ),
        )),
        (false, true) => Err(Error::parse(
            &names.rigs,
            "file",
            format_args!(
                "missing, but {} exists (COLMAP writes both)",
                short(&names.frames)
            ),
        )),
        _ => Ok(()),
    }
}
