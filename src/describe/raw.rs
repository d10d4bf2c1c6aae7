//! `raw`: the patch itself at 32×32, the baseline every learned descriptor must beat.

use super::{check_buffers, Descriptor};
use crate::error::Result;
use crate::format::PATCH_BYTES;
use crate::load::gather::patch_to_f32;
use crate::load::Normalize;

/// Side of the downsampled patch.
const SIZE: usize = 32;
/// Descriptor length, 32 × 32.
const DIM: usize = SIZE * SIZE;

/// The 64×64 patch downsampled to 32×32 by the exact 2×2 mean
/// ([`patch_to_f32`](crate::load::gather::patch_to_f32)), row-major, minus its mean, scaled to
/// unit L2 norm. L2 distance between two such vectors is `sqrt(2 − 2·NCC)` of the 32×32
/// images, so `raw` is normalized cross-correlation in descriptor form. A constant patch gives
/// the zero vector. Dimension 1024.
#[derive(Clone, Copy, Debug, Default)]
pub struct RawDescriptor;

impl RawDescriptor {
    /// The `raw` descriptor.
    pub fn new() -> Self {
        RawDescriptor
    }
}

impl Descriptor for RawDescriptor {
    fn name(&self) -> &str {
        "raw"
    }

    fn dim(&self) -> usize {
        DIM
    }

    fn describe(&self, patches: &[u8], out: &mut [f32]) -> Result<()> {
        check_buffers("raw", DIM, patches, out)?;
        for (patch, o) in patches
            .chunks_exact(PATCH_BYTES)
            .zip(out.chunks_exact_mut(DIM))
        {
            // chunks_exact yields exactly PATCH_BYTES bytes, so the conversion cannot fail.
            let patch: &[u8; PATCH_BYTES] = patch.try_into().expect("chunk of PATCH_BYTES");
            // PerPatch: zero mean, population std 1, i.e. L2 norm sqrt(1024) = 32 (or all zeros).
            patch_to_f32(patch, SIZE, Normalize::PerPatch, o);
            o.iter_mut().for_each(|v| *v /= SIZE as f32);
        }
        Ok(())
    }
}
