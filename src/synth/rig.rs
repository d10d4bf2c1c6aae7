//! The camera rig: PINHOLE cameras on an arc in front of the face, like NeRsemble's 16
//! (yaw −40°…+40°, a little pitch variation, ~0.7 m from the face), each framing the face so
//! that the skin is sampled at pore scale.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::colmap::{Camera, CameraModel, Pose};
use crate::rng::SplitMix64;

use super::noise::uniform;

/// Radius of the camera arc around `ARC_CENTRE`, metres.
const ARC_RADIUS: f64 = 0.75;
/// Centre of the arc (the head centre, slightly below the eyes).
const ARC_CENTRE: [f64; 3] = [0.0, 0.01, 0.0];
/// The point every camera looks at (between the face and the head centre).
const TARGET: [f64; 3] = [0.0, 0.012, -0.05];
/// The field every camera covers at the target's distance: width × height, metres. A face
/// crop, as in the real rig: enough for forehead to chin.
const FIELD: [f64; 2] = [0.13, 0.175];
/// The skin is about this much nearer than the target (cheeks and nose at z ≈ −0.09…−0.12).
const SKIN_OFFSET: f64 = 0.045;
/// Half the arc's yaw span, degrees.
const YAW_SPAN: f64 = 40.0;
/// Pitch steps of the three camera rows, degrees.
const PITCH_ROWS: [f64; 3] = [0.0, 4.0, -4.0];

/// One camera of the rig: intrinsics, the exact pose written to the sparse model, and the
/// projection the renderer and the ground truth share.
#[derive(Clone, Debug)]
pub struct SynthCamera {
    /// COLMAP image id (and camera id): 1-based position on the arc.
    pub image_id: u32,
    /// Image file name (`cam_01.png` …).
    pub name: String,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// PINHOLE parameters `fx, fy, cx, cy` (COLMAP pixel convention).
    pub params: [f64; 4],
    /// Camera-from-world pose exactly as written to `images.bin`.
    pub cam_from_world: Pose,
    rot: Matrix3<f64>,
    trans: Vector3<f64>,
    center: Vector3<f64>,
}

impl SynthCamera {
    /// Projects a world point to COLMAP pixel coordinates (top-left pixel centre at
    /// (0.5, 0.5)); `None` behind the camera. May fall outside the image.
    pub fn project(&self, xyz: [f64; 3]) -> Option<[f64; 2]> {
        let p = self.to_camera(xyz);
        if p.z.is_nan() || p.z <= 1e-9 {
            return None;
        }
        let [fx, fy, cx, cy] = self.params;
        Some([fx * p.x / p.z + cx, fy * p.y / p.z + cy])
    }

    /// The camera centre in world coordinates.
    pub fn center(&self) -> [f64; 3] {
        [self.center.x, self.center.y, self.center.z]
    }

    /// The COLMAP camera record (camera id = image id).
    pub(crate) fn colmap_camera(&self) -> Camera {
        Camera {
            camera_id: self.image_id,
            model: CameraModel::Pinhole,
            width: u64::from(self.width),
            height: u64::from(self.height),
            params: self.params.to_vec(),
        }
    }

    /// A world point in camera coordinates (`z` = depth).
    #[inline]
    pub(crate) fn to_camera(&self, xyz: [f64; 3]) -> Vector3<f64> {
        self.rot * Vector3::from(xyz) + self.trans
    }

    /// The centre as a vector.
    #[inline]
    pub(crate) fn centre_v(&self) -> Vector3<f64> {
        self.center
    }

    /// The world direction `w` of the ray through pixel position `(sx, sy)`, scaled so that
    /// `centre + z·w` has camera depth `z`.
    #[inline]
    pub(crate) fn ray(&self, sx: f64, sy: f64) -> Vector3<f64> {
        let [fx, fy, cx, cy] = self.params;
        self.rot
            .tr_mul(&Vector3::new((sx - cx) / fx, (sy - cy) / fy, 1.0))
    }
}

/// The focal length that frames `FIELD` at `distance` in a `width × height` image.
fn focal(width: u32, height: u32, distance: f64) -> f64 {
    (f64::from(width) / FIELD[0]).min(f64::from(height) / FIELD[1]) * distance
}

/// The nominal pixel footprint on the skin (metres per pixel) at this resolution: the unit
/// the skin texture is drawn in, so pores are 1–4 px whatever the resolution.
pub(crate) fn footprint(width: u32, height: u32) -> f64 {
    let distance = ARC_RADIUS + TARGET[2] - ARC_CENTRE[2];
    (distance - SKIN_OFFSET) / focal(width, height, distance)
}

