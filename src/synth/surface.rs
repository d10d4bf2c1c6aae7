//! The face surface: a height field over the face plane.
//!
//! World frame (metres): x to the subject's left as the cameras see it (image right), y down,
//! z away from the cameras, head centre at the origin. The skin is the surface
//! `z = -h(x, y)` over the domain `ρ(x, y) < ρ_max`, where `h` is a flattened half-ellipsoid
//! (narrower at the jaw) plus smooth bumps for nose, brows, eye sockets, cheeks, lips and chin.
//! Every bump has compact support and a closed-form gradient, so surface points and normals
//! are exact (no finite differences) and cheap to evaluate millions of times.

use crate::rng::SplitMix64;

use super::noise::uniform;

/// A point of the true surface with its outward (camera-facing) unit normal.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SurfacePoint {
    /// Position, metres.
    pub xyz: [f64; 3],
    /// Unit normal pointing out of the head (towards the cameras).
    pub normal: [f64; 3],
}

/// One smooth bump `amp · (1 − q)³` over a rotated ellipse `q < 1` (C2 at its border).
#[derive(Clone, Copy, Debug)]
struct Bump {
    cx: f64,
    cy: f64,
    rx: f64,
    ry: f64,
    /// `1/rx`, `1/ry` (evaluation is hot: no divisions).
    irx: f64,
    iry: f64,
    cos: f64,
    sin: f64,
    amp: f64,
}

impl Bump {
    fn reach(&self) -> f64 {
        self.rx.max(self.ry)
    }

    /// Adds the bump's height and gradient at `(x, y)` to `acc`.
    #[inline]
    fn add(&self, x: f64, y: f64, acc: &mut [f64; 3]) {
        let (dx, dy) = (x - self.cx, y - self.cy);
        let u = (self.cos * dx + self.sin * dy) * self.irx;
        let v = (-self.sin * dx + self.cos * dy) * self.iry;
        let q = u * u + v * v;
        if q >= 1.0 {
            return;
        }
        let s = 1.0 - q;
        acc[0] += self.amp * s * s * s;
        let g = -3.0 * self.amp * s * s;
        let (qu, qv) = (2.0 * u * self.irx, 2.0 * v * self.iry);
        acc[1] += g * (qu * self.cos - qv * self.sin);
        acc[2] += g * (qu * self.sin + qv * self.cos);
    }
}

/// The nose: a ridge whose height rises smoothly from the bridge (between the eyes) to the
/// tip and falls to the base, and whose width grows from bridge to base; cross-section
/// `(1 − v²)²`. C1 everywhere, closed-form gradient.
#[derive(Clone, Copy, Debug)]
struct Nose {
    y_top: f64,
    y_tip: f64,
    y_base: f64,
    height: f64,
    w_top: f64,
    w_bot: f64,
}

impl Nose {
    #[inline]
    fn add(&self, x: f64, y: f64, acc: &mut [f64; 3]) {
        if !(y > self.y_top && y < self.y_base) {
            return;
        }
        let span = self.y_base - self.y_top;
        let u = (y - self.y_top) / span;
        let ut = (self.y_tip - self.y_top) / span;
        // Smoothstep up to the tip, smoothstep down to the base (slopes 0 at all three).
        let (b, db) = if u < ut {
            let s = u / ut;
            (s * s * (3.0 - 2.0 * s), 6.0 * s * (1.0 - s) / ut)
        } else {
            let s = (u - ut) / (1.0 - ut);
            (
                1.0 - s * s * (3.0 - 2.0 * s),
                -6.0 * s * (1.0 - s) / (1.0 - ut),
            )
        };
        let wd = self.w_top + (self.w_bot - self.w_top) * u;
        let v = x / wd;
        if v.abs() >= 1.0 {
            return;
        }
        let t = 1.0 - v * v;
        let (pv, dpv) = (t * t, -4.0 * v * t);
        let dw_dy = (self.w_bot - self.w_top) / span;
        acc[0] += self.height * b * pv;
        acc[1] += self.height * b * dpv / wd;
        acc[2] += self.height * (db / span * pv - b * dpv * v * dw_dy / wd);
    }
}

