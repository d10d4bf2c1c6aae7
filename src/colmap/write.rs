//! Writers for COLMAP sparse models (binary and text) and the dense point cloud
//! (`fused.ply` + `fused.ply.vis`), used by the synthetic generator and by round-trip tests.

use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::Path;

use super::rigs::sensor_type_name;
use super::{Camera, Image, Point3D, Pose, Reconstruction, SensorId};
use crate::error::{Error, Result};

fn create(path: &Path) -> Result<BufWriter<File>> {
    if let Some(parent) = path.parent() {
        fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    }
    File::create(path)
        .map(|f| BufWriter::with_capacity(1 << 20, f))
        .map_err(|e| Error::io(path, e))
}

fn finish(mut w: BufWriter<File>, path: &Path) -> Result<()> {
    w.flush().map_err(|e| Error::io(path, e))
}

/// Writes `cameras.bin`, `images.bin` and `points3D.bin` into `dir` (images in
/// `rec.image_order`, then any image not listed there, by id), plus `rigs.bin` and
/// `frames.bin` when the reconstruction has rigs or frames (a stale pair left in `dir` by an
/// earlier model is removed otherwise, so the directory always holds one consistent model).
pub fn write_binary(dir: &Path, rec: &Reconstruction) -> Result<()> {
    let path = dir.join("cameras.bin");
    let mut w = create(&path)?;
    let io = |e| Error::io(&path, e);
    w.write_all(&(rec.cameras.len() as u64).to_le_bytes())
        .map_err(io)?;
    for c in rec.cameras.values() {
        w.write_all(&c.camera_id.to_le_bytes()).map_err(io)?;
        w.write_all(&c.model.id().to_le_bytes()).map_err(io)?;
        w.write_all(&c.width.to_le_bytes()).map_err(io)?;
        w.write_all(&c.height.to_le_bytes()).map_err(io)?;
        for p in &c.params {
            w.write_all(&p.to_le_bytes()).map_err(io)?;
        }
    }
    finish(w, &path)?;

    let path = dir.join("images.bin");
    let mut w = create(&path)?;
    let io = |e| Error::io(&path, e);
    let images = ordered_images(rec);
    w.write_all(&(images.len() as u64).to_le_bytes())
        .map_err(io)?;
    for im in images {
        w.write_all(&im.image_id.to_le_bytes()).map_err(io)?;
        for v in im.cam_from_world.qvec.iter().chain(&im.cam_from_world.tvec) {
            w.write_all(&v.to_le_bytes()).map_err(io)?;
        }
        w.write_all(&im.camera_id.to_le_bytes()).map_err(io)?;
        w.write_all(im.name.as_bytes()).map_err(io)?;
        w.write_all(&[0]).map_err(io)?;
        w.write_all(&(im.points2d.len() as u64).to_le_bytes())
            .map_err(io)?;
        for p in &im.points2d {
            w.write_all(&p.xy[0].to_le_bytes()).map_err(io)?;
            w.write_all(&p.xy[1].to_le_bytes()).map_err(io)?;
            w.write_all(&p.point3d_id.unwrap_or(u64::MAX).to_le_bytes())
                .map_err(io)?;
        }
    }
    finish(w, &path)?;

    let path = dir.join("points3D.bin");
    let mut w = create(&path)?;
    let io = |e| Error::io(&path, e);
    w.write_all(&(rec.points3d.len() as u64).to_le_bytes())
        .map_err(io)?;
    for p in rec.points3d.values() {
        w.write_all(&p.point3d_id.to_le_bytes()).map_err(io)?;
        for v in p.xyz {
            w.write_all(&v.to_le_bytes()).map_err(io)?;
        }
        w.write_all(&p.rgb).map_err(io)?;
        w.write_all(&p.error.to_le_bytes()).map_err(io)?;
        w.write_all(&(p.track.len() as u64).to_le_bytes())
            .map_err(io)?;
        for t in &p.track {
            w.write_all(&t.image_id.to_le_bytes()).map_err(io)?;
            w.write_all(&t.point2d_idx.to_le_bytes()).map_err(io)?;
        }
    }
    finish(w, &path)?;
    write_rigs_binary(dir, rec)
}

