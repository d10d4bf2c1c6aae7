//! The binary sparse model reader (`cameras.bin`, `images.bin`, `points3D.bin`, and
//! `rigs.bin`/`frames.bin` for COLMAP ≥ 3.12). Little-endian throughout; layouts as in COLMAP's
//! `reconstruction_io_binary.cc`. Hostile input gives an error, never a panic or a large
//! allocation: every count is checked against the bytes left in its file first.

use std::collections::BTreeMap;
use std::path::Path;

use super::bytes::{Reader, Rec};
use super::read::{check_camera, check_finite, check_pose, check_rig_files, validate};
use super::read::{read_files, ModelBytes, ModelNames};
use super::rigs::sensor_type_name;
use super::{Camera, CameraModel, Frame, Image, Point2D, Point3D, Pose, Reconstruction, Rig};
use super::{SensorId, TrackElement};
use crate::error::Result;

/// Reads the binary model in `dir` (`rigs.bin`/`frames.bin` where present).
pub fn read_binary(dir: impl AsRef<Path>) -> Result<Reconstruction> {
    read_files(&ModelNames::new(dir.as_ref(), "bin"), parse_binary)
}

/// Parses a binary model held in memory; errors name the files `cameras.bin`, `images.bin`, ….
pub fn read_binary_from_bytes(files: &ModelBytes<'_>) -> Result<Reconstruction> {
    parse_binary(&ModelNames::new(Path::new(""), "bin"), files)
}

pub(crate) fn parse_binary(names: &ModelNames, files: &ModelBytes<'_>) -> Result<Reconstruction> {
    check_rig_files(names, files)?;
    let mut rec = Reconstruction {
        cameras: cameras(&mut Reader::new(&names.cameras, files.cameras))?,
        ..Reconstruction::default()
    };
    let (images, order) = images(&mut Reader::new(&names.images, files.images))?;
    rec.images = images;
    rec.image_order = order;
    rec.points3d = points3d(&mut Reader::new(&names.points3d, files.points3d))?;
    if let Some(bytes) = files.rigs {
        rec.rigs = rigs(&mut Reader::new(&names.rigs, bytes))?;
    }
    if let Some(bytes) = files.frames {
        rec.frames = frames(&mut Reader::new(&names.frames, bytes))?;
    }
    validate(&rec, names)?;
    Ok(rec)
}

/// Record count at the start of a file.
fn header_count(r: &mut Reader<'_>, what: &str, min_record: usize) -> Result<usize> {
    let raw = r.u64(&Rec::HEADER, format_args!("the {what} count"))?;
    r.count(&Rec::HEADER, &format!("{what} count"), raw, min_record)
}

fn read_pose(r: &mut Reader<'_>, rec: &Rec, what: &str) -> Result<Pose> {
    let mut v = [0.0; 7];
    for (i, slot) in v.iter_mut().enumerate() {
        let name = ["qw", "qx", "qy", "qz", "tx", "ty", "tz"]
            .get(i)
            .copied()
            .unwrap_or("?");
        *slot = r.f64(rec, format_args!("{what} {name}"))?;
    }
    let pose = Pose {
        qvec: [v[0], v[1], v[2], v[3]],
        tvec: [v[4], v[5], v[6]],
    };
    check_pose(&pose, what).map_err(|reason| r.err(rec, reason))?;
    Ok(pose)
}

fn cameras(r: &mut Reader<'_>) -> Result<BTreeMap<u32, Camera>> {
    // camera_id u32, model i32, width u64, height u64, then the parameters.
    let n = header_count(r, "camera", 24)?;
    let mut out = BTreeMap::new();
    for i in 0..n {
        let mut rec = Rec::new("camera", i as u64);
        let camera_id = r.u32(&rec, format_args!("camera_id"))?;
        rec.id = Some(camera_id.into());
        let model_id = r.i32(&rec, format_args!("model_id"))?;
        let model = CameraModel::from_id(model_id).ok_or_else(|| {
            r.err(
                &rec,
                format_args!(
                    "unsupported camera model {model_id} (known: 0-17, SIMPLE_PINHOLE to \
                     EQUIRECTANGULAR); its parameter count is unknown, so the file cannot be \
                     read"
                ),
            )
        })?;
        let width = r.u64(&rec, format_args!("width"))?;
        let height = r.u64(&rec, format_args!("height"))?;
        let mut params = Vec::with_capacity(model.num_params());
        for k in 0..model.num_params() {
            params.push(r.f64(&rec, format_args!("{} parameter {k}", model.name()))?);
        }
        let camera = Camera {
            camera_id,
            model,
            width,
            height,
            params,
        };
        check_camera(&camera).map_err(|reason| r.err(&rec, reason))?;
        if out.insert(camera_id, camera).is_some() {
            return Err(r.err(&rec, "duplicate camera_id"));
        }
    }
    r.finish("camera")?;
    Ok(out)
}

