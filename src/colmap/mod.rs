//! COLMAP input (no COLMAP binary needed): sparse models (binary and text), camera models
//! (ids 0–17), the dense workspace (`fused.ply`, `fused.ply.vis`, depth maps), the database's
//! verification statistics and the ETH reconstruction metrics. Formats as summarized in
//! `shared/reference/colmap-formats.md` and checked against pycolmap in CI.

mod bytes;
pub mod database;
pub mod database_write;
pub mod dense;
pub mod metrics;
pub mod models;
mod read;
pub mod read_binary;
pub mod read_text;
pub mod rigs;
pub mod write;

pub use database::{read_database_stats, DatabaseStats};
pub use dense::{
    parse_depth_map, parse_fused_ply, parse_fused_vis, ply_vertex_count, read_depth_map,
    read_fused_ply, read_fused_vis, DepthMap, FusedPoint,
};
pub use metrics::{
    model_dirs, recon_metrics, sparse_metrics, MetricsInputs, ReconMetrics, SparseMetrics,
};
pub use read::{read_cameras, read_model, ModelBytes};
pub use read_binary::{read_binary, read_binary_from_bytes};
pub use read_text::{read_text, read_text_from_bytes};
pub use rigs::{SENSOR_CAMERA, SENSOR_IMU};

use std::collections::BTreeMap;

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

/// A COLMAP camera model (id and name as in COLMAP's `sensor/models.h`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum CameraModel {
    /// 0: f, cx, cy.
    SimplePinhole,
    /// 1: fx, fy, cx, cy.
    Pinhole,
    /// 2: f, cx, cy, k.
    SimpleRadial,
    /// 3: f, cx, cy, k1, k2.
    Radial,
    /// 4: fx, fy, cx, cy, k1, k2, p1, p2.
    OpenCv,
    /// 5: fx, fy, cx, cy, k1, k2, k3, k4.
    OpenCvFisheye,
    /// 6: fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6.
    FullOpenCv,
    /// 7: fx, fy, cx, cy, omega.
    Fov,
    /// 8: f, cx, cy, k.
    SimpleRadialFisheye,
    /// 9: f, cx, cy, k1, k2.
    RadialFisheye,
    /// 10: fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, sx1, sy1.
    ThinPrismFisheye,
    /// 11: fx, fy, cx, cy, k0..k5, p0, p1, s0..s3 (16 parameters).
    RadTanThinPrismFisheye,
    /// 12 (COLMAP 4.x): f, cx, cy, k — the one-parameter division model.
    SimpleDivision,
    /// 13 (COLMAP 4.x): fx, fy, cx, cy, k.
    Division,
    /// 14 (COLMAP 4.x): f, cx, cy — equidistant fisheye without distortion.
    SimpleFisheye,
    /// 15 (COLMAP 4.x): fx, fy, cx, cy — equidistant fisheye without distortion.
    Fisheye,
    /// 16 (COLMAP 4.x): fx, fy, cx, cy, alpha, beta — the enhanced unified camera model.
    Eucm,
    /// 17 (COLMAP 4.x): w, h — a full-sphere equirectangular image (no focal length).
    Equirectangular,
}

impl CameraModel {
    /// Every supported model, in id order.
    pub const ALL: [CameraModel; 18] = [
        CameraModel::SimplePinhole,
        CameraModel::Pinhole,
        CameraModel::SimpleRadial,
        CameraModel::Radial,
        CameraModel::OpenCv,
        CameraModel::OpenCvFisheye,
        CameraModel::FullOpenCv,
        CameraModel::Fov,
        CameraModel::SimpleRadialFisheye,
        CameraModel::RadialFisheye,
        CameraModel::ThinPrismFisheye,
        CameraModel::RadTanThinPrismFisheye,
        CameraModel::SimpleDivision,
        CameraModel::Division,
        CameraModel::SimpleFisheye,
        CameraModel::Fisheye,
        CameraModel::Eucm,
        CameraModel::Equirectangular,
    ];

    /// COLMAP's model id.
    pub fn id(self) -> i32 {
        Self::ALL.iter().position(|m| *m == self).unwrap_or(0) as i32
    }

    /// The model with COLMAP id `id`, if supported.
    pub fn from_id(id: i32) -> Option<Self> {
        usize::try_from(id)
            .ok()
            .and_then(|i| Self::ALL.get(i).copied())
    }

    /// COLMAP's model name.
    pub fn name(self) -> &'static str {
        match self {
            CameraModel::SimplePinhole => "SIMPLE_PINHOLE",
            CameraModel::Pinhole => "PINHOLE",
            CameraModel::SimpleRadial => "SIMPLE_RADIAL",
            CameraModel::Radial => "RADIAL",
            CameraModel::OpenCv => "OPENCV",
            CameraModel::OpenCvFisheye => "OPENCV_FISHEYE",
            CameraModel::FullOpenCv => "FULL_OPENCV",
            CameraModel::Fov => "FOV",
            CameraModel::SimpleRadialFisheye => "SIMPLE_RADIAL_FISHEYE",
            CameraModel::RadialFisheye => "RADIAL_FISHEYE",
            CameraModel::ThinPrismFisheye => "THIN_PRISM_FISHEYE",
            CameraModel::RadTanThinPrismFisheye => "RAD_TAN_THIN_PRISM_FISHEYE",
            CameraModel::SimpleDivision => "SIMPLE_DIVISION",
            CameraModel::Division => "DIVISION",
            CameraModel::SimpleFisheye => "SIMPLE_FISHEYE",
            CameraModel::Fisheye => "FISHEYE",
            CameraModel::Eucm => "EUCM",
            CameraModel::Equirectangular => "EQUIRECTANGULAR",
        }
    }

    /// The model named `name`, if supported.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }

    /// Number of parameters.
    pub fn num_params(self) -> usize {
        use CameraModel::*;
        match self {
            Equirectangular => 2,
            SimplePinhole | SimpleFisheye => 3,
            Pinhole | SimpleRadial | SimpleRadialFisheye | SimpleDivision | Fisheye => 4,
            Radial | Fov | RadialFisheye | Division => 5,
            Eucm => 6,
            OpenCv | OpenCvFisheye => 8,
            FullOpenCv | ThinPrismFisheye => 12,
            RadTanThinPrismFisheye => 16,
        }
    }
}

