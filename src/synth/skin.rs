//! Procedural skin at pore scale, baked into two atlases over the face plane: the albedo, and
//! the albedo shaded by the capture's (world-fixed) lights through a micro-relief of pore pits,
//! furrows and hair strands.
//!
//! All sizes are in units of `p`, the pixel footprint on the skin at capture resolution, so
//! pores stay 1–4 px across whatever resolution is asked for. The atlases (bilinearly
//! interpolated grids in `(x, y)`) *are* the ground truth: every view samples the same
//! functions at the same surface coordinates, and diffuse shading under fixed lights does not
//! depend on the view, so the micro-relief costs no cross-view consistency.

use nalgebra::Vector3;
use rayon::prelude::*;

use crate::rng::SplitMix64;

use super::noise::{fbm3, hash, mix, ridge, uniform, unit, value3};
use super::render::Lighting;
use super::spots::{Spot, Spots};
use super::surface::{normal_of, FaceShape};

/// At most this many atlas texels (a 4096-px capture would otherwise want gigabytes).
const MAX_TEXELS: f64 = 24.0e6;

/// Per-subject skin parameters.
#[derive(Clone, Debug)]
pub(crate) struct SkinParams {
    seed: u64,
    /// Grey albedo of the skin before variations (dark to light skin).
    pub tone: f64,
    /// Colour of the skin relative to grey (for the PLY and points3D colours).
    pub tint: [f64; 3],
    /// Grey albedo of the hair.
    hair_tone: f64,
    /// Mean pore spacing on the skin, in `p`.
    pore_spacing: f64,
    /// Pore darkness scale.
    pore_depth: f64,
    /// Furrow (micro-relief network) strength.
    furrows: f64,
    /// Forehead expression lines' strength (age).
    lines: f64,
    /// Freckles per `p²` (0 for about half the subjects).
    freckles: f64,
    /// Low-frequency tone amplitude.
    blotch: f64,
}

impl SkinParams {
    pub(crate) fn random(rng: &mut SplitMix64) -> SkinParams {
        let tone = uniform(rng, 0.14, 0.70);
        // Darker skin is more saturated towards red-brown.
        let dark = (0.70 - tone) / 0.56;
        let tint = [1.0, 0.80 - 0.08 * dark, 0.70 - 0.16 * dark];
        let freckled = unit(rng.next_u64()) < 0.5;
        SkinParams {
            seed: rng.next_u64(),
            tone,
            tint,
            hair_tone: uniform(rng, 0.03, 0.14),
            pore_spacing: uniform(rng, 3.4, 5.0),
            pore_depth: uniform(rng, 0.2, 0.45),
            furrows: uniform(rng, 0.06, 0.14),
            lines: uniform(rng, 0.0, 0.2),
            freckles: if freckled {
                uniform(rng, 0.3, 1.0) / (28.0 * 28.0)
            } else {
                0.0
            },
            blotch: uniform(rng, 0.05, 0.11),
        }
    }
}

/// One evaluated texel.
struct Texel {
    albedo: f64,
    /// Micro-relief, metres along z towards the camera (negative: a pit).
    relief: f64,
    /// The macro surface's gradient.
    hx: f64,
    hy: f64,
}

/// Everything a texel needs.
struct Layers<'a> {
    shape: &'a FaceShape,
    params: &'a SkinParams,
    pores: Spots,
    freckles: Spots,
    p: f64,
}

/// The baked skin of one subject.
#[derive(Clone, Debug)]
pub(crate) struct Skin {
    pub params: SkinParams,
    x0: f64,
    y0: f64,
    inv_tau: f64,
    nx: usize,
    ny: usize,
    albedo: Vec<f32>,
    shaded: Vec<f32>,
}

