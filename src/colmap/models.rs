//! Camera models: projection (camera frame → pixels) with COLMAP's exact formulas
//! (`sensor/models.h`, `ImgFromCam`), and unprojection (pixels → normalized camera plane,
//! `CamFromImg`) by COLMAP's trust-region Newton iteration for the distorted models.
//!
//! Pixel convention as COLMAP: the centre of the top-left pixel is (0.5, 0.5).
//!
//! One rule is porepatch's own: a point at or behind the camera (`w < ε`) never projects, for
//! every model but EQUIRECTANGULAR (which sees the whole sphere). COLMAP applies it to every
//! perspective model except the two division models, whose closed form would otherwise map
//! some points behind the camera to pixels; in front of the camera the results are COLMAP's.

use super::{Camera, CameraModel};

/// COLMAP's threshold on the depth `w` (`std::numeric_limits<double>::epsilon()`): points with
/// `w < EPS` do not project.
const EPS: f64 = f64::EPSILON;

/// The additive distortion `(du, dv)` of a normalized (or, for fisheye models, equidistant)
/// point, for the models COLMAP undistorts iteratively. `extra` holds the model's extra
/// parameters (those after focal length and principal point).
fn distortion(model: CameraModel, extra: &[f64], u: f64, v: f64) -> Option<(f64, f64)> {
    use CameraModel::*;
    Some(match (model, extra) {
        (SimpleRadial, &[k]) => {
            let r2 = u * u + v * v;
            let radial = k * r2;
            (u * radial, v * radial)
        }
        (Radial, &[k1, k2]) => {
            let r2 = u * u + v * v;
            let radial = k1 * r2 + k2 * r2 * r2;
            (u * radial, v * radial)
        }
        (OpenCv, &[k1, k2, p1, p2]) => {
            let (u2, uv, v2) = (u * u, u * v, v * v);
            let r2 = u2 + v2;
            let radial = k1 * r2 + k2 * r2 * r2;
            (
                u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2),
                v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v2),
            )
        }
        (OpenCvFisheye, &[k1, k2, k3, k4]) => {
            let t2 = u * u + v * v;
            let t4 = t2 * t2;
            let t6 = t4 * t2;
            let t8 = t4 * t4;
            let radial = k1 * t2 + k2 * t4 + k3 * t6 + k4 * t8;
            (u * radial, v * radial)
        }
        (FullOpenCv, &[k1, k2, p1, p2, k3, k4, k5, k6]) => {
            let (u2, uv, v2) = (u * u, u * v, v * v);
            let r2 = u2 + v2;
            let r4 = r2 * r2;
            let r6 = r4 * r2;
            let radial = (1.0 + k1 * r2 + k2 * r4 + k3 * r6) / (1.0 + k4 * r2 + k5 * r4 + k6 * r6);
            (
                u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2) - u,
                v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v2) - v,
            )
        }
        // Equidistant fisheye without distortion (COLMAP 4.x).
        (SimpleFisheye | Fisheye, &[]) => (0.0, 0.0),
        (SimpleRadialFisheye, &[k]) => {
            let radial = k * (u * u + v * v);
            (u * radial, v * radial)
        }
        (RadialFisheye, &[k1, k2]) => {
            let t2 = u * u + v * v;
            let radial = k1 * t2 + k2 * t2 * t2;
            (u * radial, v * radial)
        }
        (ThinPrismFisheye, &[k1, k2, p1, p2, k3, k4, sx1, sy1]) => {
            let (u2, uv, v2) = (u * u, u * v, v * v);
            let r2 = u2 + v2;
            let r4 = r2 * r2;
            let r6 = r4 * r2;
            let r8 = r6 * r2;
            let radial = k1 * r2 + k2 * r4 + k3 * r6 + k4 * r8;
            (
                u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2) + sx1 * r2,
                v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v2) + sy1 * r2,
            )
        }
        (RadTanThinPrismFisheye, &[k0, k1, k2, k3, k4, k5, p0, p1, s0, s1, s2, s3]) => {
            let t2 = u * u + v * v;
            let mut th_radial = 1.0;
            let mut power = 1.0;
            for k in [k0, k1, k2, k3, k4, k5] {
                power *= t2;
                th_radial += k * power;
            }
            let x = th_radial * u;
            let y = th_radial * v;
            let (x2, y2, xy) = (x * x, y * y, x * y);
            let r2 = x2 + y2;
            let r4 = r2 * r2;
            let dx_tang = 2.0 * p1 * xy + p0 * (r2 + 2.0 * x2);
            let dy_tang = 2.0 * p0 * xy + p1 * (r2 + 2.0 * y2);
            let dx_tp = s0 * r2 + s1 * r4;
            let dy_tp = s2 * r2 + s3 * r4;
            (x + dx_tang + dx_tp - u, y + dy_tang + dy_tp - v)
        }
        _ => return None,
    })
}

