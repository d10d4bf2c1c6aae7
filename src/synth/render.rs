//! Rendering and visibility.
//!
//! Each view is rendered in two steps: a fine triangle mesh of the height field is
//! rasterised with a z-buffer (which layer does each pixel see — the nose or the cheek behind
//! it), then every pixel's ray is intersected with the *exact* surface by Newton's method
//! started from the mesh depth. The skin's pre-shaded atlas (albedo × soft Lambertian under
//! world-fixed lights, through the micro-relief) is averaged over 3×3 sub-pixel rays meeting
//! the tangent plane (anti-aliasing: pores are 1–4 px); a faint view-dependent highlight is
//! added, then a per-camera gain, gamma encoding, and sensor noise hashed from (seed,
//! subject, camera, pixel).

use nalgebra::Vector3;
use rayon::prelude::*;

use crate::rng::SplitMix64;

use super::noise::{hash, normal, uniform};
use super::rig::SynthCamera;
use super::skin::Skin;
use super::surface::{normal_of, FaceShape};

/// Rows per rasterisation band (bands are rasterised in parallel).
const BAND: usize = 16;
/// Newton may move the mesh depth by at most this much (metres) before the hit is rejected
/// as a jump to another layer.
const MAX_REFINE: f64 = 0.002;
/// Views more grazing than this (cosine between normal and ray) do not count as seeing a
/// point: such a view of a patch is a smear, and COLMAP's fusion would not keep it either.
pub(crate) const MIN_VIEW_COS: f64 = 0.1;
/// Grey value of the background (dark cloth), before noise.
const BACKGROUND: f64 = 8.0;

/// A rendered view: 8-bit grey pixels and the camera depth of the surface seen at every pixel
/// centre (`f32::INFINITY` where the background is seen).
#[derive(Clone, Debug, PartialEq)]
pub struct RenderedView {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Row-major grey pixels.
    pub pixels: Vec<u8>,
    /// Row-major camera-frame depth (metres) of the surface at each pixel centre.
    pub depth: Vec<f32>,
}

/// The lights of one subject's capture and the cameras' gains.
#[derive(Clone, Debug)]
pub(crate) struct Lighting {
    key: Vector3<f64>,
    fill: Vector3<f64>,
    ambient: f64,
    key_w: f64,
    fill_w: f64,
    wrap: f64,
    spec: f64,
    shininess: i32,
    exposure: f64,
    gains: Vec<f64>,
}

impl Lighting {
    pub(crate) fn random(rng: &mut SplitMix64, cameras: usize) -> Lighting {
        let key =
            Vector3::new(uniform(rng, -0.5, -0.2), uniform(rng, -0.6, -0.3), -1.0).normalize();
        let fill = Vector3::new(uniform(rng, 0.3, 0.7), uniform(rng, -0.2, 0.1), -1.0).normalize();
        Lighting {
            key,
            fill,
            ambient: uniform(rng, 0.10, 0.16),
            key_w: uniform(rng, 0.7, 0.85),
            fill_w: uniform(rng, 0.2, 0.32),
            wrap: 0.2,
            spec: uniform(rng, 0.03, 0.06),
            shininess: 24,
            exposure: uniform(rng, 0.7, 0.85),
            gains: (0..cameras).map(|_| uniform(rng, 0.93, 1.07)).collect(),
        }
    }

    /// The view-independent part: ambient plus two wrapped-Lambertian lights.
    #[inline]
    pub(crate) fn diffuse(&self, n: &Vector3<f64>) -> f64 {
        let wrapped = |l: &Vector3<f64>| ((n.dot(l) + self.wrap) / (1.0 + self.wrap)).max(0.0);
        self.ambient + self.key_w * wrapped(&self.key) + self.fill_w * wrapped(&self.fill)
    }

    /// The view-dependent part: a faint broad highlight of the key light (skin's sheen), for
    /// normal `n` seen along `v` (unit, towards the camera).
    #[inline]
    fn specular(&self, n: &Vector3<f64>, v: &Vector3<f64>) -> f64 {
        if n.dot(&self.key) <= 0.0 {
            return 0.0;
        }
        let h = (self.key + v).normalize();
        self.spec * n.dot(&h).max(0.0).powi(self.shininess)
    }
}

/// `255·v^(1/2.2)` by table with linear interpolation (`powf` per pixel was a tenth of the
/// render time); the same table everywhere, so still deterministic.
struct GammaLut(Vec<f64>);

impl GammaLut {
    const N: usize = 4096;