impl Skin {
    /// Bakes the skin of `shape` for pixel footprint `p` (metres) under `light`.
    pub(crate) fn bake(shape: &FaceShape, params: SkinParams, p: f64, light: &Lighting) -> Skin {
        let layers = Layers {
            shape,
            params: &params,
            pores: pores(shape, &params, p),
            freckles: freckles(shape, &params, p),
            p,
        };
        let bounds = shape.bounds();
        let area = (bounds[1] - bounds[0]) * (bounds[3] - bounds[2]);
        let tau = (p / 2.5).max((area / MAX_TEXELS).sqrt());
        let (x0, y0) = (bounds[0] - tau, bounds[2] - tau);
        let nx = ((bounds[1] - x0) / tau).ceil() as usize + 2;
        let ny = ((bounds[3] - y0) / tau).ceil() as usize + 2;
        let mut albedo = vec![0f32; nx * ny];
        let mut shaded = vec![0f32; nx * ny];
        // One pass in bands of rows, each with a one-row halo: the shading needs the relief's
        // gradient (central differences), and every texel evaluates the surface only once.
        const BAND: usize = 32;
        albedo
            .par_chunks_mut(BAND * nx)
            .zip(shaded.par_chunks_mut(BAND * nx))
            .enumerate()
            .for_each(|(band, (out_a, out_s))| {
                let r0 = band * BAND;
                let rows = out_a.len() / nx;
                let (h0, h1) = (r0.saturating_sub(1), (r0 + rows + 1).min(ny));
                let mut local = Vec::with_capacity((h1 - h0) * nx);
                for iy in h0..h1 {
                    let y = y0 + iy as f64 * tau;
                    local.extend((0..nx).map(|ix| texel(&layers, x0 + ix as f64 * tau, y)));
                }
                for row in 0..rows {
                    let iy = r0 + row;
                    let l = iy - h0;
                    for ix in 0..nx {
                        let t = &local[l * nx + ix];
                        let (gx, gy) = if ix > 0 && ix + 1 < nx && iy > 0 && iy + 1 < ny {
                            let d = |a: &Texel, b: &Texel| (a.relief - b.relief) / (2.0 * tau);
                            (
                                d(&local[l * nx + ix + 1], &local[l * nx + ix - 1]),
                                d(&local[(l + 1) * nx + ix], &local[(l - 1) * nx + ix]),
                            )
                        } else {
                            (0.0, 0.0)
                        };
                        let n = Vector3::from(normal_of(t.hx + gx, t.hy + gy));
                        out_a[row * nx + ix] = t.albedo as f32;
                        out_s[row * nx + ix] = (t.albedo * light.diffuse(&n)) as f32;
                    }
                }
            });
        Skin {
            params,
            x0,
            y0,
            inv_tau: 1.0 / tau,
            nx,
            ny,
            albedo,
            shaded,
        }
    }

    #[inline]
    fn bilinear(&self, data: &[f32], x: f64, y: f64) -> f64 {
        // NaN clamps to NaN and casts to 0: never out of bounds.
        let fx = ((x - self.x0) * self.inv_tau).clamp(0.0, (self.nx - 2) as f64);
        let fy = ((y - self.y0) * self.inv_tau).clamp(0.0, (self.ny - 2) as f64);
        let (ix, iy) = (fx as usize, fy as usize);
        let (tx, ty) = (fx - ix as f64, fy - iy as f64);
        let i = iy * self.nx + ix;
        let top = f64::from(data[i]) * (1.0 - tx) + f64::from(data[i + 1]) * tx;
        let bottom =
            f64::from(data[i + self.nx]) * (1.0 - tx) + f64::from(data[i + self.nx + 1]) * tx;
        top * (1.0 - ty) + bottom * ty
    }

    /// The grey albedo at surface coordinates `(x, y)`.
    #[inline]
    pub(crate) fn albedo(&self, x: f64, y: f64) -> f64 {
        self.bilinear(&self.albedo, x, y)
    }

    /// The diffusely shaded albedo (linear radiance before gain) at `(x, y)`.
    #[inline]
    pub(crate) fn shaded(&self, x: f64, y: f64) -> f64 {
        self.bilinear(&self.shaded, x, y)
    }

    /// The skin colour at `(x, y)` as 8-bit sRGB-ish RGB.
    pub(crate) fn rgb(&self, x: f64, y: f64) -> [u8; 3] {
        let a = self.albedo(x, y);
        self.params
            .tint
            .map(|t| ((a * t).clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0).round() as u8)
    }
}

/// A uniform value in `[lo, hi)` from a hash.
#[inline]
fn uniform_h(h: u64, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * unit(mix(h ^ 0xA5A5))
}

