//! Point batches: B distinct labels × k patches, the k patches of a label from distinct images.
//!
//! # Eligible labels
//!
//! The sampler takes the labels of a [`View`] in view order (ascending within each subject).
//! A label's patches are listed sorted by `(image_id, dataset index)`. A label with fewer than k
//! distinct image ids is *skipped* ([`PointBatchSampler::skipped_labels`]); the others are the
//! *eligible* labels `E[0..n_E]`, in that order. `G = labels_per_batch × world_size` labels form
//! one *global batch*; rank `r` gets positions `r·B .. (r+1)·B` of it, so at every step the ranks
//! hold disjoint labels and their union (in rank order) is exactly the batch that a single-rank
//! sampler with `labels_per_batch = G` yields. Patches come patch-major: `indices[j·B + i]` is
//! the j-th patch of `labels[i]`.
//!
//! # HardNet mode
//!
//! Batches per epoch: `floor(P / (G·k))`, P = number of patches of eligible labels (≥ 1).
//! Batch `(epoch, step)` uses `rng = SplitMix64(derive_seed(seed, [TAG_HARDNET, epoch, step]))`
//! and a virtual array `v = [0, 1, …, n_E − 1]`, `pos = 0`:
//!
//! ```text
//! chosen = []; neighbours_taken = 0
//! while len(chosen) < G:
//!     repeat: j = pos + rng.below(n_E − pos); swap v[pos], v[j]; c = v[pos]; pos += 1
//!     until c not in chosen                       # a seed label
//!     chosen.append(c)
//!     fill_neighbours(c)                          # geometric mode only, see below
//! ```
//!
//! The label at global position `q` then takes its k patches with
//! `rng = SplitMix64(derive_seed(seed, [TAG_PATCHES, epoch, step, q]))`: over its patch list
//! `w` (length n), for `i` in `0..n`: `j = i + rng.below(n − i)`, swap `w[i]`, `w[j]`, and keep
//! `w[i]` if its image differs from all kept ones; stop once k are kept.
//!
//! # HyNet mode
//!
//! Capacity: label `e` with `c_m` patches in image `m` can form `t_e` groups of k patches from
//! distinct images, `t_e = max { t : Σ_m min(c_m, t) ≥ k·t }` (= `floor(n/k)` when all images
//! differ). In epoch `e` label `l`'s groups come from
//! `rng = SplitMix64(derive_seed(seed, [TAG_GROUPS, epoch, l]))`: shuffle the list of its images
//! (ascending ids), then for each image in that order shuffle its patches (ascending) and append
//! the first `min(c_m, t)` to a list `L`; truncate `L` to `k·t`; group `g` is
//! `[L[g], L[g + t], …, L[g + (k−1)·t]]` (distinct images, since an image's ≤ t entries are
//! consecutive in `L`).
//!
//! Round `r` holds the eligible labels with `t_e > r` (ascending eligible order), shuffled with
//! `SplitMix64(derive_seed(seed, [TAG_ROUND, epoch, r]))` (then clustered in geometric mode);
//! a label in round `r` contributes its group `r`. Round `r` of `n_r` labels yields
//! `floor(n_r / G)` batches of consecutive positions; the last `n_r mod G` labels of the round's
//! order sit the epoch out (a different random few each epoch). Batches per epoch:
//! `N = Σ_r floor(n_r / G)`, steps numbered round by round. So within an epoch each patch is
//! used at most once, labels are distinct within a batch, and `N·G·k` patches are used,
//! `≥ k·(Σ_e t_e − R·(G − 1))` with R the number of rounds.
//!
//! # Geometric mode
//!
//! With [`GeometricConfig`] every eligible label gets up to `neighbours` candidates: the eligible
//! labels of the view within `radius` of it ([`GeometricNegatives::within`], same subject,
//! nearest first). `fill_neighbours(c)` appends, while
//! `(neighbours_taken + 1) ≤ fraction · (len(list) + 1)` (f64) and `len(list) < limit`, the
//! first candidate of `c` not yet in the list (HyNet: and in the round), counting it in
//! `neighbours_taken`; it stops at the first `c` without such a candidate. HardNet applies it to
//! the batch (limit G); HyNet to the round order: walking the shuffled round, each label not yet
//! placed is appended and then `fill_neighbours` (no limit). Labels stay distinct and every
//! round still holds each of its labels once.