/// A feature row: (name, cx, cy, rx, ry, amplitude, angle, mirrored).
type Feature = (&'static str, f64, f64, f64, f64, f64, f64, bool);

/// Facial features of the average face: (name, cx, cy, rx, ry, amplitude, angle, mirrored).
/// Positions are for a head 0.156 m wide and 0.23 m tall; they scale with the subject's head.
/// Mirrored features get a copy at `-cx` with the angle negated.
#[rustfmt::skip]
const FEATURES: &[Feature] = &[
    ("nose_tip",      0.000,  0.029, 0.0095, 0.0090, 0.0035, 0.0,   false),
    ("nose_ala",      0.0150, 0.036, 0.0085, 0.0075, 0.0040, 0.0,   true),
    ("under_nose",    0.000,  0.045, 0.0140, 0.0045, -0.0025, 0.0,  false),
    ("brow",          0.030, -0.037, 0.0270, 0.0105, 0.0055, 0.12,  true),
    ("eye_socket",    0.032, -0.016, 0.0230, 0.0145, -0.0125, 0.0,  true),
    ("eyelid",        0.032, -0.0155, 0.0150, 0.0090, 0.0065, 0.0,  true),
    ("cheekbone",     0.046,  0.010, 0.0300, 0.0230, 0.0070, 0.3,   true),
    ("cheek_hollow",  0.050,  0.056, 0.0210, 0.0260, -0.0040, 0.0,  true),
    ("nasolabial",    0.028,  0.052, 0.0032, 0.0210, -0.0016, -0.45, true),
    ("philtrum",      0.000,  0.051, 0.0040, 0.0070, -0.0012, 0.0,  false),
    ("upper_lip",     0.000,  0.062, 0.0225, 0.0072, 0.0042, 0.0,   false),
    ("mouth_line",    0.000,  0.0695, 0.0245, 0.0023, -0.0026, 0.0, false),
    ("lower_lip",     0.000,  0.077, 0.0195, 0.0072, 0.0046, 0.0,   false),
    ("lip_chin_fold", 0.000,  0.0875, 0.0185, 0.0052, -0.0020, 0.0, false),
    ("chin",          0.000,  0.099, 0.0230, 0.0165, 0.0070, 0.0,   false),
    ("forehead",      0.000, -0.072, 0.0520, 0.0300, 0.0040, 0.0,   false),
    ("temple",        0.064, -0.040, 0.0160, 0.0260, -0.0030, 0.0,  true),
];

/// Reference head half-width and half-height the feature table is drawn for.
const REF_A: f64 = 0.078;
const REF_B: f64 = 0.115;

/// Where a skin region is, for the albedo (an ellipse and a weight falling smoothly to 0).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Region {
    cx: f64,
    cy: f64,
    rx: f64,
    ry: f64,
    mirrored: bool,
}

impl Region {
    /// The centre's y.
    pub(crate) fn centre_y(&self) -> f64 {
        self.cy
    }

    /// The normalised elliptic radius of `(x, y)` (1 on the ellipse) and whether it lies below
    /// the centre.
    #[inline]
    pub(crate) fn radius(&self, x: f64, y: f64) -> (f64, bool) {
        let x = if self.mirrored { x.abs() } else { x };
        let u = (x - self.cx) / self.rx;
        let v = (y - self.cy) / self.ry;
        ((u * u + v * v).sqrt(), y > self.cy)
    }

    /// 1 at the centre, smoothly 0 at and beyond the ellipse (either mirror image).
    #[inline]
    pub(crate) fn weight(&self, x: f64, y: f64) -> f64 {
        let x = if self.mirrored { x.abs() } else { x };
        let u = (x - self.cx) / self.rx;
        let v = (y - self.cy) / self.ry;
        let s = (1.0 - (u * u + v * v)).max(0.0);
        s * s
    }
}

/// Skin regions derived from the subject's features.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Regions {
    /// Nose (larger, denser pores).
    pub nose: Region,
    /// Cheeks (large pores, redder tone, freckles).
    pub cheek: Region,
    /// Eyebrow hair band.
    pub brow: Region,
    /// Closed eyelids (no pores, smoother).
    pub eyelid: Region,
    /// Lips (darker, no pores).
    pub lips: Region,
    /// Forehead (expression lines).
    pub forehead: Region,
    /// The brows' tilt, for the direction of the hair strokes.
    pub brow_angle: f64,
}