/// Builds the rig for one subject: the nominal arc plus a small per-subject calibration
/// jitter (as if the rig were recalibrated between sessions).
pub(crate) fn build_rig(
    count: usize,
    width: u32,
    height: u32,
    rng: &mut SplitMix64,
) -> Vec<SynthCamera> {
    let frontal = (count - 1) / 2;
    (0..count)
        .map(|i| {
            let t = if count > 1 {
                i as f64 / (count - 1) as f64
            } else {
                0.5
            };
            let yaw = (-YAW_SPAN + 2.0 * YAW_SPAN * t + uniform(rng, -0.6, 0.6)).to_radians();
            let row = (i as i64 - frontal as i64).rem_euclid(3) as usize;
            let pitch = (PITCH_ROWS[row] + uniform(rng, -0.4, 0.4)).to_radians();
            let roll = uniform(rng, -0.8, 0.8).to_radians();
            let dist = ARC_RADIUS + uniform(rng, -0.02, 0.02);
            let centre = Vector3::from(ARC_CENTRE)
                + dist
                    * Vector3::new(
                        yaw.sin() * pitch.cos(),
                        -pitch.sin(),
                        -yaw.cos() * pitch.cos(),
                    );
            let target = Vector3::from(TARGET)
                + Vector3::new(
                    uniform(rng, -0.003, 0.003),
                    uniform(rng, -0.003, 0.003),
                    0.0,
                );
            // Camera axes: z towards the target, x = down × z (image right), y = z × x (down).
            let z = (target - centre).normalize();
            let x = Vector3::new(0.0, 1.0, 0.0).cross(&z).normalize();
            let y = z.cross(&x);
            let (xr, yr) = (
                roll.cos() * x + roll.sin() * y,
                -roll.sin() * x + roll.cos() * y,
            );
            let r = Matrix3::from_rows(&[xr.transpose(), yr.transpose(), z.transpose()]);
            let mut q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
            if q.w < 0.0 {
                q = UnitQuaternion::new_unchecked(-q.into_inner());
            }
            // Everything downstream uses the rotation *of the stored quaternion*, so the written
            // model and the rendered images agree to the last bit a reader can see.
            let qvec = [q.w, q.i, q.j, q.k];
            let rot = Pose {
                qvec,
                tvec: [0.0; 3],
            }
            .rotation_matrix();
            let trans = -(rot * centre);
            let pose = Pose {
                qvec,
                tvec: [trans.x, trans.y, trans.z],
            };
            let f = focal(width, height, (target - centre).norm()) * uniform(rng, 0.99, 1.01);
            let params = [
                f,
                f * uniform(rng, 0.998, 1.002),
                f64::from(width) * (0.5 + uniform(rng, -0.01, 0.01)),
                f64::from(height) * (0.5 + uniform(rng, -0.01, 0.01)),
            ];
            let center = -(rot.transpose() * trans);
            SynthCamera {
                image_id: i as u32 + 1,
                name: format!("cam_{:02}.png", i + 1),
                width,
                height,
                params,
                cam_from_world: pose,
                rot,
                trans,
                center,
            }
        })
        .collect()
}

/// The index of the frontal camera among `count` (the middle one, `cam_08` of 16).
pub(crate) fn frontal_index(count: usize) -> usize {
    (count - 1) / 2
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cameras_look_at_the_face() {
        let rig = build_rig(16, 480, 640, &mut SplitMix64::new(3));
        assert_eq!(rig[7].name, "cam_08.png");
        for cam in &rig {
            let [x, y] = cam.project(TARGET).unwrap();
            assert!(
                (x - 240.0).abs() < 40.0 && (y - 320.0).abs() < 40.0,
                "{} {x} {y}",
                cam.name
            );
            let c = cam.center();
            let d = (c[0] * c[0] + (c[1] - 0.01) * (c[1] - 0.01) + c[2] * c[2]).sqrt();
            assert!((0.7..0.8).contains(&d));
            // The ray through a projection passes through the point.
            let p = [0.01, 0.02, -0.09];
            let [sx, sy] = cam.project(p).unwrap();
            let z = cam.to_camera(p).z;
            let back = cam.centre_v() + z * cam.ray(sx, sy);
            assert!((back - Vector3::from(p)).norm() < 1e-12);
        }
        let p = footprint(480, 640);
        assert!((2.5e-4..3.5e-4).contains(&p), "{p}");
    }
}