use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};

use rayon::prelude::*;

use super::{
    derive_seed, shuffle, GeometricConfig, GeometricNegatives, SamplerConfig, SamplerMode,
    TAG_GROUPS, TAG_HARDNET, TAG_PATCHES, TAG_ROUND,
};
use crate::error::{Error, Result};
use crate::load::View;
use crate::rng::SplitMix64;
use crate::stream::{capacity, groups};

/// One batch for one rank.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Batch {
    /// Epoch.
    pub epoch: u64,
    /// Step within the epoch.
    pub step: usize,
    /// B distinct labels.
    pub labels: Vec<u32>,
    /// Patch-major: k blocks of B; block j holds the j-th patch of each label, so with k = 2
    /// anchors = indices[..B], positives = indices[B..]. Patches of one label come from
    /// distinct images. Global dataset indices.
    pub indices: Vec<u32>,
}

/// The last HyNet round order computed: (epoch, round, order of eligible indices).
type RoundCache = Option<(u64, usize, Arc<Vec<u32>>)>;

/// Deterministic, restartable, rank-partitioned point batches (module docs).
#[derive(Debug)]
pub struct PointBatchSampler {
    config: SamplerConfig,
    /// Dataset label of each eligible label.
    labels: Vec<u32>,
    /// CSR: eligible label e owns `patches[offsets[e]..offsets[e + 1]]`, sorted by (image, index).
    offsets: Vec<usize>,
    patches: Vec<u32>,
    /// Image id of each entry of `patches`.
    images: Vec<u32>,
    /// HyNet capacity t_e.
    capacity: Vec<u32>,
    skipped: usize,
    /// HyNet: cumulative batches at the start of each round that yields any (a prefix of rounds).
    round_starts: Vec<usize>,
    batches: usize,
    /// Geometric candidates, CSR over eligible indices.
    near_offsets: Vec<usize>,
    near: Vec<u32>,
    cache: Mutex<RoundCache>,
}

/// Patches of one label sorted by (image, index), with their images, if the label is eligible.
type LabelPatches = Option<(u32, Vec<(u32, u32)>)>;

