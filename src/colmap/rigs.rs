//! Rigs, frames and poses (COLMAP ≥ 3.12). A frame holds one rig_from_world pose; an image's
//! camera is a sensor of that rig (sensor id = camera_id, data id = image_id), so
//! `cam_from_world = sensor_from_rig ∘ rig_from_world`, with the identity for the rig's
//! reference sensor. Models without rigs and frames use the pose stored in `images.bin`.

use std::collections::{BTreeMap, HashMap};

use super::{Pose, Reconstruction, Rig, SensorId};
use crate::error::{Error, Result};

/// COLMAP `SensorType::CAMERA`.
pub const SENSOR_CAMERA: i32 = 0;
/// COLMAP `SensorType::IMU`.
pub const SENSOR_IMU: i32 = 1;

/// The name COLMAP's text files use for a sensor type (`CAMERA`, `IMU`), if known.
pub fn sensor_type_name(sensor_type: i32) -> Option<&'static str> {
    match sensor_type {
        SENSOR_CAMERA => Some("CAMERA"),
        SENSOR_IMU => Some("IMU"),
        _ => None,
    }
}

/// The sensor type for a text-file name (`CAMERA`, `IMU`) or a plain integer (`0`, `1`), if
/// known.
pub fn sensor_type_from_name(name: &str) -> Option<i32> {
    match name {
        "CAMERA" | "0" => Some(SENSOR_CAMERA),
        "IMU" | "1" => Some(SENSOR_IMU),
        _ => None,
    }
}

impl SensorId {
    /// The camera sensor with id `camera_id`.
    pub fn camera(camera_id: u32) -> SensorId {
        SensorId {
            sensor_type: SENSOR_CAMERA,
            id: camera_id,
        }
    }
}

impl Rig {
    /// Whether `sensor` is the reference sensor or one of the other sensors.
    pub fn has_sensor(&self, sensor: SensorId) -> bool {
        self.ref_sensor == Some(sensor) || self.sensors.iter().any(|(s, _)| *s == sensor)
    }

    /// `sensor_from_rig` for `sensor`: the identity for the reference sensor, the stored pose
    /// for the others; `None` when the sensor is not in the rig or its pose is unknown.
    pub fn sensor_from_rig(&self, sensor: SensorId) -> Option<Pose> {
        if self.ref_sensor == Some(sensor) {
            return Some(Pose::IDENTITY);
        }
        self.sensors
            .iter()
            .find(|(s, _)| *s == sensor)
            .and_then(|(_, p)| *p)
    }
}

impl Reconstruction {
    /// Whether poses come from rigs and frames (COLMAP ≥ 3.12 models) rather than from the
    /// images file.
    pub fn has_frames(&self) -> bool {
        !self.frames.is_empty()
    }

    /// The frame holding image `image_id` (as data of sensor CAMERA `camera_id`), if any.
    fn frame_of(&self, image_id: u32, camera_id: u32) -> Option<&super::Frame> {
        let sensor = SensorId::camera(camera_id);
        self.frames.values().find(|f| {
            f.data
                .iter()
                .any(|(s, d)| *s == sensor && *d == u64::from(image_id))
        })
    }

    /// The camera-from-world pose of image `image_id`: `sensor_from_rig ∘ rig_from_world` of
    /// its frame where the model has frames (as COLMAP computes it), else the pose stored in
    /// the images file. This scans the frames; use [`Reconstruction::cam_from_world_all`] for
    /// many images.
    pub fn cam_from_world(&self, image_id: u32) -> Result<Pose> {
        let image = self.images.get(&image_id).ok_or_else(|| {
            Error::input("image_id", image_id, "not an image of this reconstruction")
        })?;
        if !self.has_frames() {
            return Ok(image.cam_from_world);
        }
        let frame = self.frame_of(image_id, image.camera_id).ok_or_else(|| {
            Error::input(
                "image_id",
                image_id,
                format!("image is in no frame as data of CAMERA {}", image.camera_id),
            )
        })?;
        self.compose(image_id, image.camera_id, frame)
    }

    fn compose(&self, image_id: u32, camera_id: u32, frame: &super::Frame) -> Result<Pose> {
        let rig = self.rigs.get(&frame.rig_id).ok_or_else(|| {
            Error::input(
                "image_id",
                image_id,
                format!(
                    "frame {} names rig {}, which does not exist",
                    frame.frame_id, frame.rig_id
                ),
            )
        })?;
        let sensor_from_rig = rig
            .sensor_from_rig(SensorId::camera(camera_id))
            .ok_or_else(|| {
                Error::input(
                    "image_id",
                    image_id,
                    format!(
                        "CAMERA {camera_id} is not a sensor with a known pose in rig {}",
                        rig.rig_id
                    ),
                )
            })?;
        Ok(sensor_from_rig.compose(&frame.rig_from_world))
    }

    /// [`Reconstruction::cam_from_world`] for every image, by image id (one pass over the
    /// frames).
    pub fn cam_from_world_all(&self) -> Result<BTreeMap<u32, Pose>> {
        if !self.has_frames() {
            return Ok(self
                .images
                .iter()
                .map(|(id, im)| (*id, im.cam_from_world))
                .collect());
        }
        let mut index: HashMap<(SensorId, u64), &super::Frame> = HashMap::new();
        for f in self.frames.values() {
            for (s, d) in &f.data {
                index.entry((*s, *d)).or_insert(f);
            }
        }
        let mut out = BTreeMap::new();
        for (id, im) in &self.images {
            let frame = index
                .get(&(SensorId::camera(im.camera_id), u64::from(*id)))
                .ok_or_else(|| {
                    Error::input(
                        "image_id",
                        id,
                        format!("image is in no frame as data of CAMERA {}", im.camera_id),
                    )
                })?;
            out.insert(*id, self.compose(*id, im.camera_id, frame)?);
        }
        Ok(out)
    }

    /// Projects world point `xyz` into image `image_id` (pixels, COLMAP convention: the centre
    /// of the top-left pixel is (0.5, 0.5)): [`Reconstruction::cam_from_world`], then
    /// [`Camera::project`](super::Camera::project). `None` when the image, its camera or its
    /// pose is unknown, the point is behind the camera, or the projection is not finite. No
    /// image-bounds check.
    pub fn project(&self, image_id: u32, xyz: [f64; 3]) -> Option<[f64; 2]> {
        let pose = self.cam_from_world(image_id).ok()?;
        let image = self.images.get(&image_id)?;
        self.cameras.get(&image.camera_id)?.project(pose.apply(xyz))
    }
}
