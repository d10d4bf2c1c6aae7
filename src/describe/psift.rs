//! `psift`: a PSIFT-style descriptor with enlarged spatial support.

use super::sift::{SiftConfig, SiftDescriptor};
use super::Descriptor;
use crate::error::Result;
use crate::format::PATCH_BYTES;

/// `psift`, 512-d: the idea of PSIFT (pore-scale SIFT; D. Li, H. Zhou, K.-M. Lam, "High-
/// resolution face verification using pore-scale facial features", IEEE TIP 2015), the
/// descriptor that detected and matched the keypoints PorePatch V1 was built from.
///
/// PSIFT's observation is that a single pore is not distinctive but the layout of neighbouring
/// pores is stable across views, so it enlarges SIFT's support region and splits it into more
/// cells: 8×8 spatial cells × 8 orientations = 512 dimensions. Here the support is the whole
/// 64×64 patch (cells of 8×8 pixels, twice as many per side as `sift`'s 16-pixel cells), with
/// the same Gaussian window (σ = 32 px), trilinear voting and normalize–clip–renormalize
/// steps as [`SiftDescriptor`]; gradients at full resolution with a finer pre-smoothing
/// (σ ≈ 2.62 px, the Gaussian scale whose 3σ cells are the 8 px cells, so pore-sized
/// structure survives; `sift` smooths to σ_k = 5.33 px on the half-resolution octave), and a
/// clipping threshold scaled to the dimension (0.1 = 0.2·√(128/512)). Exact parameters:
/// [`SiftConfig::psift`].
///
/// Honest caveat: this follows the published idea, not the original code (which is not
/// public); detector-specific details of the paper (keypoint scale selection, the exact
/// support radius relative to the keypoint scale) do not apply to pre-extracted patches and
/// are not reproduced, so FPR95 values need not match the paper's 22.41 %.
#[derive(Clone, Debug)]
pub struct PsiftDescriptor(SiftDescriptor);

impl PsiftDescriptor {
    /// The `psift` descriptor.
    pub fn new() -> Self {
        PsiftDescriptor(SiftDescriptor::known("psift", SiftConfig::psift()))
    }

    /// The underlying configuration.
    pub fn config(&self) -> &SiftConfig {
        self.0.config()
    }

    /// The unnormalized histogram of one patch, as [`SiftDescriptor::histogram`].
    pub fn histogram(&self, patch: &[u8; PATCH_BYTES], out: &mut [f32]) -> Result<()> {
        self.0.histogram(patch, out)
    }
}

impl Default for PsiftDescriptor {
    fn default() -> Self {
        Self::new()
    }
}

impl Descriptor for PsiftDescriptor {
    fn name(&self) -> &str {
        self.0.name()
    }

    fn dim(&self) -> usize {
        self.0.dim()
    }

    fn describe(&self, patches: &[u8], out: &mut [f32]) -> Result<()> {
        self.0.describe(patches, out)
    }
}
