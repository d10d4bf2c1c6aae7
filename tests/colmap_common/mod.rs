//! Shared helpers for the COLMAP tests: a small hand-made model with rigs and frames (and its
//! legacy twin without them), and the bytes of its files.

#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::Path;

use porepatch::colmap::write::{write_binary, write_text};
use porepatch::colmap::{
    Camera, CameraModel, Frame, Image, ModelBytes, Point2D, Point3D, Pose, Reconstruction, Rig,
    SensorId, TrackElement,
};

/// A rotation about an axis, as a COLMAP quaternion (w, x, y, z).
pub fn quat(axis: [f64; 3], angle: f64) -> [f64; 4] {
    let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
    let s = (angle / 2.0).sin() / n;
    [(angle / 2.0).cos(), axis[0] * s, axis[1] * s, axis[2] * s]
}

/// Three cameras (PINHOLE, OPENCV, SIMPLE_RADIAL), two rigs, two frames, three images in the
/// record order 3, 1, 2, four 3D points seen by every image, one extra 2D point per image
/// without a 3D point. Stored image poses equal the rig ∘ frame composition; 2D points are
/// the exact projections.
pub fn small_model() -> Reconstruction {
    let mut rec = Reconstruction::default();
    let cams = [
        (1, CameraModel::Pinhole, vec![500.0, 510.0, 320.0, 240.0]),
        (
            2,
            CameraModel::OpenCv,
            vec![450.0, 455.0, 321.0, 239.0, 0.01, -0.02, 0.001, -0.002],
        ),
        (
            3,
            CameraModel::SimpleRadial,
            vec![480.0, 319.5, 240.5, 0.03],
        ),
    ];
    for (id, model, params) in cams {
        rec.cameras.insert(
            id,
            Camera {
                camera_id: id,
                model,
                width: 640,
                height: 480,
                params,
            },
        );
    }
    let cam2_from_rig = Pose {
        qvec: quat([0.0, 1.0, 0.0], 0.1),
        tvec: [-0.2, 0.01, 0.02],
    };
    rec.rigs.insert(
        1,
        Rig {
            rig_id: 1,
            ref_sensor: Some(SensorId::camera(1)),
            sensors: vec![(SensorId::camera(2), Some(cam2_from_rig))],
        },
    );
    rec.rigs.insert(
        2,
        Rig {
            rig_id: 2,
            ref_sensor: Some(SensorId::camera(3)),
            sensors: vec![],
        },
    );
    let f1 = Pose {
        qvec: quat([0.2, 1.0, 0.1], 0.3),
        tvec: [0.1, -0.2, 4.0],
    };
    let f2 = Pose {
        qvec: quat([1.0, 0.3, 0.0], -0.25),
        tvec: [-0.3, 0.1, 5.0],
    };
    rec.frames.insert(
        1,
        Frame {
            frame_id: 1,
            rig_id: 1,
            rig_from_world: f1,
            data: vec![(SensorId::camera(1), 1), (SensorId::camera(2), 2)],
        },
    );
    rec.frames.insert(
        2,
        Frame {
            frame_id: 2,
            rig_id: 2,
            rig_from_world: f2,
            data: vec![(SensorId::camera(3), 3)],
        },
    );
    let poses = [
        (1u32, 1u32, f1, "left/0001.png"),
        (2, 2, cam2_from_rig.compose(&f1), "right/0001.png"),
        (3, 3, f2, "solo 0002.jpg"),
    ];
    for (image_id, camera_id, pose, name) in poses {
        rec.images.insert(
            image_id,
            Image {
                image_id,
                cam_from_world: pose,
                camera_id,
                name: name.to_string(),
                points2d: vec![],
            },
        );
    }
    rec.image_order = vec![3, 1, 2];
    let xyz = [
        [0.0, 0.0, 0.0],
        [0.3, -0.2, 0.1],
        [-0.25, 0.15, -0.2],
        [0.1, 0.3, 0.25],
    ];
    for (k, p) in xyz.iter().enumerate() {
        let point3d_id = 10 + k as u64;
        let mut track = Vec::new();
        for image_id in [1u32, 2, 3] {
            let xy = rec.project(image_id, *p).expect("in front");
            let im = rec.images.get_mut(&image_id).unwrap();
            track.push(TrackElement {
                image_id,
                point2d_idx: im.points2d.len() as u32,
            });
            im.points2d.push(Point2D {
                xy,
                point3d_id: Some(point3d_id),
            });
        }
        rec.points3d.insert(
            point3d_id,
            Point3D {
                point3d_id,
                xyz: *p,
                rgb: [10 * k as u8, 200, 33],
                error: 0.25 * k as f64,
                track,
            },
        );
    }
    for im in rec.images.values_mut() {
        im.points2d.push(Point2D {
            xy: [12.5, 400.25],
            point3d_id: None,
        });
    }
    rec
}

