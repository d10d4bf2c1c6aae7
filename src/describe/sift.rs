//! `sift` and `rootsift`: Lowe's descriptor for a keypoint at the patch centre.

use super::hist::{Engine, Scratch};
use super::{check_buffers, l2_normalize, Descriptor};
use crate::error::{Error, Result};
use crate::format::{PATCH_BYTES, PATCH_SIZE};

/// Every parameter of the gradient-histogram family (`sift`, `rootsift`, `psift-m3`).
///
/// The descriptor of a 64×64 patch, computed as in Lowe (IJCV 2004) and VLFeat's
/// `vl_sift_calc_raw_descriptor` for a keypoint at the patch centre whose `cells × cells`
/// spatial grid covers the whole patch (cell side 64 / cells patch pixels). All σ are in
/// patch pixels.
///
/// 0. the octave image: as in Lowe's pyramid, gradients are sampled at the resolution of the
///    octave holding the keypoint scale: `octave` 0 = the 64×64 patch, 1 = the patch halved
///    by the exact 2×2 mean (32×32);
/// 1. pre-smoothing of the octave image: separable Gaussian of σ = `smoothing_sigma`
///    (radius ⌈3σ⌉ octave pixels, borders replicated; 0 = none);
/// 2. gradients by central differences ½(I[x+1] − I[x−1]), one-sided at the border; magnitude
///    √(gx² + gy²), orientation atan2(gy, gx) with y pointing down (a polynomial atan2, error
///    below 1e-6 rad);
/// 3. magnitude weighted by a Gaussian window centred on the patch, σ = `window_sigma` pixels
///    (Lowe: half the descriptor window width, 32 for the 64-pixel window; ∞ = no weighting);
/// 4. trilinear voting: bilinear over the two nearest cell centres in x and in y (votes for
///    cells outside the grid are dropped), linear over the two nearest of `orientations` bins
///    (bin k centred at k · 360°/orientations);
/// 5. L2 normalization, entries clipped at `clip` (Lowe: 0.2), L2 renormalization;
/// 6. with `root`: L1 normalization and element-wise square root (RootSIFT), which keeps unit
///    L2 norm.
///
/// There is no dominant-orientation rotation: PorePatch patches are extracted upright, already
/// aligned across views, so rotation invariance would only discard information. A patch with
/// no gradient (constant) gives the zero vector, never NaN. Layout: `[cell_y][cell_x][bin]`.
#[derive(Clone, Debug, PartialEq)]
pub struct SiftConfig {
    /// Octave image: 0 = 64×64, 1 = 32×32 (exact 2×2 mean).
    pub octave: u32,
    /// Spatial cells per side (1 to 16; the octave image side must be divisible by it).
    pub cells: usize,
    /// Orientation bins over 360° (1 to 36).
    pub orientations: usize,
    /// Pre-smoothing σ in pixels (0 to 8; 0 = none).
    pub smoothing_sigma: f32,
    /// Gaussian window σ in pixels (> 0; `f32::INFINITY` = uniform).
    pub window_sigma: f32,
    /// Clipping threshold after the first normalization (in (0, 1]; `None` = no clipping).
    pub clip: Option<f32>,
    /// RootSIFT: L1-normalize, then square root.
    pub root: bool,
}

impl SiftConfig {
    /// `sift`: 4×4 cells × 8 orientations = 128-d on octave 1 (32×32), σ_window = 32, clip
    /// 0.2, pre-smoothing σ = √((64/12)² − 1²) ≈ 5.24 patch px (2.62 octave px).
    ///
    /// The pre-smoothing is Lowe's, not an extra: SIFT samples gradients in the Gaussian
    /// scale-space image at the keypoint's scale σ_k, and its cells are 3σ_k wide, so a
    /// keypoint whose 4×4 cells of 16 px cover the patch has σ_k = 16/3 px, which lies in
    /// Lowe's octave 1 (σ_k / 2 ∈ [1.6, 3.2)); the octave image is taken to carry Lowe's nominal
    /// 0.5 pixel blur already. (On the demo data a light σ = 1 smoothing at full resolution
    /// instead gives FPR95 ≈ 58 %, worse than `raw`: at σ_k pixel noise is averaged out of the
    /// gradients.)
    pub fn sift() -> Self {
        SiftConfig {
            octave: 1,
            cells: 4,
            orientations: 8,
            smoothing_sigma: scale_space_sigma(4, 1, SIFT_MAGNIF),
            window_sigma: 32.0,
            clip: Some(0.2),
            root: false,
        }
    }

    /// `rootsift`: [`sift`](Self::sift) with `root`.
    pub fn rootsift() -> Self {
        SiftConfig {
            root: true,
            ..Self::sift()
        }
    }

    /// `psift-m3`: a 512-d descriptor of the SIFT family over the whole patch at full
    /// resolution (8×8 cells of 8 px × 8 orientations), the one this crate called `psift`
    /// before it followed the paper's code ([`PsiftDescriptor`](super::PsiftDescriptor)):
    /// SIFT's magnification 3 (σ_k = 8/3 px, pre-smoothing √((8/3)² − 0.5²) ≈ 2.62 px),
    /// σ_window = 32 px and clip 0.1 = 0.2·√(128/512) (Lowe's threshold at the same height
    /// relative to a uniform descriptor, whose entries are 1/√dim).
    pub fn psift_m3() -> Self {
        SiftConfig {
            octave: 0,
            cells: 8,
            smoothing_sigma: scale_space_sigma(8, 0, SIFT_MAGNIF),
            clip: Some(0.1),
            ..Self::sift()
        }
    }

    /// Length of the descriptor, cells² × orientations.
    pub fn dim(&self) -> usize {
        self.cells * self.cells * self.orientations
    }

