//! Pore-scale keypoints: a built-in difference-of-Gaussians detector and a keypoint list reader.
//!
//! The detector follows Lowe's SIFT detector with the changes PSIFT makes for skin pores: only
//! fine scales are searched (a few octaves starting below 1 px, no coarse octaves), the contrast
//! threshold is low (pores are faint), and both DoG maxima and minima are kept (with
//! `D = L(kσ) − L(σ)`, a dark pore on lighter skin is a maximum, a bright speck a minimum).
//! The steps are:
//!
//! 1. intensities scaled to `[0, 1]`, the input assumed to carry a blur of 0.5 px;
//! 2. per octave, `scales_per_octave + 3` Gaussian levels by incremental separable blur, and
//!    their differences (the DoG stack); octave `o + 1` starts from level `scales_per_octave`
//!    of octave `o`, decimated by 2;
//! 3. candidates: strict 3×3×3 extrema (maxima and minima, or maxima only with
//!    [`Polarity::Maxima`]) of the DoG with `|D| > pre_threshold · contrast_threshold`;
//! 4. refinement: quadratic (Taylor) fit of `D` in `(x, y, scale)`, moving to the neighbouring
//!    pixel while a spatial offset exceeds 0.5 (at most 5 fits; the layer is kept, as in
//!    VLFeat), rejection of fits with an offset of 1.5 samples or more, then rejection of low
//!    contrast (`|D(x̂)| < contrast_threshold`) and of edge responses (principal curvature
//!    ratio of the 2×2 spatial Hessian above `edge_threshold`);
//! 5. final position: per axis, the vertex of a Gaussian (log-parabola) through the three DoG
//!    samples where they share a sign, else the quadratic offset. On rendered Gaussian pores of
//!    σ 1–2 px this localises to about 0.1 px (the quadratic alone: up to ~0.4 px).
//!
//! With `upsample` the stack is built on the image upsampled ×2 and positions and scales are
//! halved at the end; `border_scale` adds a scale-proportional border. PSIFT's own detector
//! (3 octaves × 8 levels, maxima only, an adaptive threshold searched for a keypoint count) is
//! these options plus a threshold search: [`psift`](super::psift).
//!
//! The result is deterministic: the blur and the candidate search run in parallel over rows, but
//! each row's output has a fixed place, and the final list is sorted by a total order.

use std::path::Path;

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use super::image::GrayImage;
use crate::error::{Error, Result};

/// Blur already present in the input image (pixel integration), as in Lowe's SIFT.
const INPUT_BLUR: f32 = 0.5;
/// Maximum number of quadratic fits during sub-pixel refinement (Lowe, VLFeat: 5).
const MAX_REFINE_STEPS: usize = 5;
/// Upper bounds on the stack size, so absurd options cannot exhaust memory.
const MAX_SCALES_PER_OCTAVE: usize = 32;
const MAX_OCTAVES: usize = 16;

