//! Verification metrics on pair distances (SPEC.md §8): FPR at a recall in linear time, ROC AUC
//! and average precision. Smaller distance = more similar; `is_match[i]` says whether pair `i`
//! shows the same 3D point.

use rayon::prelude::*;
use serde::Serialize;

use crate::error::{Error, Result};

/// Which definition of "FPR at recall" to compute (SPEC.md §8.1–§8.3).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Compat {
    /// The consistent definition: threshold d* = the ⌈r·P⌉-th smallest positive distance,
    /// FPR = #{negatives with d ≤ d*} / N (ties with d* count as accepted).
    #[default]
    Exact,
    /// DagnyT/hardnet's `ErrorRateAt95Recall` with a stable sort: pairs in ascending distance
    /// (ties in input order), cut at the ⌈r·P⌉-th positive, FPR = negatives strictly before the
    /// cut / N. Ties with the threshold are split by input order.
    HardNet,
    /// yuruntian/HyNet's `cal_fpr95` (the paper's FPR95 numbers): d* = the sorted positive
    /// distance at 0-based index ⌈r·P⌉ — one element later than [`Compat::Exact`] — and FPR =
    /// #{negatives with d ≤ d*} / N. Fails where HyNet's index runs past the last positive.
    HyNet,
}

/// The order key of a distance: an `u32` that sorts like the number, with −0.0 equal to +0.0
/// (so ties agree with `numpy`'s comparison). The caller has excluded NaN.
#[inline]
pub(crate) fn key(d: f32) -> u32 {
    // Adding +0.0 turns −0.0 into +0.0 and leaves every other value unchanged.
    let bits = (d + 0.0).to_bits();
    if bits & 0x8000_0000 != 0 {
        !bits
    } else {
        bits | 0x8000_0000
    }
}

/// The distance of an order key (inverse of [`key`]).
#[inline]
pub(crate) fn unkey(k: u32) -> f32 {
    if k & 0x8000_0000 != 0 {
        f32::from_bits(k & 0x7FFF_FFFF)
    } else {
        f32::from_bits(!k)
    }
}

/// Pairs per parallel work item: large enough for vectorized inner loops, small enough to
/// balance (results are integer counts, independent of the split).
const CHUNK: usize = 1 << 16;

/// Counts of a checked input.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Counts {
    pub positives: usize,
    pub negatives: usize,
}

/// Checks lengths and NaN, and counts positives and negatives.
pub(crate) fn check(distances: &[f32], is_match: &[bool]) -> Result<Counts> {
    if distances.len() != is_match.len() {
        return Err(Error::input(
            "is_match",
            format!(
                "{} labels for {} distances",
                is_match.len(),
                distances.len()
            ),
            "one label per distance",
        ));
    }
    if distances.len() > u32::MAX as usize {
        return Err(Error::input(
            "pairs",
            distances.len(),
            "at most 2^32 - 1 pairs per evaluation",
        ));
    }
    let any_nan = distances
        .par_chunks(CHUNK)
        .any(|c| c.iter().fold(false, |a, d| a | d.is_nan()));
    if let Some(row) = any_nan
        .then(|| distances.iter().position(|d| d.is_nan()))
        .flatten()
    {
        return Err(Error::input(
            format!("distances[{row}] (pair {row}, 0-based)"),
            "NaN",
            "distances must not be NaN (check the descriptor for empty or constant patches)",
        ));
    }
    let positives = is_match
        .par_chunks(CHUNK)
        .map(|c| c.iter().filter(|&&m| m).count())
        .sum();
    Ok(Counts {
        positives,
        negatives: distances.len() - positives,
    })
}

/// Errors unless there is at least one positive and one negative.
pub(crate) fn need_both(c: Counts, metric: &str) -> Result<()> {
    if c.positives == 0 {
        return Err(Error::input(
            "pairs",
            format!("0 positives, {} negatives", c.negatives),
            format!("{metric} needs at least one matching pair (is_match = 1)"),
        ));
    }
    if c.negatives == 0 {
        return Err(Error::input(
            "pairs",
            format!("{} positives, 0 negatives", c.positives),
            format!("{metric} needs at least one non-matching pair (is_match = 0)"),
        ));
    }
    Ok(())
}