fn remove_stale(path: &Path) -> Result<()> {
    match fs::remove_file(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(Error::io(path, e)),
        _ => Ok(()),
    }
}

fn pose_bytes(p: &Pose) -> impl Iterator<Item = [u8; 8]> + '_ {
    p.qvec.iter().chain(&p.tvec).map(|v| v.to_le_bytes())
}

fn sensor_bytes(s: &SensorId) -> [u8; 8] {
    let mut out = [0u8; 8];
    out[..4].copy_from_slice(&s.sensor_type.to_le_bytes());
    out[4..].copy_from_slice(&s.id.to_le_bytes());
    out
}

/// `rigs.bin` and `frames.bin` (COLMAP ≥ 3.12 layout).
fn write_rigs_binary(dir: &Path, rec: &Reconstruction) -> Result<()> {
    let (rigs_path, frames_path) = (dir.join("rigs.bin"), dir.join("frames.bin"));
    if rec.rigs.is_empty() && rec.frames.is_empty() {
        remove_stale(&rigs_path)?;
        return remove_stale(&frames_path);
    }
    let path = rigs_path;
    let mut w = create(&path)?;
    let io = |e| Error::io(&path, e);
    w.write_all(&(rec.rigs.len() as u64).to_le_bytes())
        .map_err(io)?;
    for rig in rec.rigs.values() {
        w.write_all(&rig.rig_id.to_le_bytes()).map_err(io)?;
        let num_sensors = match rig.ref_sensor {
            Some(_) => rig.sensors.len() + 1,
            None => 0,
        };
        w.write_all(&(num_sensors as u32).to_le_bytes())
            .map_err(io)?;
        let Some(ref_sensor) = rig.ref_sensor else {
            continue;
        };
        w.write_all(&sensor_bytes(&ref_sensor)).map_err(io)?;
        for (s, pose) in &rig.sensors {
            w.write_all(&sensor_bytes(s)).map_err(io)?;
            w.write_all(&[u8::from(pose.is_some())]).map_err(io)?;
            for b in pose.iter().flat_map(pose_bytes) {
                w.write_all(&b).map_err(io)?;
            }
        }
    }
    finish(w, &path)?;

    let path = frames_path;
    let mut w = create(&path)?;
    let io = |e| Error::io(&path, e);
    w.write_all(&(rec.frames.len() as u64).to_le_bytes())
        .map_err(io)?;
    for f in rec.frames.values() {
        w.write_all(&f.frame_id.to_le_bytes()).map_err(io)?;
        w.write_all(&f.rig_id.to_le_bytes()).map_err(io)?;
        for b in pose_bytes(&f.rig_from_world) {
            w.write_all(&b).map_err(io)?;
        }
        w.write_all(&(f.data.len() as u32).to_le_bytes())
            .map_err(io)?;
        for (s, id) in &f.data {
            w.write_all(&sensor_bytes(s)).map_err(io)?;
            w.write_all(&id.to_le_bytes()).map_err(io)?;
        }
    }
    finish(w, &path)
}

fn sensor_text(s: &SensorId) -> String {
    match sensor_type_name(s.sensor_type) {
        Some(name) => format!("{name} {}", s.id),
        None => format!("{} {}", s.sensor_type, s.id),
    }
}

