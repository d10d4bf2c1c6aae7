//! The text sparse model reader (`cameras.txt`, `images.txt`, `points3D.txt`, and
//! `rigs.txt`/`frames.txt` for COLMAP ≥ 3.12), layouts as in COLMAP's
//! `reconstruction_io_text.cc`. `#` lines and blank lines are skipped, except that in
//! `images.txt` the line after an image line is always its POINTS2D line (possibly empty).
//! Fields are separated by any ASCII whitespace; an image NAME is the rest of its line.

use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;
use std::str::FromStr;

use super::read::{check_camera, check_finite, check_pose, check_rig_files, validate};
use super::read::{read_files, ModelBytes, ModelNames};
use super::rigs::sensor_type_from_name;
use super::{Camera, CameraModel, Frame, Image, Point2D, Point3D, Pose, Reconstruction, Rig};
use super::{SensorId, TrackElement};
use crate::error::{Error, Result};

/// Reads the text model in `dir` (`rigs.txt`/`frames.txt` where present).
pub fn read_text(dir: impl AsRef<Path>) -> Result<Reconstruction> {
    read_files(&ModelNames::new(dir.as_ref(), "txt"), parse_text)
}

/// Parses a text model held in memory; errors name the files `cameras.txt`, `images.txt`, ….
pub fn read_text_from_bytes(files: &ModelBytes<'_>) -> Result<Reconstruction> {
    parse_text(&ModelNames::new(Path::new(""), "txt"), files)
}

pub(crate) fn parse_text(names: &ModelNames, files: &ModelBytes<'_>) -> Result<Reconstruction> {
    check_rig_files(names, files)?;
    let mut rec = Reconstruction {
        cameras: cameras(&names.cameras, files.cameras)?,
        ..Reconstruction::default()
    };
    let (images, order) = images(&names.images, files.images)?;
    rec.images = images;
    rec.image_order = order;
    rec.points3d = points3d(&names.points3d, files.points3d)?;
    if let Some(bytes) = files.rigs {
        rec.rigs = rigs(&names.rigs, bytes)?;
    }
    if let Some(bytes) = files.frames {
        rec.frames = frames(&names.frames, bytes)?;
    }
    validate(&rec, names)?;
    Ok(rec)
}

/// The lines of a file with 1-based numbers, `\r` and surrounding whitespace removed.
fn lines<'a>(file: &'a Path, bytes: &'a [u8]) -> impl Iterator<Item = Result<(usize, &'a str)>> {
    bytes
        .split(|&b| b == b'\n')
        .enumerate()
        .map(move |(i, raw)| {
            let no = i + 1;
            std::str::from_utf8(raw)
                .map(|s| (no, s.trim()))
                .map_err(|e| {
                    Error::parse(
                        file,
                        format_args!("line {no}"),
                        format_args!("not valid UTF-8: {e}"),
                    )
                })
        })
}

/// Lines that carry data: not blank, not `#` comments.
fn data_lines<'a>(
    file: &'a Path,
    bytes: &'a [u8],
) -> impl Iterator<Item = Result<(usize, &'a str)>> {
    lines(file, bytes).filter(|l| !matches!(l, Ok((_, s)) if s.is_empty() || s.starts_with('#')))
}

/// A tokenizer over one line, with the record label for errors.
struct Line<'a> {
    file: &'a Path,
    no: usize,
    kind: &'static str,
    id: Option<u64>,
    rest: &'a str,
}

impl fmt::Display for Line<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.id {
            Some(id) => write!(f, "line {}, {} {id}", self.no, self.kind),
            None => write!(f, "line {}", self.no),
        }
    }
}

impl<'a> Line<'a> {
    fn new(file: &'a Path, no: usize, kind: &'static str, text: &'a str) -> Self {
        Line {
            file,
            no,
            kind,
            id: None,
            rest: text,
        }
    }

    fn err(&self, reason: impl fmt::Display) -> Error {
        Error::parse(self.file, self, reason)
    }