/// Spatial index of the bumps: each cell lists the bumps whose support meets it.
#[derive(Clone, Debug)]
struct BumpGrid {
    x0: f64,
    y0: f64,
    cell: f64,
    nx: usize,
    ny: usize,
    start: Vec<u32>,
    index: Vec<u16>,
}

/// The face of one subject.
#[derive(Clone, Debug)]
pub(crate) struct FaceShape {
    /// Half-width of the head (x), metres.
    a: f64,
    /// Half-height (y).
    b: f64,
    /// Depth of the half-ellipsoid (z).
    c: f64,
    /// Jaw taper: the width shrinks by this fraction at the chin.
    jaw: f64,
    /// Profile blend: `h = c·(α·w^½ + (1 − α)·w^¼)` with `w = 1 − ρ²`; α = 1 is an ellipsoid,
    /// smaller is flatter in front and steeper at the sides (square roots only: `powf` would
    /// dominate the cost of an evaluation).
    alpha: f64,
    /// Domain bound on ρ²: beyond it the surface gets too steep and there is no skin.
    rho_max2: f64,
    bumps: Vec<Bump>,
    nose: Nose,
    grid: BumpGrid,
    pub(crate) regions: Regions,
}

impl FaceShape {
    /// A random face: head size, profile and every feature vary per subject.
    pub(crate) fn random(rng: &mut SplitMix64) -> FaceShape {
        let a = uniform(rng, 0.072, 0.084);
        let b = uniform(rng, 0.108, 0.122);
        let c = uniform(rng, 0.088, 0.102);
        let jaw = uniform(rng, 0.12, 0.28);
        let alpha = uniform(rng, 0.3, 0.9);
        let (sx, sy) = (a / REF_A, b / REF_B);
        let mut bumps = Vec::new();
        let mut centre = std::collections::HashMap::new();
        for &(name, cx, cy, rx, ry, amp, angle, mirrored) in FEATURES {
            let amp = amp * uniform(rng, 0.75, 1.25);
            let (jx, jy) = (uniform(rng, -0.0015, 0.0015), uniform(rng, -0.0015, 0.0015));
            let size = uniform(rng, 0.9, 1.1);
            let angle = angle + uniform(rng, -0.06, 0.06);
            let (cx, cy) = (cx * sx + if mirrored { jx } else { 0.0 }, cy * sy + jy);
            let (rx, ry) = (rx * sx * size, ry * sy * size);
            centre.insert(name, (cx, cy));
            let sides: &[f64] = if mirrored { &[1.0, -1.0] } else { &[1.0] };
            for &side in sides {
                // A few percent of asymmetry, as in real faces.
                let asym = uniform(rng, 0.95, 1.05);
                let ang = angle * side;
                bumps.push(Bump {
                    cx: cx * side,
                    cy,
                    rx,
                    ry,
                    irx: 1.0 / rx,
                    iry: 1.0 / ry,
                    cos: ang.cos(),
                    sin: ang.sin(),
                    amp: amp * asym,
                });
            }
        }
        let nose = Nose {
            y_top: (-0.024 + uniform(rng, -0.003, 0.003)) * sy,
            y_tip: (0.029 + uniform(rng, -0.002, 0.002)) * sy,
            y_base: (0.044 + uniform(rng, -0.001, 0.001)) * sy,
            height: uniform(rng, 0.013, 0.018),
            w_top: uniform(rng, 0.010, 0.014) * sx,
            w_bot: uniform(rng, 0.024, 0.030) * sx,
        };
        let at = |name: &str| centre.get(name).copied().unwrap_or((0.0, 0.0));
        let (nose_x, nose_y) = (0.0, 0.5 * (nose.y_top + nose.y_base));
        let (cheek_x, cheek_y) = at("cheekbone");
        let (brow_x, brow_y) = at("brow");
        let (eye_x, eye_y) = at("eyelid");
        let (_, lip_y) = at("mouth_line");
        let (_, head_y) = at("forehead");
        let regions = Regions {
            nose: Region {
                cx: nose_x,
                cy: nose_y + 0.008 * sy,
                rx: 0.024 * sx,
                ry: 0.042 * sy,
                mirrored: false,
            },
            cheek: Region {
                cx: cheek_x,
                cy: cheek_y + 0.022 * sy,
                rx: 0.032 * sx,
                ry: 0.034 * sy,
                mirrored: true,
            },
            brow: Region {
                cx: brow_x,
                cy: brow_y - 0.002 * sy,
                rx: 0.025 * sx,
                ry: 0.0065 * sy,
                mirrored: true,
            },
            eyelid: Region {
                cx: eye_x,
                cy: eye_y,
                rx: 0.0155 * sx,
                ry: 0.0085 * sy,
                mirrored: true,
            },
            lips: Region {
                cx: 0.0,
                cy: lip_y,
                rx: 0.026 * sx,
                ry: 0.0145 * sy,
                mirrored: false,
            },
            forehead: Region {
                cx: 0.0,
                cy: head_y + 0.008 * sy,
                rx: 0.062 * sx,
                ry: 0.036 * sy,
                mirrored: false,
            },
            brow_angle: FEATURES.iter().find(|f| f.0 == "brow").map_or(0.0, |f| f.6),
        };
        let rho_max = 0.97f64;
        let grid = BumpGrid::new(&bumps, a, b);
        FaceShape {
            a,
            b,
            c,
            jaw,
            alpha,
            rho_max2: rho_max * rho_max,
            bumps,
            nose,
            grid,
            regions,
        }
    }