/// A rigid transform `x_to = R(q) · x_from + t` (COLMAP's `Rigid3d`), quaternion (w, x, y, z).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// Rotation quaternion (w, x, y, z), Hamilton convention.
    pub qvec: [f64; 4],
    /// Translation.
    pub tvec: [f64; 3],
}

impl Pose {
    /// The identity transform.
    pub const IDENTITY: Pose = Pose {
        qvec: [1.0, 0.0, 0.0, 0.0],
        tvec: [0.0, 0.0, 0.0],
    };

    /// The rotation (normalized).
    pub fn rotation(&self) -> UnitQuaternion<f64> {
        let [w, x, y, z] = self.qvec;
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z))
    }

    /// The rotation matrix.
    pub fn rotation_matrix(&self) -> Matrix3<f64> {
        self.rotation().to_rotation_matrix().into_inner()
    }

    /// Applies the transform to a point.
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let v = self.rotation() * Vector3::from(p) + Vector3::from(self.tvec);
        [v.x, v.y, v.z]
    }

    /// `self ∘ other`: first `other`, then `self` (e.g. cam_from_rig ∘ rig_from_world).
    pub fn compose(&self, other: &Pose) -> Pose {
        let r = self.rotation() * other.rotation();
        let t = self.rotation() * Vector3::from(other.tvec) + Vector3::from(self.tvec);
        Pose {
            qvec: [r.w, r.i, r.j, r.k],
            tvec: [t.x, t.y, t.z],
        }
    }

    /// The camera centre in world coordinates for a camera-from-world pose: −Rᵀt.
    pub fn center(&self) -> [f64; 3] {
        let c = -(self.rotation().inverse() * Vector3::from(self.tvec));
        [c.x, c.y, c.z]
    }
}

/// A camera (intrinsics).
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    /// Camera id.
    pub camera_id: u32,
    /// Model.
    pub model: CameraModel,
    /// Image width, pixels.
    pub width: u64,
    /// Image height, pixels.
    pub height: u64,
    /// Parameters in COLMAP order (`model.num_params()` of them).
    pub params: Vec<f64>,
}

/// A 2D observation of an image.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Point2D {
    /// Pixel position, COLMAP convention (top-left pixel centre at (0.5, 0.5)).
    pub xy: [f64; 2],
    /// The 3D point it observes, if any.
    pub point3d_id: Option<u64>,
}

/// A registered image.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    /// Image id.
    pub image_id: u32,
    /// Camera-from-world pose as stored in `images.bin` / `images.txt`.
    pub cam_from_world: Pose,
    /// Camera id.
    pub camera_id: u32,
    /// File name relative to the image directory.
    pub name: String,
    /// 2D points.
    pub points2d: Vec<Point2D>,
}

/// One observation of a 3D point.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TrackElement {
    /// Observing image.
    pub image_id: u32,
    /// Index into that image's `points2d`.
    pub point2d_idx: u32,
}

/// A sparse 3D point.
#[derive(Clone, Debug, PartialEq)]
pub struct Point3D {
    /// Point id.
    pub point3d_id: u64,
    /// Position.
    pub xyz: [f64; 3],
    /// Colour.
    pub rgb: [u8; 3],
    /// Mean reprojection error.
    pub error: f64,
    /// Observations.
    pub track: Vec<TrackElement>,
}

/// A sensor of a rig (`sensor_type` 0 = camera, 1 = IMU).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct SensorId {
    /// Sensor type (COLMAP `SensorType`: CAMERA = 0, IMU = 1).
    pub sensor_type: i32,
    /// Sensor id (the camera id for cameras).
    pub id: u32,
}

/// A rig (COLMAP ≥ 3.12): a reference sensor and the other sensors' poses relative to it.
#[derive(Clone, Debug, PartialEq)]
pub struct Rig {
    /// Rig id.
    pub rig_id: u32,
    /// The reference sensor (its sensor_from_rig is the identity); `None` for an empty rig.
    pub ref_sensor: Option<SensorId>,
    /// Non-reference sensors with their sensor_from_rig pose, if known.
    pub sensors: Vec<(SensorId, Option<Pose>)>,
}

/// A frame (COLMAP ≥ 3.12): one rig pose and the data captured at it.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Frame id.
    pub frame_id: u32,
    /// Rig id.
    pub rig_id: u32,
    /// Rig-from-world pose.
    pub rig_from_world: Pose,
    /// Data: (sensor, data id — the image id for cameras).
    pub data: Vec<(SensorId, u64)>,
}

/// A sparse reconstruction.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Reconstruction {
    /// Cameras by id.
    pub cameras: BTreeMap<u32, Camera>,
    /// Images by id.
    pub images: BTreeMap<u32, Image>,
    /// Image ids in the record order of the images file (the order `fused.ply.vis` indexes).
    pub image_order: Vec<u32>,
    /// 3D points by id.
    pub points3d: BTreeMap<u64, Point3D>,
    /// Rigs by id (empty for models written before COLMAP 3.12).
    pub rigs: BTreeMap<u32, Rig>,
    /// Frames by id (empty for models written before COLMAP 3.12).
    pub frames: BTreeMap<u32, Frame>,
}
