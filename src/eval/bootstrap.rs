//! Bootstrap confidence interval of FPR at recall (SPEC.md §8.5): stratified resampling of pairs
//! with replacement, deterministic from a seed and independent of the rayon thread count.

use rayon::prelude::*;
use serde::Serialize;

use super::metrics::{check, fpr_at_recall, need_both, Compat};
use crate::error::Result;
use crate::rng::SplitMix64;

/// A percentile bootstrap interval.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BootstrapCi {
    /// Lower bound (2.5th percentile of the replicate values for a 95 % interval).
    pub lo: f64,
    /// Upper bound (97.5th percentile).
    pub hi: f64,
    /// Number of replicates.
    pub replicates: usize,
    /// The seed the replicate generators derive from.
    pub seed: u64,
}

/// The generator of replicate `b`: SplitMix64 started at `seed XOR first_output(SplitMix64(b))`,
/// so replicates use unrelated streams and any replicate can be recomputed alone.
pub(crate) fn replicate_rng(seed: u64, b: usize) -> SplitMix64 {
    let mix = SplitMix64::new(b as u64).next_u64();
    SplitMix64::new(seed ^ mix)
}

/// The `q`-quantile (0 ≤ q ≤ 1) of sorted values with linear interpolation between closest ranks
/// (numpy's default `percentile` method). NaN for no values.
pub(crate) fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    let frac = pos - lo as f64;
    sorted[lo] + (sorted[hi] - sorted[lo]) * frac
}

/// One bootstrap replicate: P draws with replacement among the positives and N among the
/// negatives, laid out in input order (so [`Compat::HardNet`] ties keep their input order), then
/// FPR at `recall`.
pub(crate) fn replicate(
    distances: &[f32],
    is_match: &[bool],
    positives: &[u32],
    negatives: &[u32],
    recall: f64,
    compat: Compat,
    rng: &mut SplitMix64,
) -> Result<f64> {
    let mut counts = vec![0u32; distances.len()];
    for class in [positives, negatives] {
        for _ in 0..class.len() {
            // `below(len)` < len, so the index is in range.
            counts[class[rng.below(class.len() as u64) as usize] as usize] += 1;
        }
    }
    let n = positives.len() + negatives.len();
    let mut d = Vec::with_capacity(n);
    let mut m = Vec::with_capacity(n);
    for (i, &c) in counts.iter().enumerate() {
        for _ in 0..c {
            d.push(distances[i]);
            m.push(is_match[i]);
        }
    }
    fpr_at_recall(&d, &m, recall, compat)
}

/// A `level` (e.g. 0.95) percentile bootstrap interval of FPR at `recall` over `replicates`
/// stratified resamples. Replicates run in parallel; each is a function of (`seed`, its index)
/// only, so the interval does not depend on the thread count. `None` for 0 replicates.
pub fn bootstrap_fpr(
    distances: &[f32],
    is_match: &[bool],
    recall: f64,
    compat: Compat,
    replicates: usize,
    seed: u64,
    level: f64,
) -> Result<Option<BootstrapCi>> {
    let c = check(distances, is_match)?;
    need_both(c, "a bootstrap interval of FPR at recall")?;
    if replicates == 0 {
        return Ok(None);
    }
    let (mut positives, mut negatives) = (Vec::new(), Vec::new());
    for (i, &m) in is_match.iter().enumerate() {
        // `check` bounded the length by u32::MAX.
        if m {
            positives.push(i as u32);
        } else {
            negatives.push(i as u32);
        }
    }
    let mut values = (0..replicates)
        .into_par_iter()
        .map(|b| {
            let mut rng = replicate_rng(seed, b);
            replicate(
                distances, is_match, &positives, &negatives, recall, compat, &mut rng,
            )
        })
        .collect::<Result<Vec<f64>>>()?;
    values.sort_by(f64::total_cmp);
    let tail = (1.0 - level.clamp(0.0, 1.0)) / 2.0;
    Ok(Some(BootstrapCi {
        lo: quantile_sorted(&values, tail),
        hi: quantile_sorted(&values, 1.0 - tail),
        replicates,
        seed,
    }))
}