    /// The bounding box of the domain: `[x_min, x_max, y_min, y_max]`.
    pub(crate) fn bounds(&self) -> [f64; 4] {
        [-self.a, self.a, -self.b, self.b]
    }

    /// `h` and its gradient `(∂h/∂x, ∂h/∂y)` at `(x, y)`, or `None` outside the domain.
    #[inline]
    pub(crate) fn eval(&self, x: f64, y: f64) -> Option<[f64; 3]> {
        // Jaw taper: width A(y) shrinks below the face centre.
        let m = (y / self.b).max(0.0);
        let aw = self.a * (1.0 - self.jaw * m * m);
        let daw = -2.0 * self.a * self.jaw * m / self.b;
        let rho2 = (x * x) / (aw * aw) + (y * y) / (self.b * self.b);
        if rho2.is_nan() || rho2 >= self.rho_max2 {
            return None;
        }
        let w = 1.0 - rho2;
        let (s2, s4) = (w.sqrt(), w.sqrt().sqrt());
        let base = self.c * (self.alpha * s2 + (1.0 - self.alpha) * s4);
        // ∂h/∂ρ² = −∂h/∂w.
        let dbase = -self.c * (0.5 * self.alpha / s2 + 0.25 * (1.0 - self.alpha) / (s2 * s4));
        let drx = 2.0 * x / (aw * aw);
        let dry = -2.0 * x * x * daw / (aw * aw * aw) + 2.0 * y / (self.b * self.b);
        let mut acc = [base, dbase * drx, dbase * dry];
        for &i in self.grid.cell(x, y) {
            self.bumps[usize::from(i)].add(x, y, &mut acc);
        }
        self.nose.add(x, y, &mut acc);
        Some(acc)
    }

    /// How far towards the domain's rim `(x, y)` is: 0 at the centre, 1 at the rim (ρ²/ρ²_max;
    /// above 1 outside). The skin gives way to hair near the rim.
    #[inline]
    pub(crate) fn rim(&self, x: f64, y: f64) -> f64 {
        let m = (y / self.b).max(0.0);
        let aw = self.a * (1.0 - self.jaw * m * m);
        ((x * x) / (aw * aw) + (y * y) / (self.b * self.b)) / self.rho_max2
    }

    /// The surface point above `(x, y)`, if `(x, y)` is in the domain.
    pub(crate) fn point(&self, x: f64, y: f64) -> Option<SurfacePoint> {
        let [h, hx, hy] = self.eval(x, y)?;
        Some(SurfacePoint {
            xyz: [x, y, -h],
            normal: normal_of(hx, hy),
        })
    }
}