/// Parameters of [`detect_dog`].
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DogOptions {
    /// Scale (Gaussian σ, in input pixels) of the finest detection level. Blobs of σ from about
    /// `sigma0` to `sigma0 · 2^octaves` are found. The default 0.8 sits just below the finest
    /// pores of interest (σ ≈ 1 px): a blob is a scale-space extremum only if a level finer than
    /// its own scale exists, so `sigma0 = 1.0` would miss σ = 1 pores.
    pub sigma0: f32,
    /// Detection levels per octave (Lowe: 3).
    pub scales_per_octave: usize,
    /// Number of octaves. Keep it small (2–3): pores are fine-scale structures, and coarse
    /// octaves only add wrinkles, moles and hair.
    pub octaves: usize,
    /// Minimum `|D|` of the refined extremum, on intensities scaled to `[0, 1]`. The default
    /// 0.005 is deliberately low (PSIFT's point: pores have little contrast); a Gaussian pore of
    /// amplitude `A` peaks near `|D| ≈ 0.11 A` with 3 scales per octave, so this keeps pores
    /// darker than their surroundings by about 11 of 255 grey levels. The price is noise
    /// sensitivity: on smooth skin, i.i.d. pixel noise up to σ ≈ 1.4 grey levels gives
    /// essentially no detections, σ ≈ 1.7 a few per thousand pixels, σ ≈ 3 swamps the
    /// pores; raise the threshold (or denoise) for noisier captures.
    pub contrast_threshold: f32,
    /// Maximum ratio of principal curvatures (Lowe's `r`, default 10); elongated responses
    /// (edges, wrinkles) above it are rejected. Must be ≥ 1.
    pub edge_threshold: f32,
    /// Keep at most this many keypoints (the strongest, in output order); `None` keeps all.
    pub max_keypoints: Option<usize>,
    /// Reject keypoints closer than this many pixels to the image border (array coordinates:
    /// `border <= x - 0.5 <= width - 1 - border`, same for y). The DoG near the border is
    /// shaped by edge replication, not by the skin.
    pub border: u32,
    /// Which extrema are keypoints: both (default) or DoG maxima only (dark blobs: PSIFT).
    #[serde(skip_serializing_if = "Polarity::is_both")]
    pub polarity: Polarity,
    /// Candidates need a sample `|D| > pre_threshold · contrast_threshold` before refinement
    /// (default 0.5; VLFeat and PSIFT: 0.8). In (0, 1].
    #[serde(skip_serializing_if = "is_default_pre_threshold")]
    pub pre_threshold: f32,
    /// Additionally reject keypoints closer than `border_scale · scale` pixels to the border
    /// (default 0 = off; PSIFT: 12, the half-width magnif·σ·NBP/2 of its descriptor support
    /// with magnif 3 and NBP 8).
    #[serde(skip_serializing_if = "is_zero")]
    pub border_scale: f32,
    /// Detect on the image upsampled ×2 (bilinear, pixel centres aligned: upsampled pixel `j`
    /// is centred at input coordinate `(j + 0.5) / 2`), then halve positions and scales, as
    /// PSIFT does; `sigma0` is then in upsampled pixels and the upsampled image is taken to
    /// carry the 0.5 px input blur, as VLFeat is told.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub upsample: bool,
}

/// Which DoG extrema [`detect_dog`] keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Polarity {
    /// Maxima and minima (dark and bright blobs).
    #[default]
    Both,
    /// Maxima only: with `D = L(kσ) − L(σ)`, dark blobs (pores) on lighter skin.
    Maxima,
}

impl Polarity {
    fn is_both(&self) -> bool {
        *self == Polarity::Both
    }
}

const DEFAULT_PRE_THRESHOLD: f32 = 0.5;

fn is_default_pre_threshold(v: &f32) -> bool {
    *v == DEFAULT_PRE_THRESHOLD
}

fn is_zero(v: &f32) -> bool {
    *v == 0.0
}

impl Default for DogOptions {
    fn default() -> Self {
        DogOptions {
            sigma0: 0.8,
            scales_per_octave: 3,
            octaves: 2,
            contrast_threshold: 0.005,
            edge_threshold: 10.0,
            max_keypoints: None,
            border: 4,
            polarity: Polarity::Both,
            pre_threshold: DEFAULT_PRE_THRESHOLD,
            border_scale: 0.0,
            upsample: false,
        }
    }
}