type Images = (BTreeMap<u32, Image>, Vec<u32>);

fn images(r: &mut Reader<'_>) -> Result<Images> {
    // image_id u32, pose 7 f64, camera_id u32, name ≥ 1 byte (NUL), points2D count u64.
    let n = header_count(r, "image", 4 + 56 + 4 + 1 + 8)?;
    let mut out = BTreeMap::new();
    let mut order = Vec::with_capacity(n);
    for i in 0..n {
        let mut rec = Rec::new("image", i as u64);
        let image_id = r.u32(&rec, format_args!("image_id"))?;
        rec.id = Some(image_id.into());
        let cam_from_world = read_pose(r, &rec, "cam_from_world")?;
        let camera_id = r.u32(&rec, format_args!("camera_id"))?;
        let name = r.c_string(&rec, "name")?;
        let raw = r.u64(&rec, format_args!("points2D count"))?;
        let m = r.count(&rec, "points2D count", raw, 24)?;
        let mut points2d = Vec::with_capacity(m);
        for j in 0..m {
            let x = r.f64(&rec, format_args!("point2D {j} x"))?;
            let y = r.f64(&rec, format_args!("point2D {j} y"))?;
            let id = r.u64(&rec, format_args!("point2D {j} point3D_id"))?;
            if !(x.is_finite() && y.is_finite()) {
                let reason = check_finite(&[x, y], &format!("point2D {j}")).err();
                return Err(r.err(&rec, reason.unwrap_or_default()));
            }
            points2d.push(Point2D {
                xy: [x, y],
                point3d_id: (id != u64::MAX).then_some(id),
            });
        }
        let image = Image {
            image_id,
            cam_from_world,
            camera_id,
            name,
            points2d,
        };
        if out.insert(image_id, image).is_some() {
            return Err(r.err(&rec, "duplicate image_id"));
        }
        order.push(image_id);
    }
    r.finish("image")?;
    Ok((out, order))
}

fn points3d(r: &mut Reader<'_>) -> Result<BTreeMap<u64, Point3D>> {
    // id u64, xyz 3 f64, rgb 3 u8, error f64, track length u64.
    let n = header_count(r, "point3D", 8 + 24 + 3 + 8 + 8)?;
    let mut out = BTreeMap::new();
    for i in 0..n {
        let mut rec = Rec::new("point3D", i as u64);
        let point3d_id = r.u64(&rec, format_args!("point3D_id"))?;
        rec.id = Some(point3d_id);
        if point3d_id == u64::MAX {
            return Err(r.err(
                &rec,
                "point3D_id 18446744073709551615 is reserved for 'no point'",
            ));
        }
        let mut xyz = [0.0; 3];
        for (k, v) in xyz.iter_mut().enumerate() {
            *v = r.f64(&rec, format_args!("coordinate {k}"))?;
        }
        check_finite(&xyz, "xyz").map_err(|reason| r.err(&rec, reason))?;
        let mut rgb = [0u8; 3];
        for (k, v) in rgb.iter_mut().enumerate() {
            *v = r.u8(&rec, format_args!("colour channel {k}"))?;
        }
        let error = r.f64(&rec, format_args!("error"))?;
        let raw = r.u64(&rec, format_args!("track length"))?;
        let m = r.count(&rec, "track length", raw, 8)?;
        let mut track = Vec::with_capacity(m);
        for k in 0..m {
            let image_id = r.u32(&rec, format_args!("track element {k} image_id"))?;
            let point2d_idx = r.u32(&rec, format_args!("track element {k} point2D_idx"))?;
            track.push(TrackElement {
                image_id,
                point2d_idx,
            });
        }
        let point = Point3D {
            point3d_id,
            xyz,
            rgb,
            error,
            track,
        };
        if out.insert(point3d_id, point).is_some() {
            return Err(r.err(&rec, "duplicate point3D_id"));
        }
    }
    r.finish("point3D")?;
    Ok(out)
}