/// `rigs.txt` and `frames.txt` (COLMAP ≥ 3.12 layout).
fn write_rigs_text(dir: &Path, rec: &Reconstruction) -> Result<()> {
    let (rigs_path, frames_path) = (dir.join("rigs.txt"), dir.join("frames.txt"));
    if rec.rigs.is_empty() && rec.frames.is_empty() {
        remove_stale(&rigs_path)?;
        return remove_stale(&frames_path);
    }
    let mut text = String::from(
        "# Rig calib list with one line of data per calib:\n#   RIG_ID, NUM_SENSORS, REF_SENSOR_TYPE, REF_SENSOR_ID, SENSORS[] as (SENSOR_TYPE, SENSOR_ID, HAS_POSE, [QW, QX, QY, QZ, TX, TY, TZ])\n",
    );
    text += &format!("# Number of rigs: {}\n", rec.rigs.len());
    for rig in rec.rigs.values() {
        let mut line = vec![rig.rig_id.to_string()];
        match rig.ref_sensor {
            None => line.push("0".into()),
            Some(r) => {
                line.push((rig.sensors.len() + 1).to_string());
                line.push(sensor_text(&r));
                for (s, pose) in &rig.sensors {
                    line.push(sensor_text(s));
                    match pose {
                        None => line.push("0".into()),
                        Some(p) => line.push(format!("1 {} {}", join(p.qvec), join(p.tvec))),
                    }
                }
            }
        }
        text += &line.join(" ");
        text.push('\n');
    }
    let mut w = create(&rigs_path)?;
    w.write_all(text.as_bytes())
        .map_err(|e| Error::io(&rigs_path, e))?;
    finish(w, &rigs_path)?;

    let mut text = String::from(
        "# Frame list with one line of data per frame:\n#   FRAME_ID, RIG_ID, RIG_FROM_WORLD[QW, QX, QY, QZ, TX, TY, TZ], NUM_DATA_IDS, DATA_IDS[] as (SENSOR_TYPE, SENSOR_ID, DATA_ID)\n",
    );
    text += &format!("# Number of frames: {}\n", rec.frames.len());
    for f in rec.frames.values() {
        let p = &f.rig_from_world;
        text += &format!(
            "{} {} {} {} {}",
            f.frame_id,
            f.rig_id,
            join(p.qvec),
            join(p.tvec),
            f.data.len()
        );
        for (s, id) in &f.data {
            text += &format!(" {} {id}", sensor_text(s));
        }
        text.push('\n');
    }
    let mut w = create(&frames_path)?;
    w.write_all(text.as_bytes())
        .map_err(|e| Error::io(&frames_path, e))?;
    finish(w, &frames_path)
}

/// Images in record order: `image_order` first, then the rest by id.
pub(crate) fn ordered_images(rec: &Reconstruction) -> Vec<&Image> {
    let mut out: Vec<&Image> = rec
        .image_order
        .iter()
        .filter_map(|id| rec.images.get(id))
        .collect();
    for (id, im) in &rec.images {
        if !rec.image_order.contains(id) {
            out.push(im);
        }
    }
    out
}

fn join<T: std::fmt::Display>(items: impl IntoIterator<Item = T>) -> String {
    items
        .into_iter()
        .map(|v| v.to_string())
        .collect::<Vec<_>>()
        .join(" ")
}

fn camera_line(c: &Camera) -> String {
    format!(
        "{} {} {} {} {}",
        c.camera_id,
        c.model.name(),
        c.width,
        c.height,
        join(&c.params)
    )
}

fn point_line(p: &Point3D) -> String {
    let track = p
        .track
        .iter()
        .map(|t| format!("{} {}", t.image_id, t.point2d_idx));
    let mut line = format!(
        "{} {} {} {} {}",
        p.point3d_id,
        join(p.xyz),
        join(p.rgb),
        p.error,
        join(track)
    );
    line.truncate(line.trim_end().len());
    line
}