/// Hair weight: near the rim of the face and above the hairline.
fn hair(shape: &FaceShape, x: f64, y: f64) -> f64 {
    let smooth = |e0: f64, e1: f64, v: f64| {
        let t = ((v - e0) / (e1 - e0)).clamp(0.0, 1.0);
        t * t * (3.0 - 2.0 * t)
    };
    let [_, a, _, b] = shape.bounds();
    let hairline = -0.70 * b + 0.22 * b * (x / a) * (x / a);
    smooth(0.80, 0.93, shape.rim(x, y)).max(smooth(0.0, 0.008, hairline - y))
}

/// Pores: 1–4 px across (the profile's half-maximum width is about its radius), larger and
/// denser on the nose and cheeks, none on lips, eyelids and in the hair, sparser in the brows.
fn pores(shape: &FaceShape, sp: &SkinParams, p: f64) -> Spots {
    let regions = shape.regions;
    let seed = sp.seed;
    let cell = 4.6 * p;
    let per_cell = 4u64;
    let spacing = sp.pore_spacing * p;
    Spots::generate(shape.bounds(), cell, per_cell, mix(seed ^ 1), |h, x, y| {
        let [_, hx, hy] = shape.eval(x, y)?;
        let stretch = (1.0 + hx * hx + hy * hy).sqrt();
        let nose = regions.nose.weight(x, y);
        let cheek = regions.cheek.weight(x, y);
        let none = regions
            .lips
            .weight(x, y)
            .max(regions.eyelid.weight(x, y))
            .max(hair(shape, x, y));
        let density = (1.0 + 0.35 * value3(seed ^ 2, [x / 0.012, y / 0.012, 0.0]))
            * (1.0 + 0.5 * nose + 0.25 * cheek)
            * (1.0 - none)
            * (1.0 - 0.6 * regions.brow.weight(x, y));
        let expected = density * cell * cell * stretch / (spacing * spacing);
        if unit(h) * per_cell as f64 >= expected {
            return None;
        }
        let u = unit(mix(h));
        let size = 1.0 + 0.25 * nose + 0.1 * cheek;
        let r = (p * (0.95 + 2.75 * u * u) * size).min(cell);
        let strength = (0.35 + 0.65 * unit(mix(h ^ 3))) * (0.6 + 0.4 * u);
        Some(Spot {
            x,
            y,
            inv_r2: 1.0 / (r * r),
            depth: sp.pore_depth * strength,
            pit: -0.3 * r * strength,
        })
    })
}

/// Freckles (soft, light brown) and a rare raised mole.
fn freckles(shape: &FaceShape, sp: &SkinParams, p: f64) -> Spots {
    let regions = shape.regions;
    let cell = 9.0 * p;
    Spots::generate(shape.bounds(), cell, 2, mix(sp.seed ^ 4), |h, x, y| {
        let [_, hx, hy] = shape.eval(x, y)?;
        let stretch = (1.0 + hx * hx + hy * hy).sqrt();
        let mole = unit(mix(h ^ 9)) < 0.0004;
        let face = regions.nose.weight(x, y).max(regions.cheek.weight(x, y));
        let expected = sp.freckles * (0.25 + 1.75 * face) * (cell * cell) / (p * p) * stretch / 2.0;
        if !mole && unit(h) >= expected {
            return None;
        }
        let r = (if mole {
            uniform_h(h, 6.0, 9.0)
        } else {
            uniform_h(h, 2.5, 7.0)
        } * p)
            .min(cell);
        let (depth, pit) = if mole {
            (0.9, 0.3 * r)
        } else {
            (uniform_h(mix(h), 0.08, 0.3), 0.0)
        };
        Some(Spot {
            x,
            y,
            inv_r2: 1.0 / (r * r),
            depth,
            pit,
        })
    })
}