/// The rank k = ⌈r·P⌉ (1-based, r·P rounded to an IEEE double first), clamped to [1, P].
pub fn recall_rank(recall: f64, positives: usize) -> Result<usize> {
    if !(recall > 0.0 && recall <= 1.0) {
        return Err(Error::input("recall", recall, "must be in (0, 1]"));
    }
    let k = (recall * positives as f64).ceil() as usize;
    Ok(k.clamp(1, positives.max(1)))
}

/// HyNet's rank: the 1-based rank ⌈r·P⌉ + 1 of its threshold (`dist_pos[ceil(r·P)]`, 0-based),
/// which must not run past the P positives (HyNet's code raises an IndexError there).
fn hynet_rank(recall: f64, positives: usize) -> Result<usize> {
    recall_rank(recall, positives)?;
    let k = (recall * positives as f64).ceil() as usize + 1;
    if k > positives {
        return Err(Error::input(
            "recall",
            recall,
            format!(
                "with compat hynet the threshold is the positive at 0-based index ⌈r·P⌉ = {}, \
                 past the last of the {positives} positives",
                k - 1
            ),
        ));
    }
    Ok(k)
}

/// FPR at `recall` with its threshold distance (d* in SPEC.md §8.1; for [`Compat::HardNet`] the
/// distance of the pair at the cut). Linear time: one selection among the positives and one pass
/// over the negatives.
pub fn fpr_threshold_at_recall(
    distances: &[f32],
    is_match: &[bool],
    recall: f64,
    compat: Compat,
) -> Result<(f64, f32)> {
    let c = check(distances, is_match)?;
    need_both(c, "FPR at recall")?;
    let k = match compat {
        Compat::HyNet => hynet_rank(recall, c.positives)?,
        Compat::Exact | Compat::HardNet => recall_rank(recall, c.positives)?,
    };
    let chunks = || distances.par_chunks(CHUNK).zip(is_match.par_chunks(CHUNK));
    let (false_positives, threshold) = match compat {
        Compat::Exact | Compat::HyNet => {
            let mut pos: Vec<u32> = chunks()
                .map(|(d, m)| {
                    let mut keys = Vec::with_capacity(d.len());
                    keys.extend(d.iter().zip(m).filter(|(_, &m)| m).map(|(&d, _)| key(d)));
                    keys
                })
                .collect::<Vec<_>>()
                .concat();
            let (_, &mut t, _) = pos.select_nth_unstable(k - 1);
            let fp: usize = chunks()
                .map(|(d, m)| d.iter().zip(m).filter(|(&d, &m)| !m && key(d) <= t).count())
                .sum();
            (fp, unkey(t))
        }
        Compat::HardNet => {
            // Stable order = order by (distance key, input index): one u64 per pair.
            let stable =
                |base: usize, i: usize, d: f32| (u64::from(key(d)) << 32) | (base + i) as u64;
            let mut pos: Vec<u64> = chunks()
                .enumerate()
                .map(|(c, (d, m))| {
                    let mut keys = Vec::with_capacity(d.len());
                    keys.extend(
                        d.iter()
                            .zip(m)
                            .enumerate()
                            .filter(|(_, (_, &m))| m)
                            .map(|(i, (&d, _))| stable(c * CHUNK, i, d)),
                    );
                    keys
                })
                .collect::<Vec<_>>()
                .concat();
            let (_, &mut cut, _) = pos.select_nth_unstable(k - 1);
            let fp: usize = chunks()
                .enumerate()
                .map(|(c, (d, m))| {
                    d.iter()
                        .zip(m)
                        .enumerate()
                        .filter(|(i, (&d, &m))| !m && stable(c * CHUNK, *i, d) < cut)
                        .count()
                })
                .sum();
            (fp, unkey((cut >> 32) as u32))
        }
    };
    Ok((false_positives as f64 / c.negatives as f64, threshold))
}