impl PointBatchSampler {
    /// Indexes the labels of `view` (reads every patch's image id, in parallel) and checks the
    /// configuration against them.
    pub fn new(view: &View<'_>, config: SamplerConfig) -> Result<Self> {
        let (b, k, w) = (
            config.labels_per_batch,
            config.patches_per_label,
            config.world_size,
        );
        if k < 2 {
            return Err(Error::input(
                "SamplerConfig.patches_per_label",
                k,
                "must be ≥ 2 (an anchor and a positive)",
            ));
        }
        if b == 0 {
            return Err(Error::input(
                "SamplerConfig.labels_per_batch",
                b,
                "must be ≥ 1",
            ));
        }
        if w == 0 {
            return Err(Error::input("SamplerConfig.world_size", w, "must be ≥ 1"));
        }
        if config.rank >= w {
            return Err(Error::input(
                "SamplerConfig.rank",
                config.rank,
                format!("must be < world_size = {w}"),
            ));
        }
        let g = b.checked_mul(w).ok_or_else(|| {
            Error::input(
                "labels_per_batch × world_size",
                format!("{b} × {w}"),
                "overflows",
            )
        })?;
        if let Some(geo) = &config.geometric {
            check_geometric(geo)?;
        }
        let ds = view.dataset();
        let view_labels: Vec<u32> = view.label_ranges()?.into_iter().flatten().collect();
        let per_label: Vec<LabelPatches> = view_labels
            .par_iter()
            .map(|&label| {
                let mut list = ds
                    .patches_of(label)?
                    .map(|p| Ok((ds.meta(p as usize)?.image_id, p)))
                    .collect::<Result<Vec<(u32, u32)>>>()?;
                list.sort_unstable();
                let distinct = 1 + list.windows(2).filter(|w| w[0].0 != w[1].0).count();
                Ok((!list.is_empty() && distinct >= k).then_some((label, list)))
            })
            .collect::<Result<_>>()?;
        let mut s = PointBatchSampler {
            config,
            labels: Vec::new(),
            offsets: vec![0],
            patches: Vec::new(),
            images: Vec::new(),
            capacity: Vec::new(),
            skipped: 0,
            round_starts: Vec::new(),
            batches: 0,
            near_offsets: vec![0],
            near: Vec::new(),
            cache: Mutex::new(None),
        };
        for entry in per_label {
            let Some((label, list)) = entry else {
                s.skipped += 1;
                continue;
            };
            let images: Vec<u32> = list.iter().map(|&(img, _)| img).collect();
            s.capacity.push(capacity(&images, k));
            s.labels.push(label);
            s.images.extend(images);
            s.patches.extend(list.iter().map(|&(_, p)| p));
            s.offsets.push(s.patches.len());
        }
        let n_e = s.labels.len();
        if g > n_e {
            return Err(Error::input(
                "labels_per_batch × world_size",
                format!("{b} × {w} = {g}"),
                format!(
                    "must not exceed the {n_e} eligible labels (labels with ≥ {k} patches from distinct images; {} skipped)",
                    s.skipped
                ),
            ));
        }
        match config.mode {
            SamplerMode::HardNet => s.batches = s.patches.len() / (g * k),
            SamplerMode::HyNet => {
                let mut total = 0usize;
                for r in 0.. {
                    let n_r = s.capacity.iter().filter(|&&t| t as usize > r).count();
                    if n_r < g {
                        break;
                    }
                    s.round_starts.push(total);
                    total += n_r / g;
                }
                s.batches = total;
            }
        }
        if let Some(geo) = &config.geometric {
            s.index_neighbours(ds, geo)?;
        }
        Ok(s)
    }

    fn index_neighbours(&mut self, ds: &crate::Dataset, geo: &GeometricConfig) -> Result<()> {
        let eligible: HashMap<u32, u32> = self
            .labels
            .iter()
            .enumerate()
            .map(|(e, &l)| (l, e as u32))
            .collect();
        let points: Vec<_> = ds
            .points()?
            .into_iter()
            .filter(|p| eligible.contains_key(&p.label))
            .collect();
        let tree = GeometricNegatives::new(&points)?;
        let lists: Vec<Vec<u32>> = self
            .labels
            .par_iter()
            .map(|&l| {
                Ok(tree
                    .within(l, geo.radius)?
                    .into_iter()
                    .filter_map(|n| eligible.get(&n).copied())
                    .take(geo.neighbours)
                    .collect())
            })
            .collect::<Result<_>>()?;
        for list in lists {
            self.near.extend(list);
            self.near_offsets.push(self.near.len());
        }
        Ok(())
    }

    /// The configuration.
    pub fn config(&self) -> &SamplerConfig {
        &self.config
    }

    /// Batches per epoch (module docs), the same for every epoch and rank.
    pub fn batches_per_epoch(&self) -> usize {
        self.batches
    }

    /// Labels of the view skipped for having fewer than k patches from distinct images.
    pub fn skipped_labels(&self) -> usize {
        self.skipped
    }

    /// The eligible labels (dataset labels, view order).
    pub fn eligible_labels(&self) -> &[u32] {
        &self.labels
    }

    /// HyNet capacity of each eligible label: groups of k distinct-image patches per epoch.
    pub fn capacities(&self) -> &[u32] {
        &self.capacity
    }

    /// Patches each epoch's batches use, over all ranks: `batches_per_epoch · G · k`.
    pub fn patches_per_epoch(&self) -> usize {
        self.batches * self.global_labels() * self.config.patches_per_label
    }

    fn global_labels(&self) -> usize {
        self.config.labels_per_batch * self.config.world_size
    }