impl DogOptions {
    /// Checks the options; [`detect_dog`] returns no keypoints for options that fail this.
    pub fn validate(&self) -> Result<()> {
        if !(self.sigma0.is_finite() && self.sigma0 > 0.0 && self.sigma0 <= 1e3) {
            return Err(Error::input(
                "DogOptions.sigma0",
                self.sigma0,
                "must be finite and in (0, 1000]",
            ));
        }
        if !(1..=MAX_SCALES_PER_OCTAVE).contains(&self.scales_per_octave) {
            return Err(Error::input(
                "DogOptions.scales_per_octave",
                self.scales_per_octave,
                format!("must be in 1..={MAX_SCALES_PER_OCTAVE}"),
            ));
        }
        if !(1..=MAX_OCTAVES).contains(&self.octaves) {
            return Err(Error::input(
                "DogOptions.octaves",
                self.octaves,
                format!("must be in 1..={MAX_OCTAVES}"),
            ));
        }
        if !(self.contrast_threshold.is_finite() && self.contrast_threshold >= 0.0) {
            return Err(Error::input(
                "DogOptions.contrast_threshold",
                self.contrast_threshold,
                "must be finite and >= 0",
            ));
        }
        if !(self.edge_threshold.is_finite() && self.edge_threshold >= 1.0) {
            return Err(Error::input(
                "DogOptions.edge_threshold",
                self.edge_threshold,
                "must be finite and >= 1",
            ));
        }
        if !(self.pre_threshold > 0.0 && self.pre_threshold <= 1.0) {
            return Err(Error::input(
                "DogOptions.pre_threshold",
                self.pre_threshold,
                "must be in (0, 1]",
            ));
        }
        if !(self.border_scale.is_finite() && (0.0..=1e3).contains(&self.border_scale)) {
            return Err(Error::input(
                "DogOptions.border_scale",
                self.border_scale,
                "must be finite and in [0, 1000]",
            ));
        }
        Ok(())
    }
}

/// A detected or loaded keypoint, in COLMAP pixel coordinates (`x = col + 0.5`,
/// `y = row + 0.5`; the centre of the top-left pixel is `(0.5, 0.5)`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    /// Horizontal position in pixels.
    pub x: f32,
    /// Vertical position in pixels.
    pub y: f32,
    /// Gaussian σ of the detection, in input pixels (0 when unknown, e.g. loaded without it).
    pub scale: f32,
    /// Strength: `|D|` of the refined DoG extremum on `[0, 1]` intensities (0 when unknown).
    pub response: f32,
}

/// Detects DoG blob keypoints (bright and dark) in `img`; see the [module docs](self).
///
/// Output order is deterministic: by `response` descending, then `y`, `x`, `scale` ascending;
/// exact duplicates are removed, then the list is truncated to `opts.max_keypoints`.
/// Returns an empty list, never panics, for images smaller than 3×3, inconsistent images
/// (`data.len() != width * height`) and options rejected by [`DogOptions::validate`].
/// Non-finite pixel values produce no keypoints near them.
pub fn detect_dog(img: &GrayImage, opts: &DogOptions) -> Vec<Keypoint> {
    if opts.max_keypoints == Some(0) {
        return Vec::new();
    }
    let found = detect_candidates(img, opts)
        .into_iter()
        .map(|c| c.keypoint)
        .collect();
    sort_and_truncate(found, opts.max_keypoints)
}

/// A refined keypoint with the two values the contrast tests look at, so that the keypoints of
/// any higher threshold can be selected without detecting again ([`Candidate::passes`]).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Candidate {
    pub keypoint: Keypoint,
    /// `|D|` at the starting sample (the pre-threshold test).
    pub sample: f32,
    /// `|D(x̂)|` of the refined extremum (the contrast test).
    pub contrast: f64,
}

impl Candidate {
    /// Whether [`detect_dog`] with `contrast_threshold = threshold` (and the same other options)
    /// finds this keypoint: exactly its two contrast tests.
    pub fn passes(&self, threshold: f32, pre_threshold: f32) -> bool {
        self.sample > pre_threshold * threshold && self.contrast >= threshold as f64
    }
}

/// [`detect_dog`]'s output order: response descending, then `y`, `x`, `scale`; duplicates
/// removed; at most `max` kept.
pub(crate) fn sort_and_truncate(mut found: Vec<Keypoint>, max: Option<usize>) -> Vec<Keypoint> {
    found.sort_by(|a, b| {
        b.response
            .total_cmp(&a.response)
            .then(a.y.total_cmp(&b.y))
            .then(a.x.total_cmp(&b.x))
            .then(a.scale.total_cmp(&b.scale))
    });
    found.dedup();
    if let Some(n) = max {
        found.truncate(n);
    }
    found
}