    /// Checks every field against its documented range.
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str, value: String, rule: &str| {
            Err(Error::input(format!("SiftConfig.{what}"), value, rule))
        };
        if self.octave > 1 {
            return bad(
                "octave",
                self.octave.to_string(),
                "must be 0 (64×64) or 1 (32×32)",
            );
        }
        let side = PATCH_SIZE >> self.octave;
        if !(1..=16).contains(&self.cells) || !side.is_multiple_of(self.cells) {
            return bad(
                "cells",
                self.cells.to_string(),
                "must divide the octave image side (64 or 32) and be at most 16",
            );
        }
        if !(1..=36).contains(&self.orientations) {
            return bad(
                "orientations",
                self.orientations.to_string(),
                "must be 1 to 36",
            );
        }
        if !(0.0..=8.0).contains(&self.smoothing_sigma) {
            return bad(
                "smoothing_sigma",
                self.smoothing_sigma.to_string(),
                "must be 0 to 8 pixels",
            );
        }
        if self.window_sigma.is_nan() || self.window_sigma <= 0.0 {
            return bad(
                "window_sigma",
                self.window_sigma.to_string(),
                "must be > 0 (or infinite)",
            );
        }
        if let Some(c) = self.clip {
            if !(c > 0.0 && c <= 1.0) {
                return bad("clip", c.to_string(), "must be in (0, 1]");
            }
        }
        Ok(())
    }
}

/// Lowe's (and VLFeat's default) magnification: a cell is 3σ_k wide.
const SIFT_MAGNIF: f32 = 3.0;

/// Pre-smoothing (patch pixels) that brings an octave image with 0.5 octave-pixel blur to the
/// scale σ_k whose `magnif`·σ_k-wide cells tile the 64 px patch `cells` times:
/// √((64 / (magnif·cells))² − (0.5·2^octave)²).
fn scale_space_sigma(cells: usize, octave: u32, magnif: f32) -> f32 {
    let sigma_k = PATCH_SIZE as f32 / (magnif * cells as f32);
    let blur = 0.5 * (1u32 << octave) as f32;
    (sigma_k * sigma_k - blur * blur).sqrt()
}

/// The `sift` (128-d) and `rootsift` (128-d) descriptors, or any other [`SiftConfig`]; the
/// definition is in [`SiftConfig`]'s docs.
#[derive(Clone, Debug)]
pub struct SiftDescriptor {
    name: String,
    config: SiftConfig,
    engine: Engine,
}

impl SiftDescriptor {
    /// A descriptor named `name` with `config` (checked by [`SiftConfig::validate`]); tables
    /// are precomputed here, once.
    pub fn with_config(name: &str, config: SiftConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self::known(name, config))
    }

    /// `sift`: [`SiftConfig::sift`].
    pub fn sift() -> Self {
        Self::known("sift", SiftConfig::sift())
    }

    /// `rootsift`: [`SiftConfig::rootsift`].
    pub fn rootsift() -> Self {
        Self::known("rootsift", SiftConfig::rootsift())
    }

    /// `psift-m3`: [`SiftConfig::psift_m3`].
    pub fn psift_m3() -> Self {
        Self::known("psift-m3", SiftConfig::psift_m3())
    }

    /// A configuration already validated (or built in, valid by construction).
    pub(crate) fn known(name: &str, config: SiftConfig) -> Self {
        debug_assert!(config.validate().is_ok());
        let engine = Engine::new(&config);
        SiftDescriptor {
            name: name.to_string(),
            config,
            engine,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &SiftConfig {
        &self.config
    }

    /// The weighted, unnormalized histogram of one patch (steps 1–4 of [`SiftConfig`]) into
    /// `out` (length [`dim`](Descriptor::dim)): for analysis and tests.
    pub fn histogram(&self, patch: &[u8; PATCH_BYTES], out: &mut [f32]) -> Result<()> {
        check_buffers(&self.name, self.engine.dim(), patch, out)?;
        let mut scratch = self.engine.scratch();
        self.engine.histogram(patch, &mut scratch, out);
        Ok(())
    }

    /// Steps 5–6 of [`SiftConfig`] on one histogram, in place.
    fn finish(&self, v: &mut [f32]) {
        l2_normalize(v);
        if let Some(c) = self.config.clip {
            v.iter_mut().for_each(|x| *x = x.min(c));
            l2_normalize(v);
        }
        if self.config.root {
            let l1 = v.iter().map(|&x| f64::from(x)).sum::<f64>();
            if l1 > 0.0 {
                let inv = (1.0 / l1) as f32;
                v.iter_mut().for_each(|x| *x = (*x * inv).sqrt());
            }
        }
    }

    /// Describes a batch with caller-owned scratch.
    fn describe_with(&self, patches: &[u8], out: &mut [f32], s: &mut Scratch) {
        let dim = self.engine.dim();
        for (patch, o) in patches
            .chunks_exact(PATCH_BYTES)
            .zip(out.chunks_exact_mut(dim))
        {
            // chunks_exact yields exactly PATCH_BYTES bytes, so the conversion cannot fail.
            let patch: &[u8; PATCH_BYTES] = patch.try_into().expect("chunk of PATCH_BYTES");
            self.engine.histogram(patch, s, o);
            self.finish(o);
        }
    }
}

impl Descriptor for SiftDescriptor {
    fn name(&self) -> &str {
        &self.name
    }

    fn dim(&self) -> usize {
        self.engine.dim()
    }

    fn describe(&self, patches: &[u8], out: &mut [f32]) -> Result<()> {
        check_buffers(&self.name, self.engine.dim(), patches, out)?;
        let mut scratch = self.engine.scratch();
        self.describe_with(patches, out, &mut scratch);
        Ok(())
    }
}
