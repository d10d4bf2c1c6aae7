//! In-batch hardest negatives on the CPU, with HardNet's semantics.
//!
//! For a batch of B (anchor, positive) descriptor pairs, anchor `i`'s candidates are
//!
//! - [`NegativeSide::Positive`]: `d(a_i, p_j)` (row `i` of the anchor × positive matrix),
//! - [`NegativeSide::Anchor`]: `d(a_j, p_i)` (column `i`),
//! - optionally [`NegativeSide::AnchorAnchor`] `d(a_i, a_j)` and
//!   [`NegativeSide::PositivePositive`] `d(p_i, p_j)` (HyNet/SOSNet),
//!
//! for every `j ≠ i` (and, in [`hardest_negatives_labeled`], `label_j ≠ label_i`), excluding
//! distances `< eps` (HardNet masks those as near-duplicates). The hardest negative is the
//! candidate with the smallest distance; ties go to the smallest `j`, then to the side in the
//! order Positive, Anchor, AnchorAnchor, PositivePositive. An anchor without any candidate gets
//! `index = u32::MAX`, `distance = +∞`, side Positive.
//!
//! # Distances and exactness
//!
//! The distance is defined as `sqrt(Σ_k (x_k − y_k)²)` with every operation in f64 (inputs
//! widened from f32, summed in k order) and reported rounded to f32 — what
//! [`hardest_negatives_naive`] computes for every pair (O(B²·D)). HardNet adds 1e-6 inside the
//! square root; this crate does not.
//!
//! [`hardest_negatives`] gets the same answer, bit for bit, much faster: it computes all squared
//! distances in f32 (exact differences, 8-lane accumulators, cache-blocked tiles of positives,
//! rayon over blocks of 16 anchors), then certifies. Each f32 value `v` bounds the true squared
//! distance within `v·(1 ± c) ± 1e-36` with `c = (D + 16)·2⁻²²`, far above the worst-case
//! rounding of the f32 sum. Per anchor, `U` = the smallest upper bound among candidates that are
//! surely `≥ eps`; only candidates that may be `≥ eps` and whose lower bound is `≤ U` are
//! recomputed in f64, and the best of those is the answer (usually one or two recomputations per
//! anchor). Results therefore do not depend on the thread count or the blocking.
//!
//! Memory: the B × B f32 matrices (anchor × positive, its transpose, and the optional
//! anchor–anchor and positive–positive ones), 4·B² bytes each.

use rayon::prelude::*;

use crate::error::{Error, Result};

/// Options of [`hardest_negatives`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HardestConfig {
    /// Candidates with distance `< eps` are excluded (HardNet: 0.008). Finite, ≥ 0.
    pub eps: f32,
    /// Also consider `d(a_i, a_j)` (HyNet/SOSNet).
    pub anchor_anchor: bool,
    /// Also consider `d(p_i, p_j)` (HyNet/SOSNet).
    pub positive_positive: bool,
}

impl Default for HardestConfig {
    /// HardNet: eps 0.008, anchor × positive only.
    fn default() -> Self {
        HardestConfig {
            eps: 0.008,
            anchor_anchor: false,
            positive_positive: false,
        }
    }
}

/// Which distance a hardest negative came from (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum NegativeSide {
    /// Row: `d(a_i, p_j)`; the negative is positive `j`.
    Positive,
    /// Column: `d(a_j, p_i)`; the negative is anchor `j`.
    Anchor,
    /// `d(a_i, a_j)`; the negative is anchor `j`.
    AnchorAnchor,
    /// `d(p_i, p_j)`; the negative is positive `j`.
    PositivePositive,
}

/// The hardest negative of one anchor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HardestNegative {
    /// `j`, the batch position of the negative (`u32::MAX` when there is none).
    pub index: u32,
    /// Which distance it came from.
    pub side: NegativeSide,
    /// Its distance (`+∞` when there is none).
    pub distance: f32,
}

const NONE: HardestNegative = HardestNegative {
    index: u32::MAX,
    side: NegativeSide::Positive,
    distance: f32::INFINITY,
};

/// For each anchor the hardest non-matching candidate, HardNet semantics (module docs).
/// `anchors`, `positives`: B × `dim`, row-major, B ≥ 2, finite.
pub fn hardest_negatives(
    anchors: &[f32],
    positives: &[f32],
    dim: usize,
    config: &HardestConfig,
) -> Result<Vec<HardestNegative>> {
    hardest_negatives_labeled(anchors, positives, dim, None, config)
}