/// Every keypoint that passes `opts` (`max_keypoints` ignored), unordered.
pub(crate) fn detect_candidates(img: &GrayImage, opts: &DogOptions) -> Vec<Candidate> {
    if opts.validate().is_err() || !img.is_consistent() || img.width < 3 || img.height < 3 {
        return Vec::new();
    }
    let s = opts.scales_per_octave;
    let k = 2f32.powf(1.0 / s as f32);
    // Level j of every octave has σ = sigma0 · k^(j-1) in that octave's pixels: level 0 is one
    // step finer than the first detection level so that DoG layer 1 has a neighbour below.
    let sigmas: Vec<f32> = (0..s + 3)
        .map(|j| opts.sigma0 * k.powi(j as i32 - 1))
        .collect();

    let (mut w, mut h) = (img.width as usize, img.height as usize);
    let mut base: Vec<f32> = img.data.iter().map(|v| v / 255.0).collect();
    if opts.upsample {
        base = upsample2(&base, w, h);
        (w, h) = (2 * w, 2 * h);
    }
    if sigmas[0] > INPUT_BLUR {
        base = blur(
            &base,
            w,
            h,
            (sigmas[0] * sigmas[0] - INPUT_BLUR * INPUT_BLUR).sqrt(),
        );
    }

    let mut found = Vec::new();
    for octave in 0..opts.octaves {
        if w < 3 || h < 3 {
            break;
        }
        // DoG stack: dogs[j] = L_{j+1} - L_j, j = 0..=s+1. Only the previous Gaussian is kept
        // alive, plus level s as the seed of the next octave.
        let mut dogs: Vec<Vec<f32>> = Vec::with_capacity(s + 2);
        let mut next_seed = Vec::new();
        let mut prev = base;
        for j in 1..s + 3 {
            let inc = (sigmas[j] * sigmas[j] - sigmas[j - 1] * sigmas[j - 1]).sqrt();
            let cur = blur(&prev, w, h, inc);
            let mut d = vec![0f32; w * h];
            d.par_iter_mut()
                .zip(cur.par_iter().zip(prev.par_iter()))
                .for_each(|(d, (a, b))| *d = a - b);
            dogs.push(d);
            if j == s {
                next_seed = cur.clone();
            }
            prev = cur;
        }
        let stack = DogStack {
            dogs: &dogs,
            w,
            h,
            octave,
            halve: opts.upsample,
        };
        found.extend(stack.keypoints(opts, img));
        if octave + 1 == opts.octaves {
            break;
        }

        // Level s has σ = 2·sigma0/k, i.e. sigma0/k = level 0 after halving the resolution.
        let (nw, nh) = (w.div_ceil(2), h.div_ceil(2));
        base = downsample(&next_seed, w, nw, nh);
        w = nw;
        h = nh;
    }
    found
}

/// One octave's DoG layers with the geometry needed to map back to input pixels.
struct DogStack<'a> {
    dogs: &'a [Vec<f32>],
    w: usize,
    h: usize,
    octave: usize,
    /// The stack was built on the input upsampled ×2: positions and scales are halved.
    halve: bool,
}

