//! Descriptor matching between two images, the ETH local-feature benchmark's recipe
//! (`match_descriptors.m`; `shared/reference/dmce-loop.md` §2.6): exhaustive L2 nearest
//! neighbours, Lowe's ratio test on the distances (first / second ≤ 0.8), mutual nearest
//! neighbours, and pairs with fewer than 15 matches dropped.
//!
//! Exact and deterministic: distances are sums of squared differences in f32 (no `‖a‖² + ‖b‖² −
//! 2a·b` cancellation), ties go to the lower index, and the result is sorted by the first
//! image's keypoint index.
//!
//! ```
//! use porepatch::dmce::{match_descriptors, MatchOptions};
//! let a = [0.0f32, 0.0, 1.0, 0.0, 0.0, 1.0];
//! let b = [0.0f32, 1.1, 1.0, 0.1];
//! let m = match_descriptors(&a, &b, 2, &MatchOptions { min_matches: 0, ..Default::default() })?;
//! assert_eq!(m, vec![(1, 1), (2, 0)]);
//! # Ok::<(), porepatch::Error>(())
//! ```

use crate::error::{Error, Result};

/// How two images' descriptors are matched.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct MatchOptions {
    /// Keep a match only when its distance is at most this fraction of the distance to the
    /// second-nearest neighbour (0.8; 1 disables the test).
    pub ratio: f32,
    /// Keep only mutual nearest neighbours (true).
    pub mutual: bool,
    /// A pair with fewer matches is dropped (15, COLMAP's and ETH's minimum).
    pub min_matches: usize,
}

impl Default for MatchOptions {
    fn default() -> Self {
        MatchOptions {
            ratio: 0.8,
            mutual: true,
            min_matches: 15,
        }
    }
}

impl MatchOptions {
    /// Checks the options: ratio in (0, 1].
    pub fn validate(&self) -> Result<()> {
        if !(self.ratio > 0.0 && self.ratio <= 1.0) {
            return Err(Error::input("match ratio", self.ratio, "must be in (0, 1]"));
        }
        Ok(())
    }
}

fn squared_distance(a: &[f32], b: &[f32]) -> f32 {
    // Eight independent accumulators let the compiler vectorize; the sum order is fixed, so
    // the result does not depend on the machine or thread count.
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            let d = x[k] - y[k];
            acc[k] += d * d;
        }
    }
    let mut tail = 0f32;
    for (x, y) in ra.iter().zip(rb) {
        tail += (x - y) * (x - y);
    }
    acc.iter().sum::<f32>() + tail
}