/// COLMAP's FOV model: the distorted normalized point (not a delta).
fn fov_distort(omega: f64, u: f64, v: f64) -> (f64, f64) {
    const K_EPSILON: f64 = 1e-4;
    let radius2 = u * u + v * v;
    let omega2 = omega * omega;
    let factor = if omega2 < K_EPSILON {
        (omega2 * radius2) / 3.0 - omega2 / 12.0 + 1.0
    } else if radius2 < K_EPSILON {
        let tan_half_omega = (omega / 2.0).tan();
        (-2.0 * tan_half_omega * (4.0 * radius2 * tan_half_omega * tan_half_omega - 3.0))
            / (3.0 * omega)
    } else {
        let radius = radius2.sqrt();
        let numerator = (radius * 2.0 * (omega / 2.0).tan()).atan();
        numerator / (radius * omega)
    };
    (u * factor, v * factor)
}

/// COLMAP's FOV undistortion (closed form).
fn fov_undistort(omega: f64, u: f64, v: f64) -> (f64, f64) {
    const K_EPSILON: f64 = 1e-4;
    let radius2 = u * u + v * v;
    let omega2 = omega * omega;
    let factor = if omega2 < K_EPSILON {
        (omega2 * radius2) / 3.0 - omega2 / 12.0 + 1.0
    } else if radius2 < K_EPSILON {
        (omega * (omega * omega * radius2 + 3.0)) / (6.0 * (omega / 2.0).tan())
    } else {
        let radius = radius2.sqrt();
        (radius * omega).tan() / (radius * 2.0 * (omega / 2.0).tan())
    };
    (u * factor, v * factor)
}

/// Normalized point → equidistant fisheye coordinates (`FisheyeFromNormal`).
fn fisheye_from_normal(u: f64, v: f64) -> (f64, f64) {
    let r = (u * u + v * v).sqrt();
    if r > EPS {
        let theta = r.atan();
        (u * theta / r, v * theta / r)
    } else {
        (u, v)
    }
}

/// Equidistant fisheye coordinates → normalized point (`NormalFromFisheye`).
fn normal_from_fisheye(uu: f64, vv: f64) -> (f64, f64) {
    let theta = (uu * uu + vv * vv).sqrt();
    let theta_cos_theta = theta * theta.cos();
    if theta_cos_theta > EPS {
        let scale = theta.sin() / theta_cos_theta;
        (uu * scale, vv * scale)
    } else {
        (uu, vv)
    }
}

/// COLMAP's `IterativeUndistortion`: solves `x + d(x) = x0` by trust-region Newton steps (100
/// iterations at most, stop when the squared step is below 1e-10). COLMAP takes the Jacobian
/// by automatic differentiation; this takes it by central differences, which converges to the
/// same root.
fn iterative_undistortion(model: CameraModel, extra: &[f64], u: f64, v: f64) -> Option<(f64, f64)> {
    const ITERATIONS: usize = 100;
    const MIN_STEP_SQUARED_NORM: f64 = 1e-10;
    const REL_STEP_RADIUS: f64 = 0.1;
    const STEP_RADIUS: f64 = 0.1;
    let x0 = [u, v];
    let mut x = [u, v];
    for _ in 0..ITERATIONS {
        let (du, dv) = distortion(model, extra, x[0], x[1])?;
        let h = 1e-7 * (1.0 + x[0].abs().max(x[1].abs()));
        let (au, av) = distortion(model, extra, x[0] + h, x[1])?;
        let (bu, bv) = distortion(model, extra, x[0] - h, x[1])?;
        let (cu, cv) = distortion(model, extra, x[0], x[1] + h)?;
        let (eu, ev) = distortion(model, extra, x[0], x[1] - h)?;
        let j00 = (au - bu) / (2.0 * h) + 1.0;
        let j10 = (av - bv) / (2.0 * h);
        let j01 = (cu - eu) / (2.0 * h);
        let j11 = (cv - ev) / (2.0 * h) + 1.0;
        let det = j00 * j11 - j01 * j10;
        if !det.is_finite() || det == 0.0 {
            return None;
        }
        let r0 = x[0] + du - x0[0];
        let r1 = x[1] + dv - x0[1];
        let mut step = [(j11 * r0 - j01 * r1) / det, (j00 * r1 - j10 * r0) / det];
        let x_norm2 = x[0] * x[0] + x[1] * x[1];
        let radius2 = (x_norm2 * REL_STEP_RADIUS * REL_STEP_RADIUS).max(STEP_RADIUS * STEP_RADIUS);
        let step_norm2 = step[0] * step[0] + step[1] * step[1];
        if step_norm2 > radius2 {
            let s = (radius2 / step_norm2).sqrt();
            step = [step[0] * s, step[1] * s];
        }
        x = [x[0] - step[0], x[1] - step[1]];
        if !(x[0].is_finite() && x[1].is_finite()) {
            return None;
        }
        if step[0] * step[0] + step[1] * step[1] < MIN_STEP_SQUARED_NORM {
            return Some((x[0], x[1]));
        }
    }
    None
}