impl DogStack<'_> {
    #[inline]
    fn at(&self, layer: usize, r: usize, c: usize) -> f32 {
        self.dogs[layer][r * self.w + c]
    }

    /// Candidates of detection layers 1..=s, refined and filtered, in row order per layer.
    fn keypoints(&self, opts: &DogOptions, img: &GrayImage) -> Vec<Candidate> {
        let s = self.dogs.len() - 2;
        let pre = opts.pre_threshold * opts.contrast_threshold;
        let maxima_only = opts.polarity == Polarity::Maxima;
        let rows: Vec<(usize, usize)> = (1..=s)
            .flat_map(|layer| (1..self.h - 1).map(move |r| (layer, r)))
            .collect();
        rows.par_iter()
            .flat_map_iter(|&(layer, r)| {
                let mut out = Vec::new();
                for c in 1..self.w - 1 {
                    let v = self.at(layer, r, c);
                    if v.abs() > pre
                        && !(maxima_only && v <= 0.0)
                        && self.is_extremum(layer, r, c, v)
                    {
                        if let Some((keypoint, contrast)) = self.refine(layer, r, c, opts, img) {
                            out.push(Candidate {
                                keypoint,
                                sample: v.abs(),
                                contrast,
                            });
                        }
                    }
                }
                out
            })
            .collect()
    }

    /// Strict maximum or minimum over the 26 neighbours (NaN never qualifies).
    fn is_extremum(&self, layer: usize, r: usize, c: usize, v: f32) -> bool {
        let w = self.w;
        let mut is_max = true;
        let mut is_min = true;
        // Same layer first: it rejects most pixels for the price of 8 reads.
        for l in [layer, layer - 1, layer + 1] {
            let d = &self.dogs[l];
            for rr in r - 1..=r + 1 {
                let line = &d[rr * w + c - 1..rr * w + c + 2];
                for (i, &n) in line.iter().enumerate() {
                    if l == layer && rr == r && i == 1 {
                        continue;
                    }
                    is_max &= v > n;
                    is_min &= v < n;
                }
            }
            if !is_max && !is_min {
                return false;
            }
        }
        is_max || is_min
    }

    /// Gradient and Hessian of D by central differences at an interior sample.
    fn derivatives(&self, l: usize, r: usize, c: usize) -> (Vector3<f64>, Matrix3<f64>) {
        let d = |l: usize, r: usize, c: usize| self.at(l, r, c) as f64;
        let v2 = 2.0 * d(l, r, c);
        let g = Vector3::new(
            0.5 * (d(l, r, c + 1) - d(l, r, c - 1)),
            0.5 * (d(l, r + 1, c) - d(l, r - 1, c)),
            0.5 * (d(l + 1, r, c) - d(l - 1, r, c)),
        );
        let dxx = d(l, r, c + 1) + d(l, r, c - 1) - v2;
        let dyy = d(l, r + 1, c) + d(l, r - 1, c) - v2;
        let dss = d(l + 1, r, c) + d(l - 1, r, c) - v2;
        let dxy = 0.25
            * (d(l, r + 1, c + 1) - d(l, r + 1, c - 1) - d(l, r - 1, c + 1) + d(l, r - 1, c - 1));
        let dxs = 0.25
            * (d(l + 1, r, c + 1) - d(l + 1, r, c - 1) - d(l - 1, r, c + 1) + d(l - 1, r, c - 1));
        let dys = 0.25
            * (d(l + 1, r + 1, c) - d(l + 1, r - 1, c) - d(l - 1, r + 1, c) + d(l - 1, r - 1, c));
        let hess = Matrix3::new(dxx, dxy, dxs, dxy, dyy, dys, dxs, dys, dss);
        (g, hess)
    }

    /// Sub-pixel/sub-scale refinement plus contrast, edge and border tests.
    fn refine(
        &self,
        layer: usize,
        r: usize,
        c: usize,
        opts: &DogOptions,
        img: &GrayImage,
    ) -> Option<(Keypoint, f64)> {
        let s = self.dogs.len() - 2;
        let (mut r, mut c) = (r, c);
        let l = layer;
        // VLFeat-style refinement: move only in space. Moving in scale
        // as in Lowe's paper makes blobs whose scale lies halfway between two layers bounce
        // between them until the step limit, losing exactly the well-defined pores.
        // The fit used: the converged one, or else the visited one with the smallest spatial
        // offset (the likeliest to describe the extremum when fits disagree).
        let mut fit: Option<(Vector3<f64>, Vector3<f64>, usize, usize)> = None;
        let spatial = |x: &Vector3<f64>| x[0].abs().max(x[1].abs());
        let mut came_from = None;
        for _ in 0..MAX_REFINE_STEPS {
            let (g, hess) = self.derivatives(l, r, c);
            let x = hess.lu().solve(&(-g))?;
            if !x.iter().all(|v| v.is_finite()) {
                return None;
            }
            let step = |off: f64, pos: usize, len: usize| -> usize {
                if off > 0.5 && pos + 2 < len {
                    pos + 1
                } else if off < -0.5 && pos > 1 {
                    pos - 1
                } else {
                    pos
                }
            };
            let next = (step(x[1], r, self.h), step(x[0], c, self.w));
            if next == (r, c) {
                fit = Some((x, g, r, c));
                break;
            }
            if fit.is_none_or(|(best, ..)| spatial(&x) < spatial(&best)) {
                fit = Some((x, g, r, c));
            }
            // An extremum halfway between two pixels makes both fits point at the other one.
            if Some(next) == came_from {
                break;
            }
            came_from = Some((r, c));
            (r, c) = next;
        }
        let (offset, grad, r, c) = fit?;
        // Offsets this large mean the quadratic model does not describe a nearby extremum.
        if offset.iter().any(|v| v.abs() >= 1.5) {
            return None;
        }
        debug_assert!((1..=s).contains(&l));

        let contrast = self.at(l, r, c) as f64 + 0.5 * grad.dot(&offset);
        if contrast.is_nan() || contrast.abs() < opts.contrast_threshold as f64 {
            return None;
        }

        // Edge test on the 2×2 spatial Hessian: tr²/det < (r+1)²/r, det > 0.
        let d = |r: usize, c: usize| self.at(l, r, c) as f64;
        let v2 = 2.0 * d(r, c);
        let dxx = d(r, c + 1) + d(r, c - 1) - v2;
        let dyy = d(r + 1, c) + d(r - 1, c) - v2;
        let dxy = 0.25 * (d(r + 1, c + 1) - d(r + 1, c - 1) - d(r - 1, c + 1) + d(r - 1, c - 1));
        let tr = dxx + dyy;
        let det = dxx * dyy - dxy * dxy;
        let e = opts.edge_threshold as f64;
        if !(det > 0.0 && tr * tr * e < (e + 1.0) * (e + 1.0) * det) {
            return None;
        }

        // Final position: a Gaussian (log-parabola) fit per axis where it applies. The DoG lobe
        // of a blob is close to a Gaussian, which a parabola fits poorly once the lobe is only
        // one or two samples wide (pores in the coarser octave): there the parabola biases the
        // offset by up to ~40 %, the log-parabola is nearly exact.
        let ox = gaussian_peak(d(r, c - 1), d(r, c), d(r, c + 1)).unwrap_or(offset[0]);
        let oy = gaussian_peak(d(r - 1, c), d(r, c), d(r + 1, c)).unwrap_or(offset[1]);

        // Octave pixel (c, r) is detection-image array pixel (c·2^o, r·2^o) (decimation keeps
        // even pixels); detection-image pixel j of a ×2 upsampled input is centred at input
        // coordinate (j + 0.5) / 2.
        let f = (1u64 << self.octave) as f64;
        let level = l as f64 + offset[2] - 1.0;
        let mut scale = opts.sigma0 as f64 * f * 2f64.powf(level / s as f64);
        let mut x = (c as f64 + ox) * f + 0.5;
        let mut y = (r as f64 + oy) * f + 0.5;
        if self.halve {
            (x, y, scale) = (x / 2.0, y / 2.0, scale / 2.0);
        }
        let b = (opts.border as f64).max(opts.border_scale as f64 * scale);
        let (col, row) = (x - 0.5, y - 0.5);
        let max_c = img.width as f64 - 1.0 - b;
        let max_r = img.height as f64 - 1.0 - b;
        if !(col >= b && col <= max_c && row >= b && row <= max_r) {
            return None;
        }
        let keypoint = Keypoint {
            x: x as f32,
            y: y as f32,
            scale: scale as f32,
            response: contrast.abs() as f32,
        };
        Some((keypoint, contrast.abs()))
    }
}