/// The outward unit normal of `z = -h(x, y)`: the surface is `F = z + h = 0` and `∇F` points
/// into the head, so the outward normal is `−∇F / |∇F|`.
#[inline]
pub(crate) fn normal_of(hx: f64, hy: f64) -> [f64; 3] {
    let n = (hx * hx + hy * hy + 1.0).sqrt();
    [-hx / n, -hy / n, -1.0 / n]
}

impl BumpGrid {
    fn new(bumps: &[Bump], a: f64, b: f64) -> BumpGrid {
        let cell = 0.004;
        let (x0, y0) = (-a - cell, -b - cell);
        let nx = ((2.0 * (a + cell)) / cell).ceil() as usize + 1;
        let ny = ((2.0 * (b + cell)) / cell).ceil() as usize + 1;
        let mut lists = vec![Vec::new(); nx * ny];
        for (i, bump) in bumps.iter().enumerate() {
            let r = bump.reach();
            let clamp = |v: f64, n: usize| (v.floor().max(0.0) as usize).min(n - 1);
            let (ix0, ix1) = (
                clamp((bump.cx - r - x0) / cell, nx),
                clamp((bump.cx + r - x0) / cell, nx),
            );
            let (iy0, iy1) = (
                clamp((bump.cy - r - y0) / cell, ny),
                clamp((bump.cy + r - y0) / cell, ny),
            );
            for iy in iy0..=iy1 {
                for ix in ix0..=ix1 {
                    lists[iy * nx + ix].push(i as u16);
                }
            }
        }
        let (start, index) = super::grid::flatten(lists);
        BumpGrid {
            x0,
            y0,
            cell,
            nx,
            ny,
            start,
            index,
        }
    }

    /// The bumps that may be non-zero at `(x, y)` (empty outside the grid).
    #[inline]
    fn cell(&self, x: f64, y: f64) -> &[u16] {
        let fx = (x - self.x0) / self.cell;
        let fy = (y - self.y0) / self.cell;
        if !(fx >= 0.0 && fy >= 0.0) {
            return &[];
        }
        let (ix, iy) = (fx as usize, fy as usize);
        if ix >= self.nx || iy >= self.ny {
            return &[];
        }
        let c = iy * self.nx + ix;
        &self.index[self.start[c] as usize..self.start[c + 1] as usize]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gradient_matches_finite_differences() {
        let shape = FaceShape::random(&mut SplitMix64::new(5));
        let e = 1e-6;
        let mut checked = 0;
        for i in 0..400 {
            let x = -0.07 + 0.14 * ((i * 37) % 400) as f64 / 400.0;
            let y = -0.1 + 0.2 * i as f64 / 400.0;
            let (Some(g), Some(px), Some(mx), Some(py), Some(my)) = (
                shape.eval(x, y),
                shape.eval(x + e, y),
                shape.eval(x - e, y),
                shape.eval(x, y + e),
                shape.eval(x, y - e),
            ) else {
                continue;
            };
            let (fx, fy) = ((px[0] - mx[0]) / (2.0 * e), (py[0] - my[0]) / (2.0 * e));
            assert!(
                (fx - g[1]).abs() < 1e-5 * (1.0 + g[1].abs()),
                "x {x} {y}: {fx} vs {}",
                g[1]
            );
            assert!(
                (fy - g[2]).abs() < 1e-5 * (1.0 + g[2].abs()),
                "y {x} {y}: {fy} vs {}",
                g[2]
            );
            checked += 1;
        }
        assert!(checked > 300);
    }

    #[test]
    fn nose_is_in_front() {
        let shape = FaceShape::random(&mut SplitMix64::new(9));
        let tip = shape.point(0.0, 0.027).unwrap();
        let cheek = shape.point(0.045, 0.02).unwrap();
        assert!(tip.xyz[2] < cheek.xyz[2] - 0.015, "{tip:?} {cheek:?}");
        assert!(shape.eval(0.2, 0.0).is_none() && shape.eval(f64::NAN, 0.0).is_none());
    }
}
