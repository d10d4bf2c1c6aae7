//! Camera models: `Camera::project` against the formulas written out independently here (from
//! COLMAP's `sensor/models.h` and the papers it cites), hand-computed values, the rejection
//! rules, and `unproject` as the inverse of `project`.

use porepatch::colmap::{Camera, CameraModel};

fn camera(model: CameraModel, params: &[f64]) -> Camera {
    Camera {
        camera_id: 1,
        model,
        width: 640,
        height: 480,
        params: params.to_vec(),
    }
}

/// Points in front of the camera, near the axis and towards the corners.
const POINTS: [[f64; 3]; 5] = [
    [0.0, 0.0, 2.0],
    [0.3, -0.2, 2.0],
    [-0.5, 0.4, 1.5],
    [1.0, 0.7, 3.0],
    [-0.02, 0.01, 1.0],
];

/// The textbook form of every model, for comparison: normalized coordinates in, pixels out.
fn reference(model: CameraModel, p: &[f64], x: f64, y: f64, z: f64) -> [f64; 2] {
    use CameraModel::*;
    let (a, b) = (x / z, y / z);
    let r2 = a * a + b * b;
    let r = r2.sqrt();
    // Equidistant fisheye angle, scaled coordinates.
    let theta = r.atan();
    let (fa, fb) = if r > f64::EPSILON {
        (a * theta / r, b * theta / r)
    } else {
        (a, b)
    };
    match model {
        SimpleDivision | Division => {
            // Fitzgibbon's division model: the undistorted point is x_d / (1 + k·|x_d|²), so
            // the distorted radius solves k·r_u·r_d² − r_d + r_u = 0 (the root that tends to
            // r_u as k → 0).
            let (f, g, cx, cy, k) = if model == SimpleDivision {
                (p[0], p[0], p[1], p[2], p[3])
            } else {
                (p[0], p[1], p[2], p[3], p[4])
            };
            let s = if r == 0.0 || k == 0.0 {
                1.0
            } else {
                (1.0 - (1.0 - 4.0 * k * r2).sqrt()) / (2.0 * k * r2)
            };
            [f * a * s + cx, g * b * s + cy]
        }
        SimpleFisheye => [p[0] * fa + p[1], p[0] * fb + p[2]],
        Fisheye => [p[0] * fa + p[2], p[1] * fb + p[3]],
        Eucm => {
            // Khomutenko, Garcia & Martinet (2016): d = √(β(x² + y²) + z²),
            // m = (x, y) / (α·d + (1 − α)·z).
            let (alpha, beta) = (p[4], p[5]);
            let d = (beta * (x * x + y * y) + z * z).sqrt();
            let m = alpha * d + (1.0 - alpha) * z;
            [p[0] * x / m + p[2], p[1] * y / m + p[3]]
        }
        Equirectangular => {
            // Longitude from +z towards +x, latitude up (−y), over the full image.
            let n = (x * x + y * y + z * z).sqrt();
            let lon = x.atan2(z);
            let lat = (-y / n).asin();
            let pi = std::f64::consts::PI;
            [p[0] * (lon / (2.0 * pi) + 0.5), p[1] * (0.5 - lat / pi)]
        }
        SimplePinhole => [p[0] * a + p[1], p[0] * b + p[2]],
        Pinhole => [p[0] * a + p[2], p[1] * b + p[3]],
        SimpleRadial => {
            let s = 1.0 + p[3] * r2;
            [p[0] * a * s + p[1], p[0] * b * s + p[2]]
        }
        Radial => {
            let s = 1.0 + p[3] * r2 + p[4] * r2.powi(2);
            [p[0] * a * s + p[1], p[0] * b * s + p[2]]
        }
        OpenCv => {
            let (k1, k2, p1, p2) = (p[4], p[5], p[6], p[7]);
            let s = 1.0 + k1 * r2 + k2 * r2.powi(2);
            let xd = a * s + 2.0 * p1 * a * b + p2 * (r2 + 2.0 * a * a);
            let yd = b * s + p1 * (r2 + 2.0 * b * b) + 2.0 * p2 * a * b;
            [p[0] * xd + p[2], p[1] * yd + p[3]]
        }
        FullOpenCv => {
            let (k1, k2, p1, p2, k3, k4, k5, k6) =
                (p[4], p[5], p[6], p[7], p[8], p[9], p[10], p[11]);
            let s = (1.0 + k1 * r2 + k2 * r2.powi(2) + k3 * r2.powi(3))
                / (1.0 + k4 * r2 + k5 * r2.powi(2) + k6 * r2.powi(3));
            let xd = a * s + 2.0 * p1 * a * b + p2 * (r2 + 2.0 * a * a);
            let yd = b * s + p1 * (r2 + 2.0 * b * b) + 2.0 * p2 * a * b;
            [p[0] * xd + p[2], p[1] * yd + p[3]]
        }
        OpenCvFisheye => {
            // OpenCV fisheye: θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸), direction of (a, b).
            let t2 = fa * fa + fb * fb;
            let s = 1.0 + p[4] * t2 + p[5] * t2.powi(2) + p[6] * t2.powi(3) + p[7] * t2.powi(4);
            [p[0] * fa * s + p[2], p[1] * fb * s + p[3]]
        }
        SimpleRadialFisheye => {
            let t2 = fa * fa + fb * fb;
            let s = 1.0 + p[3] * t2;
            [p[0] * fa * s + p[1], p[0] * fb * s + p[2]]
        }
        RadialFisheye => {
            let t2 = fa * fa + fb * fb;
            let s = 1.0 + p[3] * t2 + p[4] * t2.powi(2);
            [p[0] * fa * s + p[1], p[0] * fb * s + p[2]]
        }
        ThinPrismFisheye => {
            let (k1, k2, p1, p2, k3, k4, sx1, sy1) =
                (p[4], p[5], p[6], p[7], p[8], p[9], p[10], p[11]);
            let t2 = fa * fa + fb * fb;
            let s = 1.0 + k1 * t2 + k2 * t2.powi(2) + k3 * t2.powi(3) + k4 * t2.powi(4);
            let xd = fa * s + 2.0 * p1 * fa * fb + p2 * (t2 + 2.0 * fa * fa) + sx1 * t2;
            let yd = fb * s + p1 * (t2 + 2.0 * fb * fb) + 2.0 * p2 * fa * fb + sy1 * t2;
            [p[0] * xd + p[2], p[1] * yd + p[3]]
        }
        RadTanThinPrismFisheye => {
            // Aria "Fisheye624": radial in θ up to θ¹², then tangential and thin prism terms
            // on the radially distorted point.
            let t2 = fa * fa + fb * fb;
            let s: f64 = 1.0
                + (0..6)
                    .map(|i| p[4 + i] * t2.powi(i as i32 + 1))
                    .sum::<f64>();
            let (u, v) = (fa * s, fb * s);
            let q2 = u * u + v * v;
            let (p0, p1) = (p[10], p[11]);
            let (s0, s1, s2, s3) = (p[12], p[13], p[14], p[15]);
            let xd = u + 2.0 * p1 * u * v + p0 * (q2 + 2.0 * u * u) + s0 * q2 + s1 * q2 * q2;
            let yd = v + 2.0 * p0 * u * v + p1 * (q2 + 2.0 * v * v) + s2 * q2 + s3 * q2 * q2;
            [p[0] * xd + p[2], p[1] * yd + p[3]]
        }
        Fov => {
            // Devernay & Faugeras: r_d = atan(2 r tan(ω/2)) / ω (for ω and r not tiny).
            let w = p[4];
            let s = if r > 1e-2 {
                (2.0 * r * (w / 2.0).tan()).atan() / (w * r)
            } else {
                1.0
            };
            [p[0] * a * s + p[2], p[1] * b * s + p[3]]
        }
    }
}

