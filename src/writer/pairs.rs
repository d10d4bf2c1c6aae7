//! Deterministic verification pairs (SPEC.md §4.4): SplitMix64 from a seed, so any
//! implementation can regenerate exactly the same list.

use crate::format::PairRow;
use crate::rng::SplitMix64;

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
