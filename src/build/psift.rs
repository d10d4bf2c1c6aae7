//! PSIFT's keypoint detector with the PorePatch paper's own parameters (`get_sift/func_dog.m`,
//! `func_detect_dogss_pr.m`, `func_psift.m` in the paper's public code; reference notes §1.10):
//! the DoG detector of [`detect`](super::detect) configured as
//!
//! | parameter | value |
//! |---|---|
//! | octaves × levels | 3 × 8 (`O = 3`, `S = 8`, `omin = 0`) |
//! | σ0 | 2^(1/8) ≈ 1.0905 (pixels of the ×2 upsampled image), input blur 0.5 |
//! | extrema | DoG maxima only (dark pores) |
//! | peak threshold | `pr · (2^(1/S) − 1) / (2^(1/S) + 1)` on `[0, 1]` intensities, `pr` adaptive |
//! | pre-threshold | 0.8 × the peak threshold (VLFeat) |
//! | edge threshold | r = 3 |
//! | boundary | keypoints closer than 12σ (magnif 3 · σ · NBP 8 / 2) to the border dropped |
//! | upsampling | ×2 before detection, positions and scales halved after |
//!
//! and an adaptive *pore ratio* `pr`: searched, at most 60 iterations, until the keypoint count
//! is within ±10 % of a target (10,000 in the paper's data maker), the band relaxed to ±15 %
//! after 20 iterations and ±20 % after 40. The count falls monotonically as `pr` grows, so the
//! search brackets it (doubling `pr` until the count falls below the target, then geometric
//! bisection). Candidates are detected once at the lowest threshold and every iteration only
//! re-counts them (the two contrast tests per candidate), so the result is exactly [`detect_dog`] with
//! [`psift_dog_options`] at the `pr` found, for the price of one detection.
//!
//! Differences from the paper's code: it upsamples only inside a face mask
//! (`func_maskPadding`) with MATLAB's `imresize` (bicubic); here the whole image is upsampled
//! bilinearly (the builder has no face mask), and the search's update rule is ours (the band and
//! iteration limits are the paper's).

use serde::Serialize;

use super::detect::{
    detect_candidates, detect_dog, sort_and_truncate, Candidate, DogOptions, Keypoint, Polarity,
};
use super::image::GrayImage;
use crate::error::{Error, Result};

/// PSIFT's levels per octave.
pub const PSIFT_LEVELS: usize = 8;
/// The paper's target keypoint count per image.
pub const PSIFT_TARGET: usize = 10_000;
/// The smallest pore ratio searched (a threshold of about 4e-5, below 8-bit quantization).
const MIN_PORE_RATIO: f32 = 1e-3;
/// Iteration limits of the band schedule: ±10 % before 20, ±15 % before 40, ±20 % up to 60.
const BAND_SCHEDULE: [(u32, f32); 3] = [(20, 0.10), (40, 0.15), (60, 0.20)];

/// The peak threshold of pore ratio `pr`: `pr · (2^(1/8) − 1) / (2^(1/8) + 1)`.
pub fn pore_ratio_threshold(pore_ratio: f32) -> f32 {
    let k = 2f32.powf(1.0 / PSIFT_LEVELS as f32);
    pore_ratio * (k - 1.0) / (k + 1.0)
}

/// [`DogOptions`] of PSIFT's detector at pore ratio `pr` (the table in the [module docs](self)).
pub fn psift_dog_options(pore_ratio: f32) -> DogOptions {
    DogOptions {
        sigma0: 2f32.powf(1.0 / PSIFT_LEVELS as f32),
        scales_per_octave: PSIFT_LEVELS,
        octaves: 3,
        contrast_threshold: pore_ratio_threshold(pore_ratio),
        edge_threshold: 3.0,
        max_keypoints: None,
        border: 0,
        polarity: Polarity::Maxima,
        pre_threshold: 0.8,
        border_scale: 12.0,
        upsample: true,
    }
}

/// Options of [`detect_psift`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PsiftOptions {
    /// Keypoints wanted per image (paper: 10,000).
    pub target: usize,
    /// Upsample ×2 before detection (paper: yes). Off, detection is about 4× cheaper and finds
    /// only pores of σ ≳ 1.1 px.
    pub upsample: bool,
}

impl Default for PsiftOptions {
    fn default() -> Self {
        PsiftOptions {
            target: PSIFT_TARGET,
            upsample: true,
        }
    }
}

impl PsiftOptions {
    /// Checks the options.
    pub fn validate(&self) -> Result<()> {
        if !(1..=10_000_000).contains(&self.target) {
            return Err(Error::input(
                "PsiftOptions.target",
                self.target,
                "must be 1 to 10,000,000 keypoints",
            ));
        }
        Ok(())
    }