/// [`hardest_negatives`] that also excludes every `j` with `labels[j] == labels[i]` (for batches
/// that repeat labels); `labels` has one entry per pair.
pub fn hardest_negatives_labeled(
    anchors: &[f32],
    positives: &[f32],
    dim: usize,
    labels: Option<&[u32]>,
    config: &HardestConfig,
) -> Result<Vec<HardestNegative>> {
    let b = check(anchors, positives, dim, labels, config)?;
    let ap = matrix(anchors, positives, dim, b);
    let pa = transpose(&ap, b);
    let aa = config
        .anchor_anchor
        .then(|| matrix(anchors, anchors, dim, b));
    let pp = config
        .positive_positive
        .then(|| matrix(positives, positives, dim, b));
    let eps = f64::from(config.eps);
    let c = (dim as f64 + 16.0) * 2f64.powi(-22);
    // In f64, value v bounds the squared distance within [v(1 − c) − FLOOR, hi(v)] (module docs).
    let hi = |v: f64| v * (1.0 + c) + FLOOR;
    let e2 = eps * eps;
    // Thresholds on f32 values, rounded so each test only errs on the safe side:
    // surely ≥ eps (lo(v) > e2) ⇐ v > valid_above; surely < eps (hi(v) < e2) ⇐ v < invalid_below.
    let valid_above = (((e2 * (1.0 + 1e-9) + FLOOR) / (1.0 - c)) as f32).next_up();
    let invalid_below = (((e2 * (1.0 - 1e-9) - FLOOR) / (1.0 + c)) as f32).next_down();
    Ok((0..b)
        .into_par_iter()
        .map(|i| {
            let row = i * b..(i + 1) * b;
            let mut sides: Vec<(NegativeSide, &[f32])> = vec![
                (NegativeSide::Positive, &ap[row.clone()]),
                (NegativeSide::Anchor, &pa[row.clone()]),
            ];
            if let Some(m) = &aa {
                sides.push((NegativeSide::AnchorAnchor, &m[row.clone()]));
            }
            if let Some(m) = &pp {
                sides.push((NegativeSide::PositivePositive, &m[row]));
            }
            let excluded = |j: usize| j == i || labels.is_some_and(|l| l[j] == l[i]);
            // The smallest surely-valid value; U = hi(it) bounds the answer's squared distance.
            let mut smallest = f32::INFINITY;
            for (_, values) in &sides {
                for (j, &v) in values.iter().enumerate() {
                    if v > valid_above && v < smallest && !excluded(j) {
                        smallest = v;
                    }
                }
            }
            // Candidates with lo(v) ≤ U, i.e. v ≤ keep_below, may be the answer.
            let keep_below = if smallest.is_finite() {
                (lo_inverse(hi(f64::from(smallest)), c) as f32).next_up()
            } else {
                f32::INFINITY
            };
            let mut best = NONE;
            let mut best_d = f64::INFINITY;
            for &(side, values) in &sides {
                for (j, &v) in values.iter().enumerate() {
                    if v > keep_below || v < invalid_below || excluded(j) {
                        continue;
                    }
                    let d = exact(side, anchors, positives, dim, i, j);
                    if d >= eps && better(d, j, side, best_d, &best) {
                        best_d = d;
                        best = HardestNegative {
                            index: j as u32,
                            side,
                            distance: d as f32,
                        };
                    }
                }
            }
            best
        })
        .collect())
}

/// Absolute slack of the f32 bounds (covers underflow).
const FLOOR: f64 = 1e-36;

/// The largest v with lo(v) ≤ u: (u + FLOOR) / (1 − c).
fn lo_inverse(u: f64, c: f64) -> f64 {
    (u + FLOOR) / (1.0 - c)
}

/// The O(B²·D) reference: every candidate distance in f64 (module docs), same semantics and
/// tie-breaking as [`hardest_negatives_labeled`].
pub fn hardest_negatives_naive(
    anchors: &[f32],
    positives: &[f32],
    dim: usize,
    labels: Option<&[u32]>,
    config: &HardestConfig,
) -> Result<Vec<HardestNegative>> {
    let b = check(anchors, positives, dim, labels, config)?;
    let eps = f64::from(config.eps);
    let mut sides = vec![NegativeSide::Positive, NegativeSide::Anchor];
    if config.anchor_anchor {
        sides.push(NegativeSide::AnchorAnchor);
    }
    if config.positive_positive {
        sides.push(NegativeSide::PositivePositive);
    }
    Ok((0..b)
        .map(|i| {
            let mut best = NONE;
            let mut best_d = f64::INFINITY;
            for &side in &sides {
                for j in 0..b {
                    if j == i || labels.is_some_and(|l| l[j] == l[i]) {
                        continue;
                    }
                    let d = exact(side, anchors, positives, dim, i, j);
                    if d >= eps && better(d, j, side, best_d, &best) {
                        best_d = d;
                        best = HardestNegative {
                            index: j as u32,
                            side,
                            distance: d as f32,
                        };
                    }
                }
            }
            best
        })
        .collect())
}

