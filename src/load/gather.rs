//! Batch gathers: copy many patches into one contiguous buffer, in parallel.

use rayon::prelude::*;

use super::Dataset;
use crate::error::{Error, Result};
use crate::format::{PATCH_BYTES, PATCH_SIZE};

pub use super::to_f32::{patch_to_f32, patch_to_f32_reference};

/// Patches per parallel task: large enough to amortize scheduling, small enough to balance.
const CHUNK: usize = 64;

/// Pixel normalization for [`Dataset::gather_f32`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Normalize {
    /// Raw intensities, 0–255.
    None,
    /// Intensities / 255, in [0, 1].
    Unit,
    /// Per patch: subtract the mean, divide by the population standard deviation (a constant
    /// patch becomes all zeros), as L2Net/HardNet's input normalization.
    PerPatch,
}

/// Copies `source(indices[k])` to `out[k * 4096 ..]` for every k, in parallel. `source` must be
/// cheap and thread-safe; indices are checked by `source`.
pub fn gather_from<'a, F>(source: F, indices: &[u32], out: &mut [u8]) -> Result<()>
where
    F: Fn(u32) -> Result<&'a [u8; PATCH_BYTES]> + Sync,
{
    check_len("out", out.len(), indices.len() * PATCH_BYTES)?;
    out.par_chunks_mut(CHUNK * PATCH_BYTES)
        .zip(indices.par_chunks(CHUNK))
        .try_for_each(|(dst, idx)| {
            for (d, &i) in dst.chunks_exact_mut(PATCH_BYTES).zip(idx) {
                d.copy_from_slice(source(i)?);
            }
            Ok(())
        })
}

/// Like [`gather_from`], converting to f32 on the way.
pub fn gather_f32_from<'a, F>(
    source: F,
    indices: &[u32],
    size: usize,
    normalize: Normalize,
    out: &mut [f32],
) -> Result<()>
where
    F: Fn(u32) -> Result<&'a [u8; PATCH_BYTES]> + Sync,
{
    if size != PATCH_SIZE && size != PATCH_SIZE / 2 {
        return Err(Error::input("gather_f32 size", size, "must be 64 or 32"));
    }
    let per = size * size;
    check_len("out", out.len(), indices.len() * per)?;
    out.par_chunks_mut(CHUNK * per)
        .zip(indices.par_chunks(CHUNK))
        .try_for_each(|(dst, idx)| {
            for (d, &i) in dst.chunks_exact_mut(per).zip(idx) {
                patch_to_f32(source(i)?, size, normalize, d);
            }
            Ok(())
        })
}

fn check_len(what: &str, got: usize, want: usize) -> Result<()> {
    if got == want {
        Ok(())
    } else {
        Err(Error::input(
            format!("gather {what} buffer length"),
            got,
            format!("must be {want} for this many indices"),
        ))
    }
}

impl Dataset {
    /// Copies the patches `indices` into `out` (`indices.len() * 4096` bytes) in parallel.
    pub fn gather(&self, indices: &[u32], out: &mut [u8]) -> Result<()> {
        gather_from(|i| self.patch(i as usize), indices, out)
    }

    /// Copies the patches `indices` into `out` as f32, `size` × `size` each (64, or 32 = exact
    /// 2×2 mean), normalized.
    pub fn gather_f32(
        &self,
        indices: &[u32],
        size: usize,
        normalize: Normalize,
        out: &mut [f32],
    ) -> Result<()> {
        gather_f32_from(|i| self.patch(i as usize), indices, size, normalize, out)
    }
}