/// One atlas texel. The albedo is tone × exp(sum of log-darkening layers), blended into hair
/// near the rim and above the hairline.
fn texel(layers: &Layers<'_>, x: f64, y: f64) -> Texel {
    let (shape, sp, p) = (layers.shape, layers.params, layers.p);
    let Some([h, hx, hy]) = shape.eval(x, y) else {
        return Texel {
            albedo: sp.hair_tone,
            relief: 0.0,
            hx: 0.0,
            hy: 0.0,
        };
    };
    let r = &shape.regions;
    let pt = [x, y, -h];
    let s = sp.seed;
    let scaled = |k: f64| [pt[0] / k, pt[1] / k, pt[2] / k];
    let (nose, cheek, brow) = (
        r.nose.weight(x, y),
        r.cheek.weight(x, y),
        r.brow.weight(x, y),
    );
    let (lips, eyelid, forehead) = (
        r.lips.weight(x, y),
        r.eyelid.weight(x, y),
        r.forehead.weight(x, y),
    );

    // Low-frequency tone: blotches at centimetre scale, redder (darker in grey) cheeks and
    // nose, paler forehead.
    let blotch = fbm3(mix(s ^ 10), scaled(0.02), 3);
    let mut l = sp.blotch * blotch;
    l -= 0.07 * cheek + 0.05 * nose - 0.03 * forehead;
    // Fine "orange peel" relief everywhere.
    let mut relief = 0.12 * p * value3(mix(s ^ 16), scaled(2.2 * p));

    // Pores.
    let (dark, pits) = layers.pores.darkening(x, y, hx, hy);
    l -= dark;
    relief += pits;

    // Furrows: the polygonal micro-relief network, two scales of thin grooves along zero sets
    // of noise, fading in and out across the face (deeper where the tone is lighter).
    let smooth = 1.0 - eyelid.max(lips);
    // (Reusing the blotch noise for the fade saves a noise evaluation per texel.)
    let fade = (0.65 - 0.5 * blotch).clamp(0.2, 1.0);
    let f1 = ridge(value3(mix(s ^ 12), scaled(7.0 * p)), 0.13);
    let f2 = ridge(
        value3(
            mix(s ^ 13),
            [pt[1] / (11.0 * p), pt[2] / (11.0 * p), pt[0] / (11.0 * p)],
        ),
        0.1,
    );
    let furrow = sp.furrows * fade * smooth * (0.65 * f1 + 0.35 * f2);
    l -= furrow;
    relief -= 4.0 * p * furrow;

    // Forehead expression lines: a few wavy horizontal creases.
    if forehead > 0.0 && sp.lines > 0.0 {
        for k in 0..4u64 {
            let phase = unit(hash(&[s, 20, k])) * 6.0;
            let yk = r.forehead.centre_y()
                + 0.010 * (k as f64 - 1.5)
                + 0.0015 * (x / 0.017 + phase).sin();
            let d = (y - yk) / (0.8 * p);
            let crease =
                sp.lines * forehead * (-d * d).exp() * (0.5 + 0.5 * unit(hash(&[s, 21, k])));
            l -= crease;
            relief -= 5.0 * p * crease;
        }
    }

    // Freckles and moles.
    let (dark, bumps) = layers.freckles.darkening(x, y, hx, hy);
    l -= dark;
    relief += bumps;

    // Eyebrow hair: dark strokes along the brow.
    if brow > 0.0 {
        let ang = if x < 0.0 { -r.brow_angle } else { r.brow_angle };
        let (c, si) = (ang.cos(), ang.sin());
        let (u, v) = (c * x + si * y, -si * x + c * y);
        let strokes = ridge(
            value3(mix(s ^ 14), [u / (16.0 * p), v / (1.4 * p), 0.0]),
            0.45,
        );
        l -= brow * (0.35 + 0.8 * strokes);
        relief += brow * 0.4 * p * strokes;
    }

    // Lips darker, eyelids slightly darker, lashes along the lower rim of the closed lids.
    l -= 0.25 * lips + 0.08 * eyelid;
    let (er, below) = r.eyelid.radius(x, y);
    if below && (0.6..1.1).contains(&er) {
        let d = (er - 0.86) / 0.06;
        l -= 1.2 * (-d * d).exp();
    }
    let skin = (sp.tone * l.exp()).clamp(0.01, 0.95);

    let w = hair(shape, x, y);
    if w <= 0.0 {
        return Texel {
            albedo: skin,
            relief,
            hx,
            hy,
        };
    }
    // Hair: strands running down the head.
    let strands = ridge(
        value3(
            mix(s ^ 15),
            [x / (1.3 * p), y / (28.0 * p), pt[2] / (1.3 * p)],
        ),
        0.5,
    );
    let hair_albedo = sp.hair_tone * (0.55 + 0.9 * strands);
    Texel {
        albedo: skin + (hair_albedo - skin) * w,
        relief: relief + (0.5 * p * strands - relief) * w,
        hx,
        hy,
    }
}