    fn new() -> GammaLut {
        GammaLut(
            (0..=Self::N)
                .map(|i| 255.0 * (i as f64 / Self::N as f64).powf(1.0 / 2.2))
                .collect(),
        )
    }

    #[inline]
    fn encode(&self, linear: f64) -> f64 {
        let f = linear.clamp(0.0, 1.0) * Self::N as f64;
        let i = (f as usize).min(Self::N - 1);
        let t = f - i as f64;
        self.0[i] * (1.0 - t) + self.0[i + 1] * t
    }
}

/// The height field sampled on a regular grid (`NaN` z outside the domain).
#[derive(Clone, Debug)]
pub(crate) struct Mesh {
    nx: usize,
    ny: usize,
    verts: Vec<[f64; 3]>,
}

impl Mesh {
    pub(crate) fn new(shape: &FaceShape, spacing: f64) -> Mesh {
        let [x0, x1, y0, y1] = shape.bounds();
        let nx = ((x1 - x0) / spacing).ceil() as usize + 1;
        let ny = ((y1 - y0) / spacing).ceil() as usize + 1;
        let verts = (0..nx * ny)
            .into_par_iter()
            .map(|i| {
                let (x, y) = (
                    x0 + (i % nx) as f64 * spacing,
                    y0 + (i / nx) as f64 * spacing,
                );
                if let Some(e) = shape.eval(x, y) {
                    return [x, y, -e[0]];
                }
                // Outside the domain: pull the vertex in onto the rim, so the mesh reaches the
                // rim everywhere and the exact ray hit (which fails beyond it) draws a smooth
                // silhouette instead of the mesh's staircase. `rim` grows with the scale.
                let (mut lo, mut hi) = (0.0, 1.0);
                for _ in 0..40 {
                    let t = 0.5 * (lo + hi);
                    if shape.rim(t * x, t * y) < 0.9999 {
                        lo = t;
                    } else {
                        hi = t;
                    }
                }
                shape
                    .eval(lo * x, lo * y)
                    .map_or([x, y, f64::NAN], |e| [lo * x, lo * y, -e[0]])
            })
            .collect();
        Mesh { nx, ny, verts }
    }
}