/// (d, j, side) lexicographically smaller than the current best.
fn better(d: f64, j: usize, side: NegativeSide, best_d: f64, best: &HardestNegative) -> bool {
    match d.total_cmp(&best_d) {
        std::cmp::Ordering::Less => true,
        std::cmp::Ordering::Greater => false,
        std::cmp::Ordering::Equal => (j as u32, side) < (best.index, best.side),
    }
}

/// Validates inputs; returns B.
fn check(
    anchors: &[f32],
    positives: &[f32],
    dim: usize,
    labels: Option<&[u32]>,
    config: &HardestConfig,
) -> Result<usize> {
    if dim == 0 {
        return Err(Error::input("hardest negatives dim", dim, "must be ≥ 1"));
    }
    if anchors.len() != positives.len() || !anchors.len().is_multiple_of(dim) {
        return Err(Error::input(
            "hardest negatives anchors/positives lengths",
            format!("{}/{}", anchors.len(), positives.len()),
            format!("must be equal and a multiple of dim = {dim}"),
        ));
    }
    let b = anchors.len() / dim;
    if b < 2 {
        return Err(Error::input(
            "hardest negatives batch size",
            b,
            "must be ≥ 2 (a negative needs another pair)",
        ));
    }
    if b >= u32::MAX as usize {
        return Err(Error::input(
            "hardest negatives batch size",
            b,
            "must be < 2^32 - 1",
        ));
    }
    if let Some(l) = labels {
        if l.len() != b {
            return Err(Error::input(
                "hardest negatives labels length",
                l.len(),
                format!("must equal the batch size {b}"),
            ));
        }
    }
    if !(config.eps.is_finite() && config.eps >= 0.0) {
        return Err(Error::input(
            "HardestConfig.eps",
            config.eps,
            "must be finite and ≥ 0",
        ));
    }
    for (what, values) in [("anchors", anchors), ("positives", positives)] {
        if let Some(k) = values.iter().position(|v| !v.is_finite()) {
            return Err(Error::input(
                format!("hardest negatives {what}[{}][{}]", k / dim, k % dim),
                values[k],
                "descriptors must be finite",
            ));
        }
    }
    Ok(b)
}

/// The f64 distance of candidate (i, j, side).
fn exact(side: NegativeSide, a: &[f32], p: &[f32], dim: usize, i: usize, j: usize) -> f64 {
    let row = |r: usize| r * dim..(r + 1) * dim;
    let (x, y) = match side {
        NegativeSide::Positive => (&a[row(i)], &p[row(j)]),
        NegativeSide::Anchor => (&a[row(j)], &p[row(i)]),
        NegativeSide::AnchorAnchor => (&a[row(i)], &a[row(j)]),
        NegativeSide::PositivePositive => (&p[row(i)], &p[row(j)]),
    };
    exact_distance(x, y)
}

/// `sqrt(Σ (x_k − y_k)²)` in f64, summed in k order.
fn exact_distance(x: &[f32], y: &[f32]) -> f64 {
    x.iter()
        .zip(y)
        .map(|(&u, &v)| {
            let t = f64::from(u) - f64::from(v);
            t * t
        })
        .fold(0.0, |s, t| s + t)
        .sqrt()
}

const LANES: usize = 8;
/// Anchors per parallel task.
const ROWS: usize = 16;

/// Squared f32 distance of one pair, 8-lane accumulators (see the module docs' bound).
#[inline(always)]
fn d2_one(x: &[f32], y: &[f32]) -> f32 {
    let (xc, xr) = x.as_chunks::<LANES>();
    let (yc, yr) = y.as_chunks::<LANES>();
    let mut acc = [0f32; LANES];
    for (u, v) in xc.iter().zip(yc) {
        for l in 0..LANES {
            let t = u[l] - v[l];
            acc[l] += t * t;
        }
    }
    let mut s = hsum(&acc);
    for (u, v) in xr.iter().zip(yr) {
        let t = u - v;
        s += t * t;
    }
    s
}