fn params(model: CameraModel) -> Vec<f64> {
    use CameraModel::*;
    match model {
        SimplePinhole => vec![500.0, 320.0, 240.0],
        Pinhole => vec![500.0, 520.0, 320.0, 240.0],
        SimpleDivision => vec![500.0, 320.0, 240.0, -0.08],
        Division => vec![500.0, 520.0, 320.0, 240.0, 0.05],
        SimpleFisheye => vec![500.0, 320.0, 240.0],
        Fisheye => vec![500.0, 520.0, 320.0, 240.0],
        Eucm => vec![500.0, 520.0, 320.0, 240.0, 0.6, 1.1],
        Equirectangular => vec![640.0, 480.0],
        SimpleRadial => vec![500.0, 320.0, 240.0, -0.05],
        Radial => vec![500.0, 320.0, 240.0, -0.05, 0.01],
        OpenCv => vec![500.0, 520.0, 320.0, 240.0, -0.05, 0.01, 0.002, -0.001],
        OpenCvFisheye => vec![500.0, 520.0, 320.0, 240.0, 0.05, -0.01, 0.002, -0.001],
        FullOpenCv => vec![
            500.0, 520.0, 320.0, 240.0, -0.05, 0.01, 0.002, -0.001, 0.003, 0.02, -0.004, 0.001,
        ],
        Fov => vec![500.0, 520.0, 320.0, 240.0, 0.9],
        SimpleRadialFisheye => vec![500.0, 320.0, 240.0, 0.04],
        RadialFisheye => vec![500.0, 320.0, 240.0, 0.04, -0.01],
        ThinPrismFisheye => vec![
            500.0, 520.0, 320.0, 240.0, 0.05, -0.01, 0.002, -0.001, 0.003, -0.0005, 0.001, -0.002,
        ],
        RadTanThinPrismFisheye => vec![
            500.0, 520.0, 320.0, 240.0, 0.05, -0.01, 0.003, -0.001, 0.0005, -0.0001, 0.002, -0.001,
            0.001, -0.0005, -0.002, 0.0003,
        ],
    }
}