    fn dog_options(&self, pore_ratio: f32) -> DogOptions {
        DogOptions {
            upsample: self.upsample,
            ..psift_dog_options(pore_ratio)
        }
    }
}

/// The result of [`detect_psift`].
#[derive(Debug, Clone, PartialEq)]
pub struct PsiftDetection {
    /// The keypoints, in [`detect_dog`]'s order.
    pub keypoints: Vec<Keypoint>,
    /// The pore ratio chosen.
    pub pore_ratio: f32,
    /// Its peak threshold ([`pore_ratio_threshold`]).
    pub threshold: f32,
    /// Search iterations used (0 when even the lowest threshold gives too few keypoints).
    pub iterations: u32,
    /// Whether the count is within the band of the iteration it stopped at; otherwise the
    /// closest count seen is returned.
    pub in_band: bool,
}

/// PSIFT's detector: the pore ratio searched for `opts.target` keypoints (see the
/// [module docs](self)). Deterministic; an image too small or flat for any keypoint gives an
/// empty list.
pub fn detect_psift(img: &GrayImage, opts: &PsiftOptions) -> Result<PsiftDetection> {
    opts.validate()?;
    let floor = opts.dog_options(MIN_PORE_RATIO);
    let candidates = detect_candidates(img, &floor);
    let search = search_pore_ratio(&candidates, opts.target, floor.pre_threshold);
    let threshold = pore_ratio_threshold(search.pore_ratio);
    let kept = candidates
        .iter()
        .filter(|c| c.passes(threshold, floor.pre_threshold))
        .map(|c| c.keypoint)
        .collect();
    Ok(PsiftDetection {
        keypoints: sort_and_truncate(kept, None),
        pore_ratio: search.pore_ratio,
        threshold,
        iterations: search.iterations,
        in_band: search.in_band,
    })
}

struct Search {
    pore_ratio: f32,
    iterations: u32,
    in_band: bool,
}

/// The band half-width (fraction of the target) at 0-based iteration `i`, `None` past the last.
fn band(i: u32) -> Option<f32> {
    BAND_SCHEDULE
        .iter()
        .find(|(limit, _)| i < *limit)
        .map(|(_, b)| *b)
}

fn search_pore_ratio(candidates: &[Candidate], target: usize, pre: f32) -> Search {
    let count = |pr: f32| {
        let t = pore_ratio_threshold(pr);
        candidates.iter().filter(|c| c.passes(t, pre)).count()
    };
    let target_f = target as f64;
    let miss = |n: usize| (n as f64 - target_f).abs();
    let at_floor = count(MIN_PORE_RATIO);
    let mut best = (MIN_PORE_RATIO, at_floor);
    // Too few keypoints even at the lowest threshold: all of them.
    if (at_floor as f64) < target_f * (1.0 - BAND_SCHEDULE[2].1 as f64) {
        return Search {
            pore_ratio: MIN_PORE_RATIO,
            iterations: 0,
            in_band: false,
        };
    }
    let (mut lo, mut hi) = (MIN_PORE_RATIO, None::<f32>);
    let mut pr = 1.0f32;
    let mut i = 0;
    while let Some(b) = band(i) {
        let n = count(pr);
        i += 1;
        if miss(n) < miss(best.1) {
            best = (pr, n);
        }
        if miss(n) <= b as f64 * target_f {
            return Search {
                pore_ratio: pr,
                iterations: i,
                in_band: true,
            };
        }
        if n > target {
            lo = pr;
        } else {
            hi = Some(pr);
        }
        pr = match hi {
            None => pr * 2.0,
            Some(h) => (lo * h).sqrt(),
        };
    }
    Search {
        pore_ratio: best.0,
        iterations: i,
        in_band: false,
    }
}

/// The keypoint detector of the builder and of `porepatch features`.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum KeypointDetector {
    /// [`detect_dog`] with fixed options.
    Dog(DogOptions),
    /// [`detect_psift`]: PSIFT's detector with its adaptive threshold.
    Psift(PsiftOptions),
}

impl KeypointDetector {
    /// Checks the options.
    pub fn validate(&self) -> Result<()> {
        match self {
            KeypointDetector::Dog(o) => o.validate(),
            KeypointDetector::Psift(o) => o.validate(),
        }
    }

    /// Detects keypoints in `img`, in [`detect_dog`]'s order.
    pub fn detect(&self, img: &GrayImage) -> Result<Vec<Keypoint>> {
        match self {
            KeypointDetector::Dog(o) => {
                o.validate()?;
                Ok(detect_dog(img, o))
            }
            KeypointDetector::Psift(o) => Ok(detect_psift(img, o)?.keypoints),
        }
    }
}
