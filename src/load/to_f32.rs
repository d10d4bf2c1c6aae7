//! Patch → f32 conversion, the step every training batch goes through.
//!
//! The documented formula (SPEC.md §6.2, [`patch_to_f32_reference`]): 64 = the pixels as f32;
//! 32 = the exact mean of each 2×2 block; then [`Normalize`]: `None`; `Unit` = `v / 255` (f32
//! division); `PerPatch` = `((v as f64 − mean) · (1 / std)) as f32` with the mean and the
//! population variance summed in f64, `std ≤ 1e-12` giving zeros.
//!
//! [`patch_to_f32`] computes the same bits faster: for every input the f64 sums of the reference
//! are exact (all terms are multiples of 2^-24 below 2^28, so at most 52 significant bits), hence
//! they equal the integer sums `S = Σ s`, `Q = Σ s²` of the block sums `s` scaled by powers of
//! two: `mean = S / (c·n)` and `var = (n·Q − S²) / (c²·n²)` with `c` = 4 (size 32) or 1 (size
//! 64). Each output is `d · (scale · 2^-12)` for the integer `d = 4096/c · (s − mean)·c`, which
//! rounds exactly like the reference's product because scaling by a power of two commutes with
//! rounding. The tests compare both on random and extreme patches bit for bit.

use super::Normalize;
use crate::format::{PATCH_BYTES, PATCH_SIZE};

/// Pixels of a 32×32 output.
const HALF_PIXELS: usize = PATCH_BYTES / 4;

/// Converts one 64×64 patch to `size`×`size` f32 (64 = copy, 32 = exact 2×2 mean), normalized,
/// bit-identical to [`patch_to_f32_reference`]. `size` must be 64 or 32 and `out` hold
/// `size²` values (checked by the callers; other sizes panic). On x86-64 CPUs with AVX-512 or
/// AVX2 the same code runs compiled for them (chosen at run time; the results are the same bits).
pub fn patch_to_f32(patch: &[u8; PATCH_BYTES], size: usize, normalize: Normalize, out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512bw")
        && std::arch::is_x86_feature_detected!("avx512vl")
        && std::arch::is_x86_feature_detected!("avx512dq")
    {
        // SAFETY: the only precondition of calling a function compiled with these features is
        // that the CPU has them, which was detected just above.
        return unsafe { convert_avx512(patch, size, normalize, out) };
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the only precondition of calling a function compiled with AVX2 enabled is
        // that the CPU has AVX2, which was detected on the line above.
        return unsafe { convert_avx2(patch, size, normalize, out) };
    }
    convert(patch, size, normalize, out);
}

/// [`convert`] compiled for AVX2 (wider integer and f64 lanes; no FMA, so the same roundings).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn convert_avx2(patch: &[u8; PATCH_BYTES], size: usize, normalize: Normalize, out: &mut [f32]) {
    convert(patch, size, normalize, out);
}

/// [`convert`] compiled for AVX-512 (twice the lanes of AVX2; no FMA either).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq")]
fn convert_avx512(patch: &[u8; PATCH_BYTES], size: usize, normalize: Normalize, out: &mut [f32]) {
    convert(patch, size, normalize, out);
}

/// The body of [`patch_to_f32`], inlined into each instruction-set variant.
#[inline(always)]
fn convert(patch: &[u8; PATCH_BYTES], size: usize, normalize: Normalize, out: &mut [f32]) {
    if size == PATCH_SIZE {
        let out: &mut [f32; PATCH_BYTES] = out.try_into().expect("out holds 64×64 values");
        match normalize {
            Normalize::PerPatch => per_patch(patch, 1, out),
            _ => {
                for (o, &p) in out.iter_mut().zip(patch) {
                    *o = f32::from(p);
                }
                unit(normalize, out);
            }
        }
    } else {
        assert_eq!(size, PATCH_SIZE / 2, "size must be 64 or 32");
        let out: &mut [f32; HALF_PIXELS] = out.try_into().expect("out holds 32×32 values");
        let mut sums = [0u16; HALF_PIXELS];
        block_sums(patch, &mut sums);
        match normalize {
            Normalize::PerPatch => per_patch(&sums, 4, out),
            _ => {
                for (o, &s) in out.iter_mut().zip(&sums) {
                    // Exact: s ≤ 1020 and /4 is a power-of-two scaling in f32.
                    *o = f32::from(s) * 0.25;
                }
                unit(normalize, out);
            }
        }
    }
}

/// `Unit`: divide by 255 (an f32 division, as the reference); `None`: nothing.
#[inline(always)]
fn unit(normalize: Normalize, out: &mut [f32]) {
    if normalize == Normalize::Unit {
        out.iter_mut().for_each(|v| *v /= 255.0);
    }
}