    /// Random access, so training restarts at (epoch, step): equals the `step`-th item of
    /// [`epoch`](Self::epoch)`(epoch)`.
    pub fn batch(&self, epoch: u64, step: usize) -> Result<Batch> {
        if step >= self.batches {
            return Err(Error::input(
                "sampler step",
                step,
                format!("must be < batches_per_epoch = {}", self.batches),
            ));
        }
        let (b, k) = (self.config.labels_per_batch, self.config.patches_per_label);
        let first = self.config.rank * b;
        let mut labels = Vec::with_capacity(b);
        let mut indices = vec![0u32; b * k];
        let mut put = |i: usize, e: u32, group: &[u32]| {
            labels.push(self.labels[e as usize]);
            for (j, &p) in group.iter().enumerate() {
                indices[j * b + i] = p;
            }
        };
        match self.config.mode {
            SamplerMode::HardNet => {
                let global = self.hardnet_labels(epoch, step);
                for (i, &e) in global[first..first + b].iter().enumerate() {
                    let q = (first + i) as u64;
                    let key = derive_seed(self.config.seed, &[TAG_PATCHES, epoch, step as u64, q]);
                    put(i, e, &self.pick(e, &mut SplitMix64::new(key)));
                }
            }
            SamplerMode::HyNet => {
                let round = self.round_starts.partition_point(|&s| s <= step) - 1;
                let within = step - self.round_starts[round];
                let order = self.round_order(epoch, round);
                let start = within * self.global_labels() + first;
                for (i, &e) in order[start..start + b].iter().enumerate() {
                    let groups = self.groups(e, epoch);
                    put(i, e, &groups[round * k..(round + 1) * k]);
                }
            }
        }
        Ok(Batch {
            epoch,
            step,
            labels,
            indices,
        })
    }

