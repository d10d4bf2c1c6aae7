//! Deterministic verification pairs (SPEC.md §4.4): SplitMix64 from a seed, so any
//! implementation can regenerate exactly the same list.

use crate::format::PairRow;

/// SplitMix64 (Steele, Lea & Flood 2014): the generator SPEC.md §4.4 fixes for pairs.
#[derive(Clone, Debug)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// Seeds the generator.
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

    /// A uniform integer in `0..n` (`n > 0`), by rejection so there is no modulo bias.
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

/// The labels of the test split, as CSR ranges of dataset patch indices.
pub struct PairUniverse<'a> {
    /// `(first_patch, n_patches)` per test label, in label order.
    pub labels: &'a [(u32, u32)],
    /// Image id of every patch, indexed by `patch - base` where needed through `image_of`.
    pub image_of: &'a dyn Fn(u32) -> u32,
}

/// Generates `count` pairs, alternating positive (even index) and negative (odd index), as
/// SPEC.md §4.4 specifies. Positives take a label with ≥ 2 patches and two distinct patches of it,
/// preferring two different images (up to 8 redraws); negatives take two different labels and
/// one patch of each. Returns an empty list when the universe cannot yield both kinds.
pub fn random_pairs(universe: &PairUniverse<'_>, count: usize, seed: u64) -> Vec<PairRow> {
    let multi: Vec<(u32, u32)> = universe
        .labels
        .iter()
        .copied()
        .filter(|&(_, n)| n >= 2)
        .collect();
    if multi.is_empty() || universe.labels.len() < 2 {
        return Vec::new();
    }
    let mut rng = SplitMix64::new(seed);
    // Grows as pairs are made; `count` alone never sizes an allocation.
    let mut out = Vec::with_capacity(count.min(1 << 20));
    for i in 0..count {
        if i % 2 == 0 {
            let (first, n) = multi[rng.below(multi.len() as u64) as usize];
            let a = first + rng.below(u64::from(n)) as u32;
            let mut b = a;
            for _ in 0..8 {
                let off = rng.below(u64::from(n) - 1) as u32;
                let candidate = first + (a - first + 1 + off) % n;
                b = candidate;
                if (universe.image_of)(candidate) != (universe.image_of)(a) {
                    break;
                }
            }
            out.push(PairRow {
                patch_a: a,
                patch_b: b,
                is_match: true,
            });
        } else {
            let total = universe.labels.len() as u64;
            let la = rng.below(total);
            let lb = (la + 1 + rng.below(total - 1)) % total;
            let pick = |rng: &mut SplitMix64, l: u64| {
                let (first, n) = universe.labels[l as usize];
                first + rng.below(u64::from(n)) as u32
            };
            let a = pick(&mut rng, la);
            let b = pick(&mut rng, lb);
            out.push(PairRow {
                patch_a: a,
                patch_b: b,
                is_match: false,
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix_reference_values() {
        // First outputs for seed 1234567, as published with the reference implementation.
        let mut r = SplitMix64::new(1234567);
        assert_eq!(r.next_u64(), 6457827717110365317);
        assert_eq!(r.next_u64(), 3203168211198807973);
    }

    #[test]
    fn pairs_are_balanced_and_valid() {
        let labels = [(0u32, 3u32), (3, 1), (4, 2)];
        let images = |p: u32| p % 2;
        let u = PairUniverse {
            labels: &labels,
            image_of: &images,
        };
        let pairs = random_pairs(&u, 1000, 7);
        assert_eq!(pairs.len(), 1000);
        let label_of = |p: u32| {
            labels
                .iter()
                .position(|&(f, n)| p >= f && p < f + n)
                .unwrap()
        };
        for (i, p) in pairs.iter().enumerate() {
            assert_eq!(p.is_match, i % 2 == 0);
            assert_eq!(label_of(p.patch_a) == label_of(p.patch_b), p.is_match);
            assert_ne!(p.patch_a, p.patch_b);
        }
        assert_eq!(pairs, random_pairs(&u, 1000, 7));
    }
}
