//! `psift` and `psift-m3`: PSIFT's 512-d descriptor with enlarged spatial support.

use super::sift::{SiftConfig, SiftDescriptor};
use super::Descriptor;
use crate::error::Result;
use crate::format::PATCH_BYTES;

/// `psift`, 512-d: PSIFT (pore-scale SIFT; D. Li, H. Zhou, K.-M. Lam, "High-resolution face
/// verification using pore-scale facial features", IEEE TIP 2015) with the parameters of the
/// PorePatch paper's own code (`func_psift.m`): VLFeat's SIFT descriptor with 8×8 spatial bins,
/// 8 orientation bins, magnification 6 and the orientation fixed to 0 (upright).
///
/// PSIFT's observation is that a single pore is not distinctive but the layout of neighbouring
/// pores is stable across views, so it splits a large support into more cells. Here the 8×8
/// grid covers the whole 64×64 patch (cells of 8 px); magnification 6 makes the keypoint scale
/// σ_k = 8/6 px, so gradients are taken after a light pre-smoothing (σ ≈ 1.236 px, which keeps
/// pore-sized structure), weighted by a Gaussian window of σ = 32 px and voted trilinearly,
/// then normalized, clipped at 0.2 and renormalized, exactly as [`SiftDescriptor`] does.
/// Exact parameters: [`SiftConfig::psift`]. `psift-m3` ([`PsiftDescriptor::m3`]) is the
/// variant with SIFT's magnification 3 that this crate shipped as `psift` before.
///
/// What does not carry over to pre-extracted patches: the paper describes each keypoint at its
/// detected scale (support `6σ` per cell); a PorePatch patch has one fixed scale, so the grid is
/// fitted to the patch instead.
#[derive(Clone, Debug)]
pub struct PsiftDescriptor(SiftDescriptor);

impl PsiftDescriptor {
    /// The `psift` descriptor.
    pub fn new() -> Self {
        PsiftDescriptor(SiftDescriptor::known("psift", SiftConfig::psift()))
    }

    /// The `psift-m3` descriptor ([`SiftConfig::psift_m3`]).
    pub fn m3() -> Self {
        PsiftDescriptor(SiftDescriptor::known("psift-m3", SiftConfig::psift_m3()))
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