/// Rasterises the mesh into a depth buffer at pixel centres (`INFINITY` = nothing).
fn rasterize(mesh: &Mesh, cam: &SynthCamera) -> Vec<f64> {
    let (w, h) = (cam.width as usize, cam.height as usize);
    // Screen position and 1/depth of every vertex (1/depth is affine in screen space).
    let proj: Vec<[f64; 3]> = mesh
        .verts
        .par_iter()
        .map(|v| {
            let p = cam.to_camera(*v);
            let [fx, fy, cx, cy] = cam.params;
            if v[2].is_finite() && p.z > 1e-6 {
                [fx * p.x / p.z + cx, fy * p.y / p.z + cy, 1.0 / p.z]
            } else {
                [f64::NAN; 3]
            }
        })
        .collect();
    let bands = h.div_ceil(BAND);
    let mut lists: Vec<Vec<[u32; 3]>> = vec![Vec::new(); bands];
    for j in 0..mesh.ny.saturating_sub(1) {
        for i in 0..mesh.nx.saturating_sub(1) {
            let v00 = (j * mesh.nx + i) as u32;
            let (v10, v01, v11) = (v00 + 1, v00 + mesh.nx as u32, v00 + mesh.nx as u32 + 1);
            for tri in [[v00, v10, v11], [v00, v11, v01]] {
                let p = tri.map(|k| proj[k as usize]);
                // Back faces (and NaN vertices) fail this test; with x right and y down a
                // camera-facing triangle of this winding has positive area.
                let area = (p[1][0] - p[0][0]) * (p[2][1] - p[0][1])
                    - (p[2][0] - p[0][0]) * (p[1][1] - p[0][1]);
                if area.is_nan() || area <= 0.0 {
                    continue;
                }
                let (lo, hi) = (
                    p[0][1].min(p[1][1]).min(p[2][1]),
                    p[0][1].max(p[1][1]).max(p[2][1]),
                );
                if hi < 0.5 || lo - 0.5 > h as f64 {
                    continue;
                }
                let r0 = ((lo - 0.5).ceil().max(0.0) as usize).min(h);
                let r1 = ((hi - 0.5).floor().max(0.0) as usize).min(h - 1);
                if r0 > r1 {
                    continue;
                }
                for list in &mut lists[r0 / BAND..=r1 / BAND] {
                    list.push(tri);
                }
            }
        }
    }
    let mut depth = vec![f64::INFINITY; w * h];
    depth
        .par_chunks_mut(BAND * w)
        .zip(lists.par_iter())
        .enumerate()
        .for_each(|(b, (out, list))| {
            let row0 = b * BAND;
            let rows = out.len() / w;
            for tri in list {
                let p = tri.map(|k| proj[k as usize]);
                let area = (p[1][0] - p[0][0]) * (p[2][1] - p[0][1])
                    - (p[2][0] - p[0][0]) * (p[1][1] - p[0][1]);
                let (xl, xh) = (
                    p[0][0].min(p[1][0]).min(p[2][0]),
                    p[0][0].max(p[1][0]).max(p[2][0]),
                );
                let (yl, yh) = (
                    p[0][1].min(p[1][1]).min(p[2][1]),
                    p[0][1].max(p[1][1]).max(p[2][1]),
                );
                if xh < 0.5 || xl - 0.5 > w as f64 {
                    continue;
                }
                let c0 = ((xl - 0.5).ceil().max(0.0) as usize).min(w);
                let c1 = ((xh - 0.5).floor().max(0.0) as usize).min(w - 1);
                let r0 = ((yl - 0.5).ceil().max(row0 as f64) as usize).max(row0);
                let r1 = ((yh - 0.5).floor().max(0.0) as usize).min(row0 + rows - 1);
                for r in r0..=r1 {
                    let py = r as f64 + 0.5;
                    for c in c0..=c1 {
                        let px = c as f64 + 0.5;
                        let e = |a: [f64; 3], b: [f64; 3]| {
                            (b[0] - a[0]) * (py - a[1]) - (b[1] - a[1]) * (px - a[0])
                        };
                        let w0 = e(p[1], p[2]) / area;
                        let w1 = e(p[2], p[0]) / area;
                        let w2 = 1.0 - w0 - w1;
                        // Inclusive edges: a pixel on a shared edge is covered twice, never missed.
                        if w0 < -1e-9 || w1 < -1e-9 || w2 < -1e-9 {
                            continue;
                        }
                        let z = 1.0 / (w0 * p[0][2] + w1 * p[1][2] + w2 * p[2][2]);
                        let slot = &mut out[(r - row0) * w + c];
                        if z < *slot {
                            *slot = z;
                        }
                    }
                }
            }
        });
    depth
}

/// Intersects the ray `centre + z·w` with the exact surface near depth `z0` (Newton's method).
/// Returns the depth and `[h, ∂h/∂x, ∂h/∂y]` there, or `None` if the ray misses, grazes or
/// leaves the domain near `z0`.
pub(crate) fn refine(
    shape: &FaceShape,
    c: &Vector3<f64>,
    w: &Vector3<f64>,
    z0: f64,
) -> Option<(f64, [f64; 3])> {
    let mut z = z0;
    for _ in 0..10 {
        let p = c + z * w;
        let e = shape.eval(p.x, p.y)?;
        let f = p.z + e[0];
        let slope = w.z + e[1] * w.x + e[2] * w.y;
        if slope.is_nan() || slope <= 1e-9 {
            return None;
        }
        let dz = f / slope;
        z -= dz;
        let moved = (z - z0).abs();
        if moved.is_nan() || moved > MAX_REFINE {
            return None;
        }
        // Quadratic convergence: after a step of 1e-7 m the error is of order κ·(1e-7)² ≈
        // 1e-12 m (κ ≤ 100/m on this face), far below anything a pixel can show.
        if dz.abs() <= 1e-7 {
            return Some((z, e));
        }
    }
    None
}