/// Sub-sample peak offset of three equally spaced samples `(a, b, c)` assuming a Gaussian
/// profile (exact for one): the vertex of the parabola through their logarithms. `None` unless
/// all three share the sign of a non-zero `b` and the log-profile is concave with the vertex
/// less than 1.5 samples away (the limit the quadratic fit uses too).
fn gaussian_peak(a: f64, b: f64, c: f64) -> Option<f64> {
    if !(a * b > 0.0 && c * b > 0.0) {
        return None;
    }
    let (la, lb, lc) = (a.abs().ln(), b.abs().ln(), c.abs().ln());
    let curvature = 2.0 * lb - la - lc;
    if curvature.is_nan() || curvature <= 1e-9 {
        return None;
    }
    let off = 0.5 * (lc - la) / curvature;
    (off.abs() < 1.5).then_some(off)
}

/// Normalised Gaussian taps for σ, radius ⌈3σ⌉ (at least 1).
fn gaussian_kernel(sigma: f32) -> Vec<f32> {
    let radius = ((3.0 * sigma).ceil() as usize).max(1);
    let inv = -0.5 / (sigma * sigma);
    let mut k: Vec<f32> = (0..=2 * radius)
        .map(|i| {
            let d = i as f32 - radius as f32;
            (d * d * inv).exp()
        })
        .collect();
    let sum: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= sum);
    k
}