    fn next(&mut self) -> Option<&'a str> {
        let s = self.rest.trim_start();
        if s.is_empty() {
            self.rest = s;
            return None;
        }
        let end = s.find(|c: char| c.is_ascii_whitespace()).unwrap_or(s.len());
        let (tok, rest) = s.split_at(end);
        self.rest = rest;
        Some(tok)
    }

    fn token(&mut self, what: &dyn fmt::Display) -> Result<&'a str> {
        self.next()
            .ok_or_else(|| self.err(format_args!("missing {what}")))
    }

    fn parse<T: FromStr>(&mut self, what: &dyn fmt::Display, ty: &str) -> Result<T> {
        let tok = self.token(what)?;
        tok.parse()
            .map_err(|_| self.err(format_args!("{what}: cannot read {tok:?} as {ty}")))
    }

    fn u32(&mut self, what: &dyn fmt::Display) -> Result<u32> {
        self.parse(what, "an unsigned 32-bit integer")
    }

    fn u64(&mut self, what: &dyn fmt::Display) -> Result<u64> {
        self.parse(what, "an unsigned 64-bit integer")
    }

    fn f64(&mut self, what: &dyn fmt::Display) -> Result<f64> {
        self.parse(what, "a number")
    }

    fn pose(&mut self, what: &str) -> Result<Pose> {
        let mut v = [0.0; 7];
        for (slot, name) in v.iter_mut().zip(["QW", "QX", "QY", "QZ", "TX", "TY", "TZ"]) {
            *slot = self.f64(&format_args!("{what} {name}"))?;
        }
        let pose = Pose {
            qvec: [v[0], v[1], v[2], v[3]],
            tvec: [v[4], v[5], v[6]],
        };
        check_pose(&pose, what).map_err(|reason| self.err(reason))?;
        Ok(pose)
    }

    fn sensor(&mut self, what: &str) -> Result<SensorId> {
        let tok = self.token(&format_args!("{what} type"))?;
        let sensor_type = sensor_type_from_name(tok).ok_or_else(|| {
            self.err(format_args!(
                "{what}: unknown sensor type {tok:?} (known: CAMERA, IMU)"
            ))
        })?;
        let id = self.u32(&format_args!("{what} id"))?;
        Ok(SensorId { sensor_type, id })
    }

    fn end(&mut self) -> Result<()> {
        match self.next() {
            None => Ok(()),
            Some(tok) => Err(self.err(format_args!("unexpected extra value {tok:?}"))),
        }
    }
}

/// The camera model for a text name (COLMAP's names, ids 0–17).
fn model_from_name(line: &Line<'_>, name: &str) -> Result<CameraModel> {
    CameraModel::from_name(name).ok_or_else(|| {
        line.err(format_args!(
            "unsupported camera model {name:?} (not a COLMAP model name this reader knows)"
        ))
    })
}

fn cameras(file: &Path, bytes: &[u8]) -> Result<BTreeMap<u32, Camera>> {
    let mut out = BTreeMap::new();
    for l in data_lines(file, bytes) {
        let (no, text) = l?;
        let mut line = Line::new(file, no, "camera", text);
        let camera_id = line.u32(&"CAMERA_ID")?;
        line.id = Some(camera_id.into());
        let name = line.token(&"MODEL")?;
        let model = model_from_name(&line, name)?;
        let width = line.u64(&"WIDTH")?;
        let height = line.u64(&"HEIGHT")?;
        let mut params = Vec::with_capacity(model.num_params());
        while !line.rest.trim().is_empty() {
            let k = params.len();
            params.push(line.f64(&format_args!("parameter {k}"))?);
        }
        let camera = Camera {
            camera_id,
            model,
            width,
            height,
            params,
        };
        check_camera(&camera).map_err(|reason| line.err(reason))?;
        if out.insert(camera_id, camera).is_some() {
            return Err(line.err("duplicate camera_id"));
        }
    }
    Ok(out)
}

type Images = (BTreeMap<u32, Image>, Vec<u32>);