/// Renders one view. `gain_index` picks the camera's gain; `noise_seed` keys the sensor noise.
pub(crate) fn render(
    shape: &FaceShape,
    skin: &Skin,
    light: &Lighting,
    mesh: &Mesh,
    cam: &SynthCamera,
    gain_index: usize,
    noise_seed: u64,
) -> RenderedView {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let coarse = rasterize(mesh, cam);
    let gain = light.gains.get(gain_index).copied().unwrap_or(1.0) * light.exposure;
    let c = cam.centre_v();
    // Sub-pixel rays are affine in the pixel offset.
    let (ddx, ddy) = (
        cam.ray(1.0, 0.0) - cam.ray(0.0, 0.0),
        cam.ray(0.0, 1.0) - cam.ray(0.0, 0.0),
    );
    let gamma = GammaLut::new();
    let mut pixels = vec![0u8; w * h];
    let mut depth = vec![f32::INFINITY; w * h];
    pixels
        .par_chunks_mut(w)
        .zip(depth.par_chunks_mut(w))
        .enumerate()
        .for_each(|(r, (prow, drow))| {
            for col in 0..w {
                let i = r * w + col;
                let ray = cam.ray(col as f64 + 0.5, r as f64 + 0.5);
                let hit = Some(coarse[i])
                    .filter(|z| z.is_finite())
                    .and_then(|z0| refine(shape, &c, &ray, z0));
                let level = match hit {
                    None => BACKGROUND,
                    Some((z, e)) => {
                        drow[col] = z as f32;
                        let p = c + z * ray;
                        let n = Vector3::from(normal_of(e[1], e[2]));
                        let plane = n.dot(&(p - c));
                        let mut shaded = 0.0;
                        for oy in [-1.0 / 3.0, 0.0, 1.0 / 3.0] {
                            for ox in [-1.0 / 3.0, 0.0, 1.0 / 3.0] {
                                let ws = ray + ox * ddx + oy * ddy;
                                let denom = n.dot(&ws);
                                let q = if denom < -1e-9 {
                                    c + (plane / denom) * ws
                                } else {
                                    p
                                };
                                shaded += skin.shaded(q.x, q.y);
                            }
                        }
                        let v = (c - p).normalize();
                        let linear = (shaded / 9.0 + light.specular(&n, &v)) * gain;
                        gamma.encode(linear)
                    }
                };
                // Sensor noise: read noise plus a shot-noise-like part growing with the signal.
                let sigma = 0.9 + 1.6 * level / 255.0;
                let noisy = level + sigma * normal(hash(&[noise_seed, i as u64]));
                prow[col] = noisy.round().clamp(0.0, 255.0) as u8;
            }
        });
    RenderedView {
        width: cam.width,
        height: cam.height,
        pixels,
        depth,
    }
}

/// The projection of `x` if it falls inside the image and the surface there (normal `n`)
/// faces the camera at more than a grazing angle: the first, depth-free half of [`visible`].
pub(crate) fn frames(cam: &SynthCamera, x: [f64; 3], n: [f64; 3]) -> Option<[f64; 2]> {
    let [sx, sy] = cam.project(x)?;
    let (w, h) = (f64::from(cam.width), f64::from(cam.height));
    if !(sx >= 0.0 && sy >= 0.0 && sx < w && sy < h) {
        return None;
    }
    let to = Vector3::from(x) - cam.centre_v();
    (Vector3::from(n).dot(&to) < -MIN_VIEW_COS * to.norm()).then_some([sx, sy])
}

/// Whether `cam` sees the surface point `x` (normal `n`) in `view`: it projects inside the
/// image, faces the camera (cosine above [`MIN_VIEW_COS`]), nothing in the 3×3 pixels around
/// its projection is in front of its tangent plane (no occluder edge, no background), and the
/// exact ray through it first meets the surface at it.
pub(crate) fn visible(
    shape: &FaceShape,
    cam: &SynthCamera,
    view: &RenderedView,
    x: [f64; 3],
    n: [f64; 3],
) -> bool {
    let Some([sx, sy]) = frames(cam, x, n) else {
        return false;
    };
    let (w, h) = (cam.width as usize, cam.height as usize);
    if view.depth.len() != w * h {
        return false;
    }
    let c = cam.centre_v();
    let (xv, nv) = (Vector3::from(x), Vector3::from(n));
    let to = xv - c;
    let (col, row) = ((sx as usize).min(w - 1), (sy as usize).min(h - 1));
    let z = cam.to_camera(x).z;
    let plane = nv.dot(&to);
    for r in row.saturating_sub(1)..=(row + 1).min(h - 1) {
        for k in col.saturating_sub(1)..=(col + 1).min(w - 1) {
            let d = f64::from(view.depth[r * w + k]);
            if !d.is_finite() {
                return false;
            }
            let denom = nv.dot(&cam.ray(k as f64 + 0.5, r as f64 + 0.5));
            if denom.is_nan() || denom >= 0.0 {
                return false;
            }
            let predicted = plane / denom;
            let tol = 5e-4f64.max(0.25 * (predicted - z).abs());
            if d < predicted - tol {
                return false;
            }
        }
    }
    let z0 = f64::from(view.depth[row * w + col]);
    match refine(shape, &c, &cam.ray(sx, sy), z0) {
        Some((zh, _)) => (zh - z).abs() <= 1e-6 + 1e-7 * z,
        None => false,
    }
}