fn sensor(r: &mut Reader<'_>, rec: &Rec, what: &str) -> Result<SensorId> {
    let sensor_type = r.i32(rec, format_args!("{what} type"))?;
    let id = r.u32(rec, format_args!("{what} id"))?;
    if sensor_type_name(sensor_type).is_none() {
        return Err(r.err(
            rec,
            format_args!("{what}: unknown sensor type {sensor_type} (known: 0 CAMERA, 1 IMU)"),
        ));
    }
    Ok(SensorId { sensor_type, id })
}

fn rigs(r: &mut Reader<'_>) -> Result<BTreeMap<u32, Rig>> {
    // rig_id u32, num_sensors u32.
    let n = header_count(r, "rig", 8)?;
    let mut out = BTreeMap::new();
    for i in 0..n {
        let mut rec = Rec::new("rig", i as u64);
        let rig_id = r.u32(&rec, format_args!("rig_id"))?;
        rec.id = Some(rig_id.into());
        let num_sensors = r.u32(&rec, format_args!("num_sensors"))?;
        let mut rig = Rig {
            rig_id,
            ref_sensor: None,
            sensors: Vec::new(),
        };
        if num_sensors > 0 {
            rig.ref_sensor = Some(sensor(r, &rec, "reference sensor")?);
            // type i32, id u32, has_pose u8 per other sensor.
            let others = r.count(&rec, "num_sensors - 1", u64::from(num_sensors - 1), 9)?;
            rig.sensors.reserve(others);
            for k in 0..others {
                let s = sensor(r, &rec, &format!("sensor {}", k + 1))?;
                let has_pose = r.u8(&rec, format_args!("sensor {} has_pose", k + 1))?;
                let pose = match has_pose {
                    0 => None,
                    1 => Some(read_pose(
                        r,
                        &rec,
                        &format!("sensor {} sensor_from_rig", k + 1),
                    )?),
                    b => {
                        return Err(r.err(
                            &rec,
                            format_args!("sensor {}: has_pose byte is {b}, not 0 or 1", k + 1),
                        ))
                    }
                };
                rig.sensors.push((s, pose));
            }
        }
        if out.insert(rig_id, rig).is_some() {
            return Err(r.err(&rec, "duplicate rig_id"));
        }
    }
    r.finish("rig")?;
    Ok(out)
}

fn frames(r: &mut Reader<'_>) -> Result<BTreeMap<u32, Frame>> {
    // frame_id u32, rig_id u32, pose 7 f64, num_data u32.
    let n = header_count(r, "frame", 4 + 4 + 56 + 4)?;
    let mut out = BTreeMap::new();
    for i in 0..n {
        let mut rec = Rec::new("frame", i as u64);
        let frame_id = r.u32(&rec, format_args!("frame_id"))?;
        rec.id = Some(frame_id.into());
        let rig_id = r.u32(&rec, format_args!("rig_id"))?;
        let rig_from_world = read_pose(r, &rec, "rig_from_world")?;
        let raw = r.u32(&rec, format_args!("num_data_ids"))?;
        // sensor type i32, sensor id u32, data id u64.
        let m = r.count(&rec, "num_data_ids", raw.into(), 16)?;
        let mut data = Vec::with_capacity(m);
        for k in 0..m {
            let s = sensor(r, &rec, &format!("data {k} sensor"))?;
            let id = r.u64(&rec, format_args!("data {k} id"))?;
            data.push((s, id));
        }
        let frame = Frame {
            frame_id,
            rig_id,
            rig_from_world,
            data,
        };
        if out.insert(frame_id, frame).is_some() {
            return Err(r.err(&rec, "duplicate frame_id"));
        }
    }
    r.finish("frame")?;
    Ok(out)
}
