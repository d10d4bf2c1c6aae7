//! Batch gathers: copy many patches into one contiguous buffer, in parallel.

use rayon::prelude::*;

use super::Dataset;
use crate::error::{Error, Result};
use crate::format::{PATCH_BYTES, PATCH_SIZE};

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

/// Converts one 64×64 patch to `size`×`size` f32 (64 = copy, 32 = exact 2×2 mean), normalized.
pub fn patch_to_f32(patch: &[u8; PATCH_BYTES], size: usize, normalize: Normalize, out: &mut [f32]) {
    if size == PATCH_SIZE {
        for (o, &p) in out.iter_mut().zip(patch.iter()) {
            *o = f32::from(p);
        }
    } else {
        let half = PATCH_SIZE / 2;
        for r in 0..half {
            let top = &patch[2 * r * PATCH_SIZE..(2 * r + 1) * PATCH_SIZE];
            let bottom = &patch[(2 * r + 1) * PATCH_SIZE..(2 * r + 2) * PATCH_SIZE];
            for c in 0..half {
                let sum = u16::from(top[2 * c])
                    + u16::from(top[2 * c + 1])
                    + u16::from(bottom[2 * c])
                    + u16::from(bottom[2 * c + 1]);
                // Exact: sum ≤ 1020 and /4 is a power-of-two scaling in f32.
                out[r * half + c] = f32::from(sum) / 4.0;
            }
        }
    }
    match normalize {
        Normalize::None => {}
        Normalize::Unit => out.iter_mut().for_each(|v| *v /= 255.0),
        Normalize::PerPatch => {
            let n = out.len() as f64;
            let mean = out.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
            let var = out
                .iter()
                .map(|&v| (f64::from(v) - mean).powi(2))
                .sum::<f64>()
                / n;
            let std = var.sqrt();
            let scale = if std > 1e-12 { 1.0 / std } else { 0.0 };
            out.iter_mut()
                .for_each(|v| *v = ((f64::from(*v) - mean) * scale) as f32);
        }
    }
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