/// The sums of the 2×2 blocks of a 64×64 patch, row-major 32×32.
#[inline(always)]
fn block_sums(patch: &[u8; PATCH_BYTES], sums: &mut [u16; HALF_PIXELS]) {
    for (rows, out) in patch
        .chunks_exact(2 * PATCH_SIZE)
        .zip(sums.chunks_exact_mut(PATCH_SIZE / 2))
    {
        let (top, bottom) = rows.split_at(PATCH_SIZE);
        let mut pair = [0u16; PATCH_SIZE];
        for ((p, &t), &b) in pair.iter_mut().zip(top).zip(bottom) {
            *p = u16::from(t) + u16::from(b);
        }
        for (o, two) in out.iter_mut().zip(pair.chunks_exact(2)) {
            *o = two[0] + two[1];
        }
    }
}

/// Per-patch normalization of `n` integer values `s` that stand for `s / c` (`c` = 1 or 4).
#[inline(always)]
fn per_patch<T, const N: usize>(values: &[T; N], c: u64, out: &mut [f32; N])
where
    T: Copy + Into<u32>,
{
    // u32 sums cannot overflow: N · max(v)² ≤ max(1024 · 1020², 4096 · 255²) < 2^32. Two plain
    // reductions, so that they vectorize.
    let sum: u32 = values.iter().map(|&v| v.into()).sum();
    let squares: u32 = values
        .iter()
        .map(|&v| {
            let v: u32 = v.into();
            v * v
        })
        .sum();
    let (sum, squares) = (u64::from(sum), u64::from(squares));
    let n = N as u64;
    // Exact in u64 (n·Q ≤ 4096 · 4096 · 255² < 2^41) and in f64 (< 2^53).
    let spread = n * squares - sum * sum;
    let var = spread as f64 / (c * c * n * n) as f64;
    let std = var.sqrt();
    let scale = if std > 1e-12 { 1.0 / std } else { 0.0 };
    // v − mean = (n·s − S) / (c·n), and c·n = 4096 for both sizes.
    debug_assert_eq!(c * n, 4096);
    let step = scale / 4096.0;
    // |d| = |n·v − S| < 4096 · 1020 < 2^31: i32, which converts to f64 in SIMD lanes.
    let (n, sum) = (n as i32, sum as i32);
    for (o, &v) in out.iter_mut().zip(values) {
        let v: u32 = v.into();
        let d = n * v as i32 - sum;
        *o = (f64::from(d) * step) as f32;
    }
}

/// The documented conversion, written as the formula reads (the baseline of the loader bench
/// and the oracle of the tests); [`patch_to_f32`] is the same function, faster.
pub fn patch_to_f32_reference(
    patch: &[u8; PATCH_BYTES],
    size: usize,
    normalize: Normalize,
    out: &mut [f32],
) {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn patches() -> Vec<[u8; PATCH_BYTES]> {
        let mut rng = SplitMix64::new(7);
        let mut out = vec![
            [0u8; PATCH_BYTES],
            [255u8; PATCH_BYTES],
            [17u8; PATCH_BYTES],
        ];
        let mut checker = [0u8; PATCH_BYTES];
        for (i, p) in checker.iter_mut().enumerate() {
            *p = if (i + i / PATCH_SIZE).is_multiple_of(2) {
                0
            } else {
                255
            };
        }
        out.push(checker);
        let mut one_off = [0u8; PATCH_BYTES];
        one_off[4095] = 255;
        out.push(one_off);
        for k in 0..300 {
            let mut p = [0u8; PATCH_BYTES];
            // Narrow and wide intensity ranges: low-contrast skin and saturated edges.
            let (lo, span) = match k % 3 {
                0 => (0, 256),
                1 => (120, 3),
                _ => (rng.below(200) as u32, 56),
            };
            for v in p.iter_mut() {
                *v = (lo + rng.below(span) as u32).min(255) as u8;
            }
            out.push(p);
        }
        out
    }

    #[test]
    fn fast_conversion_is_bit_identical_to_the_formula() {
        for size in [32, 64] {
            for normalize in [Normalize::None, Normalize::Unit, Normalize::PerPatch] {
                for (k, p) in patches().iter().enumerate() {
                    let (mut fast, mut slow) = (vec![0f32; size * size], vec![1f32; size * size]);
                    patch_to_f32(p, size, normalize, &mut fast);
                    patch_to_f32_reference(p, size, normalize, &mut slow);
                    let same = fast
                        .iter()
                        .zip(&slow)
                        .all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same, "patch {k}, size {size}, {normalize:?}");
                }
            }
        }
    }
}
