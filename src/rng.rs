//! SplitMix64 (Steele, Lea & Flood 2014): the one random generator of the format. Pairs
//! (SPEC.md §4.4), bootstrap replicates (§8.5), samplers and synthetic data all draw from it, so
//! any implementation that follows the spec reproduces them bit for bit.
//!
//! It implements `rand_core` 0.10's [`rand_core::TryRng`] (hence
//! [`rand_core::Rng`]) and [`SeedableRng`], so rand's shuffles and distributions run on the
//! spec'd stream:
//!
//! - `next_u64` is the SplitMix64 step below; `next_u32` is the high 32 bits of `next_u64`;
//! - `fill_bytes` writes successive `next_u64` values little-endian, using only as many bytes of
//!   the last one as needed;
//! - `SeedableRng::from_seed(bytes)` and `seed_from_u64(s)` both start from the state
//!   `u64::from_le_bytes(bytes)` resp. `s`, exactly as [`SplitMix64::new`].

use core::convert::Infallible;

use rand_core::{SeedableRng, TryRng};

/// SplitMix64: `state += 0x9E3779B97F4A7C15; z = state; z = (z ^ (z >> 30)) ·
/// 0xBF58476D1CE4E5B9; z = (z ^ (z >> 27)) · 0x94D049BB133111EB; return z ^ (z >> 31)` (mod 2^64).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// Seeds the generator: its state is `seed`.
    pub fn new(seed: u64) -> Self {
        SplitMix64(seed)
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// A uniform integer in `0..n` (`n > 0`), by rejection so there is no modulo bias:
    /// `zone = (2^64 - 1) - ((2^64 - 1) mod n)`; draw until `v < zone`; return `v mod n`.
    pub fn below(&mut self, n: u64) -> u64 {
        let zone = u64::MAX - (u64::MAX % n);
        loop {
            let v = self.next_u64();
            if v < zone {
                return v % n;
            }
        }
    }
}

/// Folds `words` into `seed` with SplitMix64: `h = seed; for w in words: h = SplitMix64(h ^
/// w).next_u64()`. The stream for words `[w0, w1, …]` is `SplitMix64(derive_seed(seed, [w0, w1,
/// …]))`; the first word is a tag naming the use (samplers, streams).
pub fn derive_seed(seed: u64, words: &[u64]) -> u64 {
    words
        .iter()
        .fold(seed, |h, &w| SplitMix64::new(h ^ w).next_u64())
}

/// The forward Fisher–Yates shuffle: for `i` in `0 .. len-1`: `j = i + below(len - i)`, swap
/// `v[i]` and `v[j]` (nothing is drawn for `len ≤ 1`).
pub fn shuffle<T>(v: &mut [T], rng: &mut SplitMix64) {
    let n = v.len();
    for i in 0..n.saturating_sub(1) {
        let j = i + rng.below((n - i) as u64) as usize;
        v.swap(i, j);
    }
}

impl TryRng for SplitMix64 {
    type Error = Infallible;

    fn try_next_u32(&mut self) -> Result<u32, Infallible> {
        Ok((SplitMix64::next_u64(self) >> 32) as u32)
    }

    fn try_next_u64(&mut self) -> Result<u64, Infallible> {
        Ok(SplitMix64::next_u64(self))
    }

    fn try_fill_bytes(&mut self, dst: &mut [u8]) -> Result<(), Infallible> {
        for chunk in dst.chunks_mut(8) {
            let bytes = SplitMix64::next_u64(self).to_le_bytes();
            chunk.copy_from_slice(&bytes[..chunk.len()]);
        }
        Ok(())
    }
}

impl SeedableRng for SplitMix64 {
    type Seed = [u8; 8];

    fn from_seed(seed: [u8; 8]) -> Self {
        SplitMix64(u64::from_le_bytes(seed))
    }

    fn seed_from_u64(state: u64) -> Self {
        SplitMix64(state)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_core::Rng;

    #[test]
    fn reference_values() {
        // First outputs for seed 1234567, as published with the reference implementation.
        let mut r = SplitMix64::new(1234567);
        assert_eq!(r.next_u64(), 6457827717110365317);
        assert_eq!(r.next_u64(), 3203168211198807973);
    }

    #[test]
    fn rand_core_traits_follow_the_documented_stream() {
        let mut a = SplitMix64::seed_from_u64(99);
        let mut b = SplitMix64::from_seed(99u64.to_le_bytes());
        let mut c = SplitMix64::new(99);
        let first = c.next_u64();
        assert_eq!(Rng::next_u64(&mut a), first);
        assert_eq!(Rng::next_u32(&mut b), (first >> 32) as u32);
        let mut bytes = [0u8; 11];
        Rng::fill_bytes(&mut a, &mut bytes);
        let (x, y) = (c.next_u64().to_le_bytes(), c.next_u64().to_le_bytes());
        assert_eq!(&bytes[..8], &x);
        assert_eq!(&bytes[8..], &y[..3]);
    }
}