/// FPR at `recall` (0.95 for FPR95) as defined in SPEC.md §8: see [`Compat`]. Errors on NaN
/// distances (naming the pair), mismatched lengths, no positives, no negatives, or `recall`
/// outside (0, 1].
pub fn fpr_at_recall(
    distances: &[f32],
    is_match: &[bool],
    recall: f64,
    compat: Compat,
) -> Result<f64> {
    Ok(fpr_threshold_at_recall(distances, is_match, recall, compat)?.0)
}

/// Pairs grouped by equal distance, ascending: (positives, negatives) per distinct distance.
fn tie_groups(distances: &[f32], is_match: &[bool]) -> Vec<(u64, u64)> {
    let mut packed: Vec<u64> = distances
        .par_iter()
        .zip(is_match.par_iter())
        .map(|(&d, &m)| (u64::from(key(d)) << 1) | u64::from(m))
        .collect();
    // Equal u64 values are identical, so the unstable sort's result is deterministic.
    packed.par_sort_unstable();
    let mut groups: Vec<(u64, u64)> = Vec::new();
    let mut last = None;
    for p in packed {
        let k = p >> 1;
        if last != Some(k) {
            groups.push((0, 0));
            last = Some(k);
        }
        // Invariant: a group was pushed above for this key.
        let g = groups.last_mut().expect("group exists");
        if p & 1 == 1 {
            g.0 += 1;
        } else {
            g.1 += 1;
        }
    }
    groups
}

/// ROC AUC with score = −distance: the probability that a random positive has a smaller
/// distance than a random negative, ties counting one half (equals scikit-learn's
/// `roc_auc_score(y, -d)`). Needs at least one positive and one negative. O(n log n).
pub fn roc_auc(distances: &[f32], is_match: &[bool]) -> Result<f64> {
    let c = check(distances, is_match)?;
    need_both(c, "ROC AUC")?;
    let mut negatives_left = c.negatives as u128;
    // Twice the number of (positive, negative) pairs ordered correctly, ties counting 1.
    let mut twice: u128 = 0;
    for (p, n) in tie_groups(distances, is_match) {
        let (p, n) = (u128::from(p), u128::from(n));
        negatives_left -= n;
        twice += 2 * p * negatives_left + p * n;
    }
    Ok(twice as f64 / (2.0 * c.positives as f64 * c.negatives as f64))
}

/// Average precision with score = −distance, step-wise over distinct distances:
/// AP = Σ_t (R_t − R_{t−1}) · P_t, where P_t and R_t are precision and recall when accepting every
/// pair with distance ≤ t (equals scikit-learn's `average_precision_score(y, -d)`). Needs at
/// least one positive (with no negatives it is 1). O(n log n).
pub fn average_precision(distances: &[f32], is_match: &[bool]) -> Result<f64> {
    let c = check(distances, is_match)?;
    if c.positives == 0 {
        need_both(c, "average precision")?;
    }
    let (mut tp, mut fp) = (0u64, 0u64);
    let mut ap = 0.0f64;
    for (p, n) in tie_groups(distances, is_match) {
        tp += p;
        fp += n;
        if p > 0 {
            ap += (p as f64 / c.positives as f64) * (tp as f64 / (tp + fp) as f64);
        }
    }
    Ok(ap)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_orders_like_numbers() {
        let v = [
            f32::NEG_INFINITY,
            -3.5,
            -1e-30,
            0.0,
            1e-30,
            0.5,
            2.0,
            f32::INFINITY,
        ];
        for w in v.windows(2) {
            assert!(key(w[0]) < key(w[1]), "{} < {}", w[0], w[1]);
        }
        assert_eq!(key(-0.0), key(0.0));
        for &x in &v {
            assert_eq!(unkey(key(x)), x);
        }
    }
}