fn images(file: &Path, bytes: &[u8]) -> Result<Images> {
    let mut out = BTreeMap::new();
    let mut order = Vec::new();
    let mut it = lines(file, bytes);
    while let Some(l) = it.next() {
        let (no, text) = l?;
        if text.is_empty() || text.starts_with('#') {
            continue;
        }
        let mut line = Line::new(file, no, "image", text);
        let image_id = line.u32(&"IMAGE_ID")?;
        line.id = Some(image_id.into());
        let cam_from_world = line.pose("cam_from_world")?;
        let camera_id = line.u32(&"CAMERA_ID")?;
        let name = line.rest.trim().to_string();
        if name.is_empty() {
            return Err(line.err("missing NAME"));
        }
        // The next line, whatever it holds, is this image's POINTS2D line (absent at the end
        // of the file: no points).
        let (pno, ptext) = match it.next() {
            Some(l) => l?,
            None => (no + 1, ""),
        };
        let mut pline = Line::new(file, pno, "image", ptext);
        pline.id = Some(image_id.into());
        let mut points2d = Vec::new();
        while let Some(tok) = pline.next() {
            let j = points2d.len();
            let x: f64 = tok.parse().map_err(|_| {
                pline.err(format_args!(
                    "point2D {j} X: cannot read {tok:?} as a number"
                ))
            })?;
            let y = pline.f64(&format_args!(
                "point2D {j} Y (POINTS2D holds X Y POINT3D_ID triples)"
            ))?;
            let id_tok = pline.token(&format_args!(
                "point2D {j} POINT3D_ID (POINTS2D holds X Y POINT3D_ID triples)"
            ))?;
            let point3d_id = match id_tok {
                "-1" => None,
                t => match t.parse::<u64>() {
                    Ok(u64::MAX) => None,
                    Ok(v) => Some(v),
                    Err(_) => {
                        return Err(pline.err(format_args!(
                            "point2D {j} POINT3D_ID: cannot read {t:?} as a point id or -1"
                        )))
                    }
                },
            };
            if !(x.is_finite() && y.is_finite()) {
                let reason = check_finite(&[x, y], &format!("point2D {j}")).err();
                return Err(pline.err(reason.unwrap_or_default()));
            }
            points2d.push(Point2D {
                xy: [x, y],
                point3d_id,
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
            return Err(line.err("duplicate image_id"));
        }
        order.push(image_id);
    }
    Ok((out, order))
}

fn points3d(file: &Path, bytes: &[u8]) -> Result<BTreeMap<u64, Point3D>> {
    let mut out = BTreeMap::new();
    for l in data_lines(file, bytes) {
        let (no, text) = l?;
        let mut line = Line::new(file, no, "point3D", text);
        let point3d_id = line.u64(&"POINT3D_ID")?;
        line.id = Some(point3d_id);
        if point3d_id == u64::MAX {
            return Err(line.err("POINT3D_ID 18446744073709551615 is reserved for 'no point'"));
        }
        let mut xyz = [0.0; 3];
        for (v, name) in xyz.iter_mut().zip(["X", "Y", "Z"]) {
            *v = line.f64(&name)?;
        }
        check_finite(&xyz, "xyz").map_err(|reason| line.err(reason))?;
        let mut rgb = [0u8; 3];
        for (v, name) in rgb.iter_mut().zip(["R", "G", "B"]) {
            *v = line.parse(&name, "an integer 0-255")?;
        }
        let error = line.f64(&"ERROR")?;
        let mut track = Vec::new();
        while let Some(tok) = line.next() {
            let k = track.len();
            let image_id: u32 = tok.parse().map_err(|_| {
                line.err(format_args!(
                    "track element {k} IMAGE_ID: cannot read {tok:?} as an image id"
                ))
            })?;
            let point2d_idx = line.u32(&format_args!(
                "track element {k} POINT2D_IDX (TRACK holds IMAGE_ID POINT2D_IDX pairs)"
            ))?;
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
            return Err(line.err("duplicate point3D_id"));
        }
    }
    Ok(out)
}

fn rigs(file: &Path, bytes: &[u8]) -> Result<BTreeMap<u32, Rig>> {
    let mut out = BTreeMap::new();
    for l in data_lines(file, bytes) {
        let (no, text) = l?;
        let mut line = Line::new(file, no, "rig", text);
        let rig_id = line.u32(&"RIG_ID")?;
        line.id = Some(rig_id.into());
        let num_sensors = line.u64(&"NUM_SENSORS")?;
        let mut rig = Rig {
            rig_id,
            ref_sensor: None,
            sensors: Vec::new(),
        };
        if num_sensors > 0 {
            rig.ref_sensor = Some(line.sensor("REF_SENSOR")?);
            // Reserved once, bounded by the text left (each sensor takes at least `IMU 1 0`,
            // 7 bytes): a doubling Vec of 72-byte entries would peak at ~20× the line.
            let room = line.rest.len() / 7;
            rig.sensors
                .reserve_exact(usize::try_from(num_sensors - 1).map_or(room, |n| n.min(room)));
            for k in 1..num_sensors {
                let s = line.sensor(&format!("sensor {k}"))?;
                let pose = match line.token(&format_args!("sensor {k} HAS_POSE"))? {
                    "0" => None,
                    "1" => Some(line.pose(&format!("sensor {k} sensor_from_rig"))?),
                    t => {
                        return Err(
                            line.err(format_args!("sensor {k} HAS_POSE is {t:?}, not 0 or 1"))
                        )
                    }
                };
                rig.sensors.push((s, pose));
            }
        }
        line.end()?;
        if out.insert(rig_id, rig).is_some() {
            return Err(line.err("duplicate rig_id"));
        }
    }
    Ok(out)
}

fn frames(file: &Path, bytes: &[u8]) -> Result<BTreeMap<u32, Frame>> {
    let mut out = BTreeMap::new();
    for l in data_lines(file, bytes) {
        let (no, text) = l?;
        let mut line = Line::new(file, no, "frame", text);
        let frame_id = line.u32(&"FRAME_ID")?;
        line.id = Some(frame_id.into());
        let rig_id = line.u32(&"RIG_ID")?;
        let rig_from_world = line.pose("rig_from_world")?;
        let num_data = line.u64(&"NUM_DATA_IDS")?;
        // Bounded by the text left: each entry takes at least `IMU 1 1`, 7 bytes.
        let room = line.rest.len() / 7;
        let mut data = Vec::with_capacity(usize::try_from(num_data).map_or(room, |n| n.min(room)));
        for k in 0..num_data {
            let s = line.sensor(&format!("data {k} sensor"))?;
            let id = line.u64(&format_args!("data {k} DATA_ID"))?;
            data.push((s, id));
        }
        line.end()?;
        let frame = Frame {
            frame_id,
            rig_id,
            rig_from_world,
            data,
        };
        if out.insert(frame_id, frame).is_some() {
            return Err(line.err("duplicate frame_id"));
        }
    }
    Ok(out)
}