/// Focal lengths and principal point `(fx, fy, cx, cy)`, and the extra parameters.
type Intrinsics<'a> = ((f64, f64, f64, f64), &'a [f64]);

/// Splits `p` into [`Intrinsics`] for `model`; `None` when the count does not fit the model.
fn intrinsics(model: CameraModel, p: &[f64]) -> Option<Intrinsics<'_>> {
    use CameraModel::*;
    if p.len() != model.num_params() {
        return None;
    }
    match model {
        Equirectangular => None,
        SimplePinhole | SimpleRadial | Radial | SimpleRadialFisheye | RadialFisheye
        | SimpleDivision | SimpleFisheye => {
            let (&[f, cx, cy], extra) = split3(p)?;
            Some(((f, f, cx, cy), extra))
        }
        _ => match p {
            [fx, fy, cx, cy, extra @ ..] => Some(((*fx, *fy, *cx, *cy), extra)),
            _ => None,
        },
    }
}

fn split3(p: &[f64]) -> Option<(&[f64; 3], &[f64])> {
    let (head, tail) = p.split_first_chunk::<3>()?;
    Some((head, tail))
}

fn is_fisheye(model: CameraModel) -> bool {
    use CameraModel::*;
    matches!(
        model,
        OpenCvFisheye
            | SimpleRadialFisheye
            | RadialFisheye
            | ThinPrismFisheye
            | RadTanThinPrismFisheye
            | SimpleFisheye
            | Fisheye
    )
}

/// COLMAP's division-model projection of `(u, v, w)`: the scale `r` solving
/// `k·ρ²·r² − w·r + 1 = 0` (ρ = |(u, v)|) on the branch that is 1/w when k = 0, i.e.
/// `r = 2 / (w + √(w² − 4ρ²k))`; `None` when the discriminant is negative.
fn division_scale(k: f64, u: f64, v: f64, w: f64) -> Option<f64> {
    let rho2 = u * u + v * v;
    let disc_sq = w * w - 4.0 * rho2 * k;
    (disc_sq >= 0.0).then(|| 2.0 / (w + disc_sq.sqrt()))
}

/// COLMAP's EUCM projection denominator `α·√(β(u² + v²) + w²) + (1 − α)·w`; `None` when it is
/// below machine epsilon.
fn eucm_denominator(alpha: f64, beta: f64, u: f64, v: f64, w: f64) -> Option<f64> {
    let rho2 = beta * (u * u + v * v) + w * w;
    if rho2 < 0.0 {
        return None;
    }
    let den = alpha * rho2.sqrt() + (1.0 - alpha) * w;
    (den >= EPS).then_some(den)
}

/// COLMAP's EUCM lifting of the normalized image point `(a, b)` to `(u, v, 1)`.
fn eucm_unproject(alpha: f64, beta: f64, a: f64, b: f64) -> Option<(f64, f64)> {
    let r2 = a * a + b * b;
    let gamma = 1.0 - alpha;
    let radicand = 1.0 - (alpha - gamma) * beta * r2;
    if radicand < 0.0 {
        return None;
    }
    let helper_den = alpha * radicand.sqrt() + gamma;
    if helper_den < EPS {
        return None;
    }
    let helper = (1.0 - alpha * alpha * beta * r2) / helper_den;
    (helper >= EPS).then(|| (a / helper, b / helper))
}

/// COLMAP's equirectangular projection: azimuth from +z towards +x over the image width,
/// elevation (up = −y) over the height. `None` only for the zero direction.
fn equirectangular_project(p: &[f64], [u, v, w]: [f64; 3]) -> Option<[f64; 2]> {
    let &[width, height] = p else { return None };
    let horizontal = (u * u + w * w).sqrt();
    let extent = horizontal + v.abs();
    if extent.is_nan() || extent < EPS {
        return None;
    }
    let theta = u.atan2(w);
    let phi = (-v).atan2(horizontal);
    Some([
        (theta / (2.0 * std::f64::consts::PI) + 0.5) * width,
        (0.5 - phi / std::f64::consts::PI) * height,
    ])
}