/// The same model written the pre-3.12 way: no rigs, no frames, poses in the images.
pub fn legacy_model() -> Reconstruction {
    let mut rec = small_model();
    rec.rigs = BTreeMap::new();
    rec.frames = BTreeMap::new();
    rec
}

/// The five files of a model, as written by this crate's writers (`ext` = `bin` or `txt`);
/// `None` for files not written.
#[derive(Clone)]
pub struct Files {
    pub cameras: Vec<u8>,
    pub images: Vec<u8>,
    pub points3d: Vec<u8>,
    pub rigs: Option<Vec<u8>>,
    pub frames: Option<Vec<u8>>,
}

impl Files {
    pub fn of(rec: &Reconstruction, ext: &str) -> Files {
        let dir = tempfile::tempdir().unwrap();
        match ext {
            "bin" => write_binary(dir.path(), rec).unwrap(),
            _ => write_text(dir.path(), rec).unwrap(),
        }
        Files::read(dir.path(), ext)
    }

    pub fn read(dir: &Path, ext: &str) -> Files {
        let get = |stem: &str| std::fs::read(dir.join(format!("{stem}.{ext}"))).ok();
        Files {
            cameras: get("cameras").unwrap(),
            images: get("images").unwrap(),
            points3d: get("points3D").unwrap(),
            rigs: get("rigs"),
            frames: get("frames"),
        }
    }

    pub fn bytes(&self) -> ModelBytes<'_> {
        ModelBytes {
            cameras: &self.cameras,
            images: &self.images,
            points3d: &self.points3d,
            rigs: self.rigs.as_deref(),
            frames: self.frames.as_deref(),
        }
    }

    /// File `i` (0 cameras, 1 images, 2 points3D, 3 rigs, 4 frames; empty when absent).
    pub fn bytes_of(&self, i: usize) -> &[u8] {
        match i {
            0 => &self.cameras,
            1 => &self.images,
            2 => &self.points3d,
            3 => self.rigs.as_deref().unwrap_or(&[]),
            4 => self.frames.as_deref().unwrap_or(&[]),
            _ => &[],
        }
    }

    /// Mutable access to file `i` (0 cameras, 1 images, 2 points3D, 3 rigs, 4 frames).
    pub fn file_mut(&mut self, i: usize) -> Option<&mut Vec<u8>> {
        match i {
            0 => Some(&mut self.cameras),
            1 => Some(&mut self.images),
            2 => Some(&mut self.points3d),
            3 => self.rigs.as_mut(),
            4 => self.frames.as_mut(),
            _ => None,
        }
    }

    pub fn write(&self, dir: &Path, ext: &str) {
        let put =
            |stem: &str, b: &[u8]| std::fs::write(dir.join(format!("{stem}.{ext}")), b).unwrap();
        put("cameras", &self.cameras);
        put("images", &self.images);
        put("points3D", &self.points3d);
        if let Some(b) = &self.rigs {
            put("rigs", b);
        }
        if let Some(b) = &self.frames {
            put("frames", b);
        }
    }
}

/// The names of the five files, in `Files::file_mut` order.
pub const STEMS: [&str; 5] = ["cameras", "images", "points3D", "rigs", "frames"];
