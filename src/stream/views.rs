//! The k views of one 3D point (label) in a point stream (module docs, "Point streams"), and
//! the group construction the HyNet sampler shares.

use super::{ViewMode, TAG_STREAM_CYCLE, TAG_STREAM_VIEWS};
use crate::rng::{derive_seed, shuffle, SplitMix64};

/// Lengths of the runs of equal values in `images` (sorted).
pub(crate) fn run_lengths(images: &[u32]) -> Vec<usize> {
    images.chunk_by(|a, b| a == b).map(<[u32]>::len).collect()
}

/// `t = max { t : Σ_m min(c_m, t) ≥ k·t }` for the image counts `c_m` of a label's patches
/// (sorted by image): how many groups of k patches from distinct images it can form.
pub(crate) fn capacity(images: &[u32], k: usize) -> u32 {
    let counts = run_lengths(images);
    let mut t = 0usize;
    // The slack Σ min(c, t) − k·t is concave in t and 0 at t = 0: feasible t form 0..=t*.
    while counts.iter().map(|&c| c.min(t + 1)).sum::<usize>() >= k * (t + 1) {
        t += 1;
    }
    t as u32
}

/// The `t` groups of `k` patches from distinct images, concatenated: shuffle the runs of equal
/// images, shuffle each run and keep its first `min(c_m, t)`, truncate to k·t; group g is
/// `[L[g], L[g + t], …, L[g + (k−1)·t]]`.
pub(crate) fn groups(
    patches: &[u32],
    images: &[u32],
    k: usize,
    t: usize,
    rng: &mut SplitMix64,
) -> Vec<u32> {
    let mut runs = Vec::new();
    let mut start = 0;
    for len in run_lengths(images) {
        runs.push(&patches[start..start + len]);
        start += len;
    }
    shuffle(&mut runs, rng);
    let mut list = Vec::with_capacity(patches.len());
    for run in runs {
        let mut run = run.to_vec();
        shuffle(&mut run, rng);
        list.extend_from_slice(&run[..run.len().min(t)]);
    }
    list.truncate(k * t);
    let mut out = Vec::with_capacity(k * t);
    for g in 0..t {
        for j in 0..k {
            out.push(list[g + j * t]);
        }
    }
    out
}

/// The k views label `label` (its `patches`, sorted by image, with their `images`) gives in
/// `epoch`.
pub(crate) fn views_of(
    patches: &[u32],
    images: &[u32],
    k: usize,
    mode: ViewMode,
    seed: u64,
    epoch: u64,
    label: u32,
) -> Vec<u32> {
    let t = capacity(images, k) as usize;
    if mode == ViewMode::Cycle && t > 0 {
        let (cycle, g) = (epoch / t as u64, (epoch % t as u64) as usize);
        let words = [TAG_STREAM_CYCLE, cycle, u64::from(label)];
        let all = groups(
            patches,
            images,
            k,
            t,
            &mut SplitMix64::new(derive_seed(seed, &words)),
        );
        return all[g * k..(g + 1) * k].to_vec();
    }
    let words = [TAG_STREAM_VIEWS, epoch, u64::from(label)];
    let mut rng = SplitMix64::new(derive_seed(seed, &words));
    let mut order: Vec<usize> = (0..patches.len()).collect();
    shuffle(&mut order, &mut rng);
    // Distinct images first (in shuffled order), then, for a label with fewer than k images,
    // the other patches in the same order.
    let mut kept: Vec<usize> = Vec::with_capacity(k);
    for &q in &order {
        if kept.len() < k && kept.iter().all(|&p| images[p] != images[q]) {
            kept.push(q);
        }
    }
    for &q in &order {
        if kept.len() < k && !kept.contains(&q) {
            kept.push(q);
        }
    }
    kept.into_iter().map(|q| patches[q]).collect()
}

/// The k views a point stream with `options` gives `label` of `ds` in `epoch` (reads the
/// label's shard): what [`super::StreamLoader`] delivers, for checks and tools.
pub fn point_views_of(
    ds: &crate::load::Dataset,
    options: &super::StreamOptions,
    epoch: u64,
    label: u32,
) -> crate::error::Result<Vec<u32>> {
    let patches: Vec<u32> = ds.patches_of(label)?.collect();
    let images = patches
        .iter()
        .map(|&p| Ok(ds.meta(p as usize)?.image_id))
        .collect::<crate::error::Result<Vec<u32>>>()?;
    let k = options.views as usize;
    Ok(views_of(
        &patches,
        &images,
        k,
        options.view_mode,
        options.seed,
        epoch,
        label,
    ))
}