/// COLMAP's equirectangular lifting to `(u, v, 1)`: only rays into the forward hemisphere
/// (z > ε) have a point on the normalized plane.
fn equirectangular_unproject(p: &[f64], [x, y]: [f64; 2]) -> Option<[f64; 3]> {
    use std::f64::consts::PI;
    let &[width, height] = p else { return None };
    let theta = 2.0 * PI * (x / width - 0.5);
    let phi = PI * (0.5 - y / height);
    let (rx, ry, rz) = (phi.cos() * theta.sin(), -phi.sin(), phi.cos() * theta.cos());
    (rz > EPS).then(|| [rx / rz, ry / rz, 1.0])
}

impl Camera {
    /// Projects a point in camera coordinates to pixels with COLMAP's `ImgFromCam` for this
    /// camera's model. `None` when the depth is below machine epsilon (behind or at the
    /// camera; not for EQUIRECTANGULAR, which projects every direction), the parameters do
    /// not fit the model, the model's own rule rejects the point (a negative division
    /// discriminant, an EUCM denominator below ε), or the result is not finite.
    pub fn project(&self, point_cam: [f64; 3]) -> Option<[f64; 2]> {
        use CameraModel::*;
        let [u, v, w] = point_cam;
        if self.model == Equirectangular {
            if self.params.len() != self.model.num_params() {
                return None;
            }
            let xy = equirectangular_project(&self.params, point_cam)?;
            return (xy[0].is_finite() && xy[1].is_finite()).then_some(xy);
        }
        // COLMAP rejects `w < epsilon` (porepatch for the division models too); NaN is
        // rejected as well.
        if w.is_nan() || w < EPS {
            return None;
        }
        let ((fx, fy, cx, cy), extra) = intrinsics(self.model, &self.params)?;
        let xy = match self.model {
            SimplePinhole | Pinhole => [fx * u / w + cx, fy * v / w + cy],
            SimpleDivision | Division => {
                let &[k] = extra else { return None };
                let r = division_scale(k, u, v, w)?;
                [fx * r * u + cx, fy * r * v + cy]
            }
            Eucm => {
                let &[alpha, beta] = extra else { return None };
                let den = eucm_denominator(alpha, beta, u, v, w)?;
                [fx * u / den + cx, fy * v / den + cy]
            }
            Fov => {
                let &[omega] = extra else { return None };
                let (x, y) = fov_distort(omega, u / w, v / w);
                [fx * x + cx, fy * y + cy]
            }
            m if is_fisheye(m) => {
                let (uu, vv) = fisheye_from_normal(u / w, v / w);
                let (du, dv) = distortion(m, extra, uu, vv)?;
                [fx * (uu + du) + cx, fy * (vv + dv) + cy]
            }
            m => {
                let (uu, vv) = (u / w, v / w);
                let (du, dv) = distortion(m, extra, uu, vv)?;
                [fx * (uu + du) + cx, fy * (vv + dv) + cy]
            }
        };
        (xy[0].is_finite() && xy[1].is_finite()).then_some(xy)
    }

    /// Lifts a pixel to the normalized camera plane with COLMAP's `CamFromImg`: the returned
    /// point is `(u, v, 1)` on the ray through the pixel. `None` when the parameters do not
    /// fit the model or the iterative undistortion does not converge.
    pub fn unproject(&self, xy: [f64; 2]) -> Option<[f64; 3]> {
        use CameraModel::*;
        if self.model == Equirectangular {
            if self.params.len() != self.model.num_params() {
                return None;
            }
            let p = equirectangular_unproject(&self.params, xy)?;
            return (p[0].is_finite() && p[1].is_finite()).then_some(p);
        }
        let ((fx, fy, cx, cy), extra) = intrinsics(self.model, &self.params)?;
        let (a, b) = ((xy[0] - cx) / fx, (xy[1] - cy) / fy);
        let (u, v) = match self.model {
            SimplePinhole | Pinhole => (a, b),
            SimpleDivision | Division => {
                let &[k] = extra else { return None };
                let denom = 1.0 + k * (a * a + b * b);
                (a / denom, b / denom)
            }
            Eucm => {
                let &[alpha, beta] = extra else { return None };
                eucm_unproject(alpha, beta, a, b)?
            }
            Fov => {
                let &[omega] = extra else { return None };
                fov_undistort(omega, a, b)
            }
            m if is_fisheye(m) => {
                let (uu, vv) = iterative_undistortion(m, extra, a, b)?;
                normal_from_fisheye(uu, vv)
            }
            m => iterative_undistortion(m, extra, a, b)?,
        };
        (u.is_finite() && v.is_finite()).then_some([u, v, 1.0])
    }
}