#[test]
fn model_table_matches_colmap() {
    let expected = [
        ("SIMPLE_PINHOLE", 3),
        ("PINHOLE", 4),
        ("SIMPLE_RADIAL", 4),
        ("RADIAL", 5),
        ("OPENCV", 8),
        ("OPENCV_FISHEYE", 8),
        ("FULL_OPENCV", 12),
        ("FOV", 5),
        ("SIMPLE_RADIAL_FISHEYE", 4),
        ("RADIAL_FISHEYE", 5),
        ("THIN_PRISM_FISHEYE", 12),
        ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
        ("SIMPLE_DIVISION", 4),
        ("DIVISION", 5),
        ("SIMPLE_FISHEYE", 3),
        ("FISHEYE", 4),
        ("EUCM", 6),
        ("EQUIRECTANGULAR", 2),
    ];
    for (id, (name, n)) in expected.iter().enumerate() {
        let m = CameraModel::from_id(id as i32).unwrap();
        assert_eq!((m.name(), m.num_params(), m.id()), (*name, *n, id as i32));
        assert_eq!(CameraModel::from_name(name), Some(m));
        assert_eq!(params(m).len(), *n, "{name}");
    }
    assert_eq!(CameraModel::from_id(18), None);
    assert_eq!(CameraModel::from_id(-1), None);
}

#[test]
fn every_model_matches_its_formula() {
    for model in CameraModel::ALL {
        let p = params(model);
        let cam = camera(model, &p);
        for pt in POINTS {
            let got = cam
                .project(pt)
                .unwrap_or_else(|| panic!("{model:?} {pt:?}"));
            let want = reference(model, &p, pt[0], pt[1], pt[2]);
            for k in 0..2 {
                assert!(
                    (got[k] - want[k]).abs() < 1e-9,
                    "{}: {pt:?}: got {got:?}, formula {want:?}",
                    model.name()
                );
            }
        }
    }
}

#[test]
fn hand_computed_values() {
    // u = 0.3/2 = 0.15, v = -0.1.
    let pt = [0.3, -0.2, 2.0];
    let sp = camera(CameraModel::SimplePinhole, &[500.0, 320.0, 240.0]);
    assert_eq!(sp.project(pt), Some([395.0, 190.0]));
    let ph = camera(CameraModel::Pinhole, &[500.0, 520.0, 320.0, 240.0]);
    assert_eq!(ph.project(pt), Some([395.0, 188.0]));
    // r² = 0.0325; k = 0.1: scale 1.00325.
    let sr = camera(CameraModel::SimpleRadial, &[500.0, 320.0, 240.0, 0.1]);
    let got = sr.project(pt).unwrap();
    assert!((got[0] - (320.0 + 500.0 * 0.15 * 1.00325)).abs() < 1e-12);
    assert!((got[1] - (240.0 - 500.0 * 0.1 * 1.00325)).abs() < 1e-12);
    // On the axis every model maps to the principal point.
    for model in CameraModel::ALL {
        let p = params(model);
        let c = camera(model, &p).project([0.0, 0.0, 3.0]).unwrap();
        let single_focal = matches!(
            model,
            CameraModel::SimplePinhole
                | CameraModel::SimpleRadial
                | CameraModel::Radial
                | CameraModel::SimpleRadialFisheye
                | CameraModel::RadialFisheye
                | CameraModel::SimpleDivision
                | CameraModel::SimpleFisheye
        );
        let (cx, cy) = if model == CameraModel::Equirectangular {
            // The forward axis is the image centre.
            (p[0] / 2.0, p[1] / 2.0)
        } else if single_focal {
            (p[1], p[2])
        } else {
            (p[2], p[3])
        };
        assert!(
            (c[0] - cx).abs() < 1e-12 && (c[1] - cy).abs() < 1e-12,
            "{model:?}"
        );
    }
}