/// Writes `cameras.txt`, `images.txt` and `points3D.txt` into `dir`, in COLMAP's layout
/// (comment header, two lines per image, `-1` for "no 3D point"), plus `rigs.txt` and
/// `frames.txt` as [`write_binary`] does. Floats are written in
/// shortest round-trip form, so a text model parses back to exactly the same numbers.
pub fn write_text(dir: &Path, rec: &Reconstruction) -> Result<()> {
    let path = dir.join("cameras.txt");
    let mut w = create(&path)?;
    let mut text = String::from(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n",
    );
    text += &format!("# Number of cameras: {}\n", rec.cameras.len());
    for c in rec.cameras.values() {
        text += &camera_line(c);
        text.push('\n');
    }
    w.write_all(text.as_bytes())
        .map_err(|e| Error::io(&path, e))?;
    finish(w, &path)?;

    let path = dir.join("images.txt");
    let mut w = create(&path)?;
    let images = ordered_images(rec);
    let observations: usize = images.iter().map(|im| im.points2d.len()).sum();
    let mean = if images.is_empty() {
        0.0
    } else {
        observations as f64 / images.len() as f64
    };
    let mut header = String::from(
        "# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
    );
    header += &format!(
        "# Number of images: {}, mean observations per image: {mean}\n",
        images.len()
    );
    w.write_all(header.as_bytes())
        .map_err(|e| Error::io(&path, e))?;
    for im in images {
        let pose = &im.cam_from_world;
        let points = im.points2d.iter().map(|p| {
            let id = p.point3d_id.map_or("-1".to_string(), |v| v.to_string());
            format!("{} {} {id}", p.xy[0], p.xy[1])
        });
        let text = format!(
            "{} {} {} {} {}\n{}\n",
            im.image_id,
            join(pose.qvec),
            join(pose.tvec),
            im.camera_id,
            im.name,
            join(points)
        );
        w.write_all(text.as_bytes())
            .map_err(|e| Error::io(&path, e))?;
    }
    finish(w, &path)?;

    let path = dir.join("points3D.txt");
    let mut w = create(&path)?;
    let track_total: usize = rec.points3d.values().map(|p| p.track.len()).sum();
    let mean = if rec.points3d.is_empty() {
        0.0
    } else {
        track_total as f64 / rec.points3d.len() as f64
    };
    let mut text = String::from(
        "# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n",
    );
    text += &format!(
        "# Number of points: {}, mean track length: {mean}\n",
        rec.points3d.len()
    );
    w.write_all(text.as_bytes())
        .map_err(|e| Error::io(&path, e))?;
    for p in rec.points3d.values() {
        w.write_all(point_line(p).as_bytes())
            .map_err(|e| Error::io(&path, e))?;
        w.write_all(b"\n").map_err(|e| Error::io(&path, e))?;
    }
    finish(w, &path)?;
    write_rigs_text(dir, rec)
}

/// A point of a dense cloud as `stereo_fusion` writes it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DensePoint {
    /// Position.
    pub xyz: [f32; 3],
    /// Normal.
    pub normal: [f32; 3],
    /// Colour.
    pub rgb: [u8; 3],
}

// The writer depends on the reader's type, never the other way round.
impl From<DensePoint> for super::dense::FusedPoint {
    fn from(p: DensePoint) -> Self {
        super::dense::FusedPoint {
            xyz: p.xyz.map(f64::from),
            normal: Some(p.normal.map(f64::from)),
            rgb: Some(p.rgb),
        }
    }
}

/// Writes `fused.ply` as COLMAP does: binary little-endian, float x y z nx ny nz, uchar red
/// green blue (27 bytes per vertex).
pub fn write_fused_ply(path: &Path, points: &[DensePoint]) -> Result<()> {
    let mut w = create(path)?;
    let io = |e| Error::io(path, e);
    let header = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\nproperty float ny\nproperty float nz\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        points.len()
    );
    w.write_all(header.as_bytes()).map_err(io)?;
    for p in points {
        for v in p.xyz.iter().chain(&p.normal) {
            w.write_all(&v.to_le_bytes()).map_err(io)?;
        }
        w.write_all(&p.rgb).map_err(io)?;
    }
    finish(w, path)
}

/// Writes `fused.ply.vis`: u64 point count, then per point u32 n and n u32 image indices
/// (positions in the dense model's image record order).
pub fn write_fused_vis(path: &Path, visibility: &[Vec<u32>]) -> Result<()> {
    let mut w = create(path)?;
    let io = |e| Error::io(path, e);
    w.write_all(&(visibility.len() as u64).to_le_bytes())
        .map_err(io)?;
    for v in visibility {
        w.write_all(&(v.len() as u32).to_le_bytes()).map_err(io)?;
        for i in v {
            w.write_all(&i.to_le_bytes()).map_err(io)?;
        }
    }
    finish(w, path)
}