/// Matches descriptors `a` (n × `dim`, row-major) against `b` (m × `dim`): the (index in a,
/// index in b) pairs that pass the ratio and mutual tests, sorted by index in a; empty when
/// fewer than `options.min_matches` pass. Lengths that are not multiples of `dim`, `dim` = 0
/// or invalid options are an [`Error::InvalidInput`].
pub fn match_descriptors(
    a: &[f32],
    b: &[f32],
    dim: usize,
    options: &MatchOptions,
) -> Result<Vec<(u32, u32)>> {
    options.validate()?;
    if dim == 0 || !a.len().is_multiple_of(dim) || !b.len().is_multiple_of(dim) {
        return Err(Error::input(
            "descriptor buffers",
            format!("{} and {} values, dim {dim}", a.len(), b.len()),
            "must be whole rows of a non-zero dimension",
        ));
    }
    let (n, m) = (a.len() / dim, b.len() / dim);
    if n > u32::MAX as usize || m > u32::MAX as usize {
        return Err(Error::input(
            "keypoints",
            n.max(m),
            "at most 2^32 − 1 per image",
        ));
    }
    if n == 0 || m == 0 {
        return Ok(Vec::new());
    }
    // Per row of a: (nearest j, its distance, second distance); per row of b: nearest i.
    let mut row_best = vec![(0u32, f32::INFINITY, f32::INFINITY); n];
    let mut col_best = vec![(0u32, f32::INFINITY); m];
    for (i, x) in a.chunks_exact(dim).enumerate() {
        let best = &mut row_best[i];
        for (j, y) in b.chunks_exact(dim).enumerate() {
            let d = squared_distance(x, y);
            if d < best.1 {
                *best = (j as u32, d, best.1);
            } else if d < best.2 {
                best.2 = d;
            }
            if d < col_best[j].1 {
                col_best[j] = (i as u32, d);
            }
        }
    }
    let ratio2 = options.ratio * options.ratio;
    let matches: Vec<(u32, u32)> = row_best
        .iter()
        .enumerate()
        .filter(|(i, &(j, d1, d2))| {
            // Ratio of distances ≤ r ⇔ ratio of squared distances ≤ r²; a lone neighbour (no
            // second) always passes. d1 ≤ d2 by construction.
            let ratio_ok = options.ratio >= 1.0 || d2.is_infinite() || d1 <= ratio2 * d2;
            let mutual_ok = !options.mutual || col_best[j as usize].0 as usize == *i;
            d1.is_finite() && ratio_ok && mutual_ok
        })
        .map(|(i, &(j, _, _))| (i as u32, j))
        .collect();
    if matches.len() < options.min_matches {
        return Ok(Vec::new());
    }
    Ok(matches)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(a: &[f32], b: &[f32], dim: usize, o: &MatchOptions) -> Vec<(u32, u32)> {
        let d = |x: &[f32], y: &[f32]| -> f64 {
            x.iter()
                .zip(y)
                .map(|(p, q)| f64::from(p - q).powi(2))
                .sum::<f64>()
                .sqrt()
        };
        let rows: Vec<&[f32]> = a.chunks(dim).collect();
        let cols: Vec<&[f32]> = b.chunks(dim).collect();
        let nearest = |x: &[f32], set: &[&[f32]]| -> (usize, f64, f64) {
            let mut ds: Vec<(f64, usize)> =
                set.iter().enumerate().map(|(k, y)| (d(x, y), k)).collect();
            ds.sort_by(|p, q| p.partial_cmp(q).unwrap());
            (ds[0].1, ds[0].0, ds.get(1).map_or(f64::INFINITY, |s| s.0))
        };
        let mut out = Vec::new();
        for (i, x) in rows.iter().enumerate() {
            let (j, d1, d2) = nearest(x, &cols);
            let back = nearest(cols[j], &rows).0;
            if (d2.is_infinite() || d1 <= f64::from(o.ratio) * d2) && (!o.mutual || back == i) {
                out.push((i as u32, j as u32));
            }
        }
        if out.len() < o.min_matches {
            out.clear();
        }
        out
    }

    #[test]
    fn equals_a_brute_force_reference_on_random_descriptors() {
        let mut state = 7u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 40) as f32) / (1u64 << 24) as f32
        };
        let dim = 13;
        let a: Vec<f32> = (0..60 * dim).map(|_| next()).collect();
        // b = a permuted and perturbed, plus distractors: many true matches, some ambiguous.
        let mut b: Vec<f32> = Vec::new();
        for i in (0..60).rev() {
            b.extend(a[i * dim..(i + 1) * dim].iter().map(|v| v + 0.05 * next()));
        }
        b.extend((0..30 * dim).map(|_| next()));
        for o in [
            MatchOptions::default(),
            MatchOptions {
                mutual: false,
                ..Default::default()
            },
            MatchOptions {
                ratio: 1.0,
                min_matches: 0,
                ..Default::default()
            },
        ] {
            let ours = match_descriptors(&a, &b, dim, &o).unwrap();
            assert_eq!(ours, brute(&a, &b, dim, &o), "{o:?}");
            assert!(ours.len() > 30, "{o:?}: {}", ours.len());
        }
        // Too few matches: dropped.
        let strict = MatchOptions {
            min_matches: 61,
            ..Default::default()
        };
        assert!(match_descriptors(&a, &b, dim, &strict).unwrap().is_empty());
    }

    #[test]
    fn bad_buffers_and_options_are_refused() {
        let o = MatchOptions::default();
        assert!(match_descriptors(&[0.0; 5], &[0.0; 4], 2, &o).is_err());
        assert!(match_descriptors(&[], &[], 0, &o).is_err());
        let bad = MatchOptions {
            ratio: 0.0,
            ..Default::default()
        };
        assert!(match_descriptors(&[0.0; 4], &[0.0; 4], 2, &bad).is_err());
        assert!(match_descriptors(&[], &[0.0; 4], 2, &o).unwrap().is_empty());
    }
}