/// Separable Gaussian blur with edge replication, parallel over rows.
fn blur(src: &[f32], w: usize, h: usize, sigma: f32) -> Vec<f32> {
    if sigma.is_nan() || sigma <= 1e-3 {
        return src.to_vec();
    }
    let k = gaussian_kernel(sigma);
    let radius = k.len() / 2;

    // Horizontal pass: interior columns without index clamping, the few edge columns with it.
    let mut tmp = vec![0f32; w * h];
    tmp.par_chunks_mut(w)
        .zip(src.par_chunks(w))
        .for_each(|(out, line)| {
            for (c, o) in out.iter_mut().enumerate() {
                *o = if c >= radius && c + radius < w {
                    let win = &line[c - radius..=c + radius];
                    win.iter().zip(&k).map(|(a, b)| a * b).sum()
                } else {
                    k.iter()
                        .enumerate()
                        .map(|(i, kv)| {
                            let cc = (c + i).saturating_sub(radius).min(w - 1);
                            kv * line[cc]
                        })
                        .sum()
                };
            }
        });

    // Vertical pass: accumulate whole source rows (contiguous, vectorisable).
    let mut out = vec![0f32; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(r, dst)| {
        for (i, kv) in k.iter().enumerate() {
            let rr = (r + i).saturating_sub(radius).min(h - 1);
            let line = &tmp[rr * w..rr * w + w];
            for (d, s) in dst.iter_mut().zip(line) {
                *d += kv * s;
            }
        }
    });
    out
}

