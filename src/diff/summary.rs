//! A distribution in five numbers, as the diff reports every displacement and count change.

use serde::{Deserialize, Serialize};

/// Count, min, median, 90th percentile, max and mean of a set of values (all 0 when empty).
/// Percentiles are nearest-rank: the value at rank ⌈q·n⌉ of the sorted values.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Number of values.
    pub count: u64,
    /// Smallest.
    pub min: f64,
    /// Median (nearest rank).
    pub median: f64,
    /// 90th percentile (nearest rank).
    pub p90: f64,
    /// Largest.
    pub max: f64,
    /// Mean.
    pub mean: f64,
}

impl Summary {
    /// The summary of `values` (NaNs and infinities are left out).
    pub fn of(mut values: Vec<f64>) -> Summary {
        values.retain(|v| v.is_finite());
        if values.is_empty() {
            return Summary::default();
        }
        values.sort_unstable_by(f64::total_cmp);
        let n = values.len();
        let rank = |q: f64| values[((q * n as f64).ceil() as usize).clamp(1, n) - 1];
        Summary {
            count: n as u64,
            min: values[0],
            median: rank(0.5),
            p90: rank(0.9),
            max: values[n - 1],
            mean: values.iter().sum::<f64>() / n as f64,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::Summary;

    #[test]
    fn nearest_rank_percentiles() {
        let s = Summary::of((1..=10).rev().map(f64::from).collect());
        assert_eq!(
            (s.count, s.min, s.median, s.p90, s.max),
            (10, 1.0, 5.0, 9.0, 10.0)
        );
        assert_eq!(s.mean, 5.5);
        let one = Summary::of(vec![f64::NAN, 3.0]);
        assert_eq!((one.count, one.median, one.p90), (1, 3.0, 3.0));
        assert_eq!(Summary::of(Vec::new()), Summary::default());
    }
}