    /// All batches of `epoch`, in step order.
    pub fn epoch(&self, epoch: u64) -> impl Iterator<Item = Result<Batch>> + '_ {
        (0..self.batches).map(move |step| self.batch(epoch, step))
    }

    fn label_patches(&self, e: u32) -> (&[u32], &[u32]) {
        let r = self.offsets[e as usize]..self.offsets[e as usize + 1];
        (&self.patches[r.clone()], &self.images[r])
    }

    fn neighbours_of(&self, e: u32) -> &[u32] {
        if self.near_offsets.len() <= 1 {
            return &[];
        }
        &self.near[self.near_offsets[e as usize]..self.near_offsets[e as usize + 1]]
    }

    fn fraction(&self) -> f64 {
        self.config.geometric.map_or(0.0, |g| g.fraction)
    }

    /// The G eligible indices of a HardNet batch (module docs).
    fn hardnet_labels(&self, epoch: u64, step: usize) -> Vec<u32> {
        let g = self.global_labels();
        let n = self.labels.len();
        let mut rng = SplitMix64::new(derive_seed(
            self.config.seed,
            &[TAG_HARDNET, epoch, step as u64],
        ));
        // Sparse virtual Fisher–Yates array: entries not in the map hold their own index.
        let mut moved: HashMap<usize, u32> = HashMap::new();
        let mut pos = 0usize;
        let mut chosen = Vec::with_capacity(g);
        let mut in_batch = HashSet::with_capacity(g);
        let mut taken = 0usize;
        let fraction = self.fraction();
        while chosen.len() < g {
            let seed_label = loop {
                // Invariant: fewer than g ≤ n labels are chosen, and every unchosen label is in
                // v[pos..n], so pos < n here.
                let j = pos + rng.below((n - pos) as u64) as usize;
                let at_j = moved.get(&j).copied().unwrap_or(j as u32);
                let at_pos = moved.get(&pos).copied().unwrap_or(pos as u32);
                moved.insert(j, at_pos);
                moved.insert(pos, at_j);
                pos += 1;
                if !in_batch.contains(&at_j) {
                    break at_j;
                }
            };
            chosen.push(seed_label);
            in_batch.insert(seed_label);
            while chosen.len() < g && (taken + 1) as f64 <= fraction * (chosen.len() + 1) as f64 {
                let Some(&c) = self
                    .neighbours_of(seed_label)
                    .iter()
                    .find(|c| !in_batch.contains(*c))
                else {
                    break;
                };
                chosen.push(c);
                in_batch.insert(c);
                taken += 1;
            }
        }
        chosen
    }

    /// HardNet: k patches of eligible label e from distinct images (module docs).
    fn pick(&self, e: u32, rng: &mut SplitMix64) -> Vec<u32> {
        let (patches, images) = self.label_patches(e);
        let k = self.config.patches_per_label;
        let mut w: Vec<usize> = (0..patches.len()).collect();
        let mut kept: Vec<usize> = Vec::with_capacity(k);
        for i in 0..w.len() {
            let j = i + rng.below((w.len() - i) as u64) as usize;
            w.swap(i, j);
            if kept.iter().all(|&q| images[q] != images[w[i]]) {
                kept.push(w[i]);
                if kept.len() == k {
                    break;
                }
            }
        }
        kept.into_iter().map(|q| patches[q]).collect()
    }

    /// HyNet: the t_e groups of eligible label e in `epoch`, concatenated (k patches each).
    fn groups(&self, e: u32, epoch: u64) -> Vec<u32> {
        let (patches, images) = self.label_patches(e);
        let key = derive_seed(
            self.config.seed,
            &[TAG_GROUPS, epoch, u64::from(self.labels[e as usize])],
        );
        let (k, t) = (self.config.patches_per_label, self.capacity[e as usize]);
        groups(patches, images, k, t as usize, &mut SplitMix64::new(key))
    }

    /// HyNet: round r's order of eligible indices in `epoch` (cached: the last one computed).
    fn round_order(&self, epoch: u64, round: usize) -> Arc<Vec<u32>> {
        if let Ok(cache) = self.cache.lock() {
            if let Some((e, r, order)) = cache.as_ref() {
                if *e == epoch && *r == round {
                    return Arc::clone(order);
                }
            }
        }
        let mut members: Vec<u32> = (0..self.labels.len() as u32)
            .filter(|&e| self.capacity[e as usize] as usize > round)
            .collect();
        let key = derive_seed(self.config.seed, &[TAG_ROUND, epoch, round as u64]);
        shuffle(&mut members, &mut SplitMix64::new(key));
        let order = if self.fraction() > 0.0 {
            self.cluster(&members, round)
        } else {
            members
        };
        let order = Arc::new(order);
        if let Ok(mut cache) = self.cache.lock() {
            *cache = Some((epoch, round, Arc::clone(&order)));
        }
        order
    }

    /// Geometric HyNet: each label followed by neighbours in the round (module docs).
    fn cluster(&self, shuffled: &[u32], round: usize) -> Vec<u32> {
        let fraction = self.fraction();
        let mut placed = vec![false; self.labels.len()];
        let mut order = Vec::with_capacity(shuffled.len());
        let mut taken = 0usize;
        for &c in shuffled {
            if placed[c as usize] {
                continue;
            }
            placed[c as usize] = true;
            order.push(c);
            while (taken + 1) as f64 <= fraction * (order.len() + 1) as f64 {
                let Some(&n) = self
                    .neighbours_of(c)
                    .iter()
                    .find(|&&n| !placed[n as usize] && self.capacity[n as usize] as usize > round)
                else {
                    break;
                };
                placed[n as usize] = true;
                order.push(n);
                taken += 1;
            }
        }
        order
    }
}

fn check_geometric(geo: &GeometricConfig) -> Result<()> {
    if !(geo.radius.is_finite() && geo.radius > 0.0) {
        return Err(Error::input(
            "GeometricConfig.radius",
            geo.radius,
            "must be finite and > 0",
        ));
    }
    if !(geo.fraction >= 0.0 && geo.fraction < 1.0) {
        return Err(Error::input(
            "GeometricConfig.fraction",
            geo.fraction,
            "must be in [0, 1)",
        ));
    }
    if geo.neighbours == 0 {
        return Err(Error::input("GeometricConfig.neighbours", 0, "must be ≥ 1"));
    }
    Ok(())
}