/// Bilinear ×2 upsampling with pixel centres aligned: output pixel `j` samples input array
/// coordinate `(j + 0.5) / 2 − 0.5`, clamped to the image (edge replication).
fn upsample2(src: &[f32], w: usize, h: usize) -> Vec<f32> {
    // (input row/column below, the one after it, weight of the second); left of the first
    // pixel centre the edge is replicated.
    let taps = |j: usize, n: usize| -> (usize, usize, f32) {
        let u = (j as f32 + 0.5) / 2.0 - 0.5;
        if u <= 0.0 {
            return (0, 0, 0.0);
        }
        let i0 = (u.floor() as usize).min(n - 1);
        let i1 = (i0 + 1).min(n - 1);
        (i0, i1, u - i0 as f32)
    };
    let cols: Vec<(usize, usize, f32)> = (0..2 * w).map(|j| taps(j, w)).collect();
    let mut out = vec![0f32; 4 * w * h];
    out.par_chunks_mut(2 * w).enumerate().for_each(|(r, dst)| {
        let (r0, r1, fy) = taps(r, h);
        let (a, b) = (&src[r0 * w..r0 * w + w], &src[r1 * w..r1 * w + w]);
        for (d, &(c0, c1, fx)) in dst.iter_mut().zip(&cols) {
            let top = a[c0] + fx * (a[c1] - a[c0]);
            let bottom = b[c0] + fx * (b[c1] - b[c0]);
            *d = top + fy * (bottom - top);
        }
    });
    out
}

/// Keeps every second pixel in both directions (`nw × nh` output from a `w`-wide input).
fn downsample(src: &[f32], w: usize, nw: usize, nh: usize) -> Vec<f32> {
    let mut out = vec![0f32; nw * nh];
    out.par_chunks_mut(nw).enumerate().for_each(|(r, dst)| {
        let line = &src[2 * r * w..];
        for (c, d) in dst.iter_mut().enumerate() {
            *d = line[2 * c];
        }
    });
    out
}

/// Reads a keypoint list from a text file.
///
/// Format (UTF-8 text, one keypoint per line, fields separated by whitespace):
///
/// ```text
/// # comments start with '#' and run to the end of the line; blank lines are ignored
/// # x y [scale [response]]    (COLMAP pixel convention: top-left pixel centre = (0.5, 0.5))
/// 1023.25 611.5
/// 1030.75 640.0 1.6
/// 998.5   702.25 2.1 0.013
/// ```
///
/// `x` and `y` are required and must be finite; the optional `scale` must be finite and `>= 0`
/// and `response` finite; both default to 0 (unknown). More than four fields is an error.
/// Keypoints are returned in file order, so a keypoint's index is its position among the data
/// lines. Errors name the file and, for content errors, the 1-based line.
pub fn read_keypoints_file(path: &Path) -> Result<Vec<Keypoint>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let mut out = Vec::new();
    for (i, raw) in bytes.split(|&b| b == b'\n').enumerate() {
        let line_no = format!("line {}", i + 1);
        let text = std::str::from_utf8(raw)
            .map_err(|e| Error::parse(path, &line_no, format!("not valid UTF-8: {e}")))?;
        let content = text.split('#').next().unwrap_or("");
        // At most one field past the four allowed is kept: a line of many fields costs no more.
        let fields: Vec<&str> = content.split_whitespace().take(5).collect();
        if fields.is_empty() {
            continue;
        }
        if fields.len() < 2 || fields.len() > 4 {
            return Err(Error::parse(
                path,
                &line_no,
                format!(
                    "expected `x y [scale [response]]`, found {} field(s): {:?}",
                    content.split_whitespace().count(),
                    content.trim()
                ),
            ));
        }
        let num = |idx: usize, name: &str| -> Result<f32> {
            let f = fields[idx];
            let v: f32 = f.parse().map_err(|_| {
                Error::parse(path, &line_no, format!("{name} {f:?} is not a number"))
            })?;
            if !v.is_finite() {
                return Err(Error::parse(
                    path,
                    &line_no,
                    format!("{name} {f:?} is not finite"),
                ));
            }
            Ok(v)
        };
        let x = num(0, "x")?;
        let y = num(1, "y")?;
        let scale = if fields.len() > 2 {
            num(2, "scale")?
        } else {
            0.0
        };
        if scale < 0.0 {
            return Err(Error::parse(
                path,
                &line_no,
                format!("scale {scale} is negative"),
            ));
        }
        let response = if fields.len() > 3 {
            num(3, "response")?
        } else {
            0.0
        };
        out.push(Keypoint {
            x,
            y,
            scale,
            response,
        });
    }
    Ok(out)
}