#[test]
fn fov_small_omega_and_small_radius_branches() {
    // omega² < 1e-4: factor ≈ 1 (Taylor branch), so FOV ≈ PINHOLE.
    let fov = camera(CameraModel::Fov, &[500.0, 500.0, 320.0, 240.0, 1e-3]);
    let pin = camera(CameraModel::Pinhole, &[500.0, 500.0, 320.0, 240.0]);
    let (a, b) = (
        fov.project([0.3, -0.2, 2.0]).unwrap(),
        pin.project([0.3, -0.2, 2.0]).unwrap(),
    );
    assert!((a[0] - b[0]).abs() < 1e-3 && (a[1] - b[1]).abs() < 1e-3);
    // radius² < 1e-4 with a real omega: the Taylor branch is continuous with the exact one.
    let fov = camera(CameraModel::Fov, &[500.0, 500.0, 320.0, 240.0, 0.9]);
    let inside = fov.project([0.0099, 0.0, 1.0]).unwrap();
    let outside = fov.project([0.0101, 0.0, 1.0]).unwrap();
    assert!((outside[0] - inside[0]) > 0.0 && (outside[0] - inside[0]) < 0.2);
}

#[test]
fn rejects_points_at_or_behind_the_camera_and_bad_parameters() {
    for model in CameraModel::ALL {
        let cam = camera(model, &params(model));
        let mut short = cam.clone();
        short.params.pop();
        assert_eq!(short.project([0.1, 0.1, 1.0]), None, "{model:?}");
        assert_eq!(short.unproject([10.0, 10.0]), None);
        if model == CameraModel::Equirectangular {
            continue; // Sees every direction: its_own_rules below.
        }
        for w in [0.0, -1.0, f64::EPSILON / 2.0, f64::NAN, -f64::INFINITY] {
            assert_eq!(cam.project([0.1, 0.1, w]), None, "{model:?} w={w}");
        }
        // Just in front of the camera, in a direction every model images (a division model
        // with k > 0 has no image for rays far off-axis, like [0.1, 0.1, ε]).
        let e = f64::EPSILON;
        assert!(cam.project([0.1 * e, 0.1 * e, e]).is_some(), "{model:?}");
        assert_eq!(cam.project([f64::NAN, 0.1, 1.0]), None);
    }
}

#[test]
fn newer_models_follow_their_own_rules() {
    use CameraModel::*;
    // EQUIRECTANGULAR sees the whole sphere: behind the camera is the image's left/right edge,
    // straight up is the top row; only the zero direction fails; lifting works only forwards.
    let eq = camera(Equirectangular, &params(Equirectangular));
    let back = eq.project([0.0, 0.0, -1.0]).unwrap();
    assert!((back[0] - 640.0).abs() < 1e-9 && (back[1] - 240.0).abs() < 1e-9);
    let up = eq.project([0.0, -1.0, 0.0]).unwrap();
    assert!(up[1].abs() < 1e-9);
    assert_eq!(eq.project([0.0, 0.0, 0.0]), None);
    assert_eq!(eq.unproject(back), None);
    // A strongly barrel-distorted division camera has no projection for wide rays (negative
    // discriminant), and an EUCM with α = 1 rejects the rays its denominator cannot carry.
    let div = camera(Division, &[500.0, 500.0, 320.0, 240.0, 2.0]);
    assert!(div.project([0.1, 0.0, 1.0]).is_some());
    assert_eq!(div.project([1.0, 0.0, 1.0]), None);
    let eucm = camera(Eucm, &[500.0, 500.0, 320.0, 240.0, 1.0, 1.0]);
    assert_eq!(eucm.unproject([320.0 + 500.0 * 1.5, 240.0]), None);
}

#[test]
fn unproject_inverts_project() {
    for model in CameraModel::ALL {
        let cam = camera(model, &params(model));
        for pt in POINTS {
            let xy = cam.project(pt).unwrap();
            let ray = cam
                .unproject(xy)
                .unwrap_or_else(|| panic!("{model:?} {xy:?}"));
            assert_eq!(ray[2], 1.0);
            let (u, v) = (pt[0] / pt[2], pt[1] / pt[2]);
            assert!(
                (ray[0] - u).abs() < 1e-8 && (ray[1] - v).abs() < 1e-8,
                "{}: {pt:?} -> {xy:?} -> {ray:?}",
                model.name()
            );
            let again = cam.project(ray).unwrap();
            assert!((again[0] - xy[0]).abs() < 1e-6 && (again[1] - xy[1]).abs() < 1e-6);
        }
    }
}