/// Squared f32 distances of one row `x` to four rows `y`, sharing the loads of `x`; the same
/// operations per pair as [`d2_one`].
#[inline(always)]
fn d2_four(x: &[f32], y: [&[f32]; 4]) -> [f32; 4] {
    let (xc, xr) = x.as_chunks::<LANES>();
    let (y0, r0) = y[0].as_chunks::<LANES>();
    let (y1, r1) = y[1].as_chunks::<LANES>();
    let (y2, r2) = y[2].as_chunks::<LANES>();
    let (y3, r3) = y[3].as_chunks::<LANES>();
    let mut acc = [[0f32; LANES]; 4];
    for ((((u, v0), v1), v2), v3) in xc.iter().zip(y0).zip(y1).zip(y2).zip(y3) {
        for l in 0..LANES {
            let t0 = u[l] - v0[l];
            let t1 = u[l] - v1[l];
            let t2 = u[l] - v2[l];
            let t3 = u[l] - v3[l];
            acc[0][l] += t0 * t0;
            acc[1][l] += t1 * t1;
            acc[2][l] += t2 * t2;
            acc[3][l] += t3 * t3;
        }
    }
    let mut out = [0f32; 4];
    for (r, rest) in [r0, r1, r2, r3].into_iter().enumerate() {
        let mut s = hsum(&acc[r]);
        for (u, v) in xr.iter().zip(rest) {
            let t = u - v;
            s += t * t;
        }
        out[r] = s;
    }
    out
}

#[inline(always)]
fn hsum(a: &[f32; LANES]) -> f32 {
    ((a[0] + a[1]) + (a[2] + a[3])) + ((a[4] + a[5]) + (a[6] + a[7]))
}

/// The B × B matrix `M[i][j] = d²(x_i, y_j)` in f32, rayon over blocks of [`ROWS`] rows of `x`,
/// each sweeping `y` in tiles of about 16 KiB so a tile stays in L1 across the block's rows.
///
/// On x86-64 with AVX2 the block code is compiled a second time with AVX2 enabled and chosen at
/// run time; the operations and their order are identical, so the values are bit for bit the
/// same on every machine.
fn matrix(x: &[f32], y: &[f32], dim: usize, b: usize) -> Vec<f32> {
    let mut m = vec![0f32; b * b];
    let tile = ((16 * 1024 / (4 * dim)).clamp(4, 256) / 4) * 4;
    #[cfg(target_arch = "x86_64")]
    let avx2 = std::arch::is_x86_feature_detected!("avx2");
    m.par_chunks_mut(ROWS * b)
        .enumerate()
        .for_each(|(blk, out)| {
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: the CPU supports AVX2 (detected above), the only requirement of a
                // `#[target_feature(enable = "avx2")]` function.
                unsafe { block_avx2(x, y, dim, b, tile, blk * ROWS, out) };
                return;
            }
            block(x, y, dim, b, tile, blk * ROWS, out);
        });
    m
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn block_avx2(x: &[f32], y: &[f32], dim: usize, b: usize, tile: usize, i0: usize, out: &mut [f32]) {
    block(x, y, dim, b, tile, i0, out);
}

/// Rows `i0 ..` of the matrix into `out` (whole rows).
#[inline(always)]
fn block(x: &[f32], y: &[f32], dim: usize, b: usize, tile: usize, i0: usize, out: &mut [f32]) {
    let rows = out.len() / b;
    let yrow = |j: usize| &y[j * dim..(j + 1) * dim];
    for j0 in (0..b).step_by(tile) {
        let j1 = (j0 + tile).min(b);
        for r in 0..rows {
            let xr = &x[(i0 + r) * dim..(i0 + r + 1) * dim];
            let dst = &mut out[r * b..(r + 1) * b];
            let mut j = j0;
            while j + 4 <= j1 {
                let v = d2_four(xr, [yrow(j), yrow(j + 1), yrow(j + 2), yrow(j + 3)]);
                dst[j..j + 4].copy_from_slice(&v);
                j += 4;
            }
            for (jj, d) in dst.iter_mut().enumerate().take(j1).skip(j) {
                *d = d2_one(xr, yrow(jj));
            }
        }
    }
}

/// Parallel transpose of a B × B matrix in 16 × 16 tiles through a local buffer, so every
/// cache line is read and written whole (rows are 4·B bytes apart, a power of two for the usual
/// batch sizes, which would otherwise thrash L1 sets).
fn transpose(m: &[f32], b: usize) -> Vec<f32> {
    const T: usize = 16;
    let mut t = vec![0f32; b * b];
    t.par_chunks_mut(T * b).enumerate().for_each(|(blk, out)| {
        let r0 = blk * T;
        let rows = out.len() / b;
        let mut tile = [[0f32; T]; T];
        for c0 in (0..b).step_by(T) {
            let cols = T.min(b - c0);
            for (dc, line) in tile.iter_mut().enumerate().take(cols) {
                let src = &m[(c0 + dc) * b + r0..(c0 + dc) * b + r0 + rows];
                line[..rows].copy_from_slice(src);
            }
            for r in 0..rows {
                let dst = &mut out[r * b + c0..r * b + c0 + cols];
                for (dc, d) in dst.iter_mut().enumerate() {
                    *d = tile[dc][r];
                }
            }
        }
    });
    t
}
