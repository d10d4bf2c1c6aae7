//! The epoch order (module docs of [`crate::stream`], steps 1–5): a pure function of the
//! layout, the options and the epoch, evaluated lazily one shuffle block at a time.

use std::ops::Range;
use std::sync::Arc;

use super::{StreamOptions, Tail, TAG_STREAM_BLOCK, TAG_STREAM_SHARDS};
use crate::error::{Error, Result};
use crate::format::{Split, VersionId};
use crate::load::Dataset;
use crate::rng::{derive_seed, shuffle, SplitMix64};

/// The samples a stream reads, by shard in manifest order: patches (dataset indices), or for a
/// point stream the labels with at least k patches. Consecutive entries of one shard move
/// together.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Layout {
    /// The version the shards belong to.
    pub version: VersionId,
    /// `(shard number in the manifest, samples it holds)`, manifest order, non-empty ranges.
    pub shards: Vec<(u32, Range<u32>)>,
}

impl Layout {
    /// The shards of `ds` whose subject is in `split` (every shard for `None`).
    pub fn of(ds: &Dataset, split: Option<Split>) -> Result<Layout> {
        let mut shards = Vec::new();
        for s in 0..ds.num_shards() {
            let range = ds.shard_range(s)?;
            if !range.is_empty() && split.is_none_or(|want| ds.shard_split(s) == Some(want)) {
                shards.push((s as u32, range));
            }
        }
        Ok(Layout {
            version: ds.id(),
            shards,
        })
    }

    /// The layout `options` read from `ds`: [`Layout::of`] for a patch stream, the labels of
    /// each shard with at least `views` patches for a point stream.
    pub fn for_options(ds: &Dataset, options: &StreamOptions) -> Result<Layout> {
        let patches = Self::of(ds, options.split)?;
        if options.views == 0 {
            return Ok(patches);
        }
        let k = options.views;
        let mut shards = Vec::new();
        for (s, range) in patches.shards {
            let (first, last) = (
                ds.label_of(range.start as usize)?,
                ds.label_of(range.end as usize - 1)?,
            );
            let mut run: Option<Range<u32>> = None;
            for label in first..=last {
                let n = ds.patches_of(label)?.len() as u32;
                match (&mut run, n >= k) {
                    (Some(r), true) => r.end = label + 1,
                    (None, true) => run = Some(label..label + 1),
                    (Some(_), false) => shards.extend(run.take().map(|r| (s, r))),
                    (None, false) => {}
                }
            }
            shards.extend(run.map(|r| (s, r)));
        }
        Ok(Layout {
            version: patches.version,
            shards,
        })
    }

    /// Samples in the layout.
    pub fn len(&self) -> u64 {
        self.shards
            .iter()
            .map(|(_, r)| u64::from(r.end - r.start))
            .sum()
    }

    /// True when the layout holds no sample.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Consecutive dataset indices of one shard inside a partition; consecutive pieces of one
/// shard form a span.
#[derive(Clone, Debug)]
struct Piece {
    shard: u32,
    indices: Range<u32>,
}

/// A shuffle block: `pieces[pieces]` of one partition, starting at partition index `start`.
#[derive(Clone, Debug)]
struct Block {
    start: u64,
    pieces: Range<usize>,
}

/// The order of one epoch. `Send + Sync`; read it through a [`Cursor`].
#[derive(Debug)]
pub struct EpochOrder {
    epoch: u64,
    options: StreamOptions,
    /// L: samples per partition.
    part_len: u64,
    /// N: samples of the layout.
    samples: u64,
    pieces: Vec<Piece>,
    /// Blocks of each partition, by start.
    blocks: Vec<Vec<Block>>,
}

impl EpochOrder {
    /// The order of `epoch` over `layout` (steps 1–4 of the module docs; O(shards + spans)).
    pub fn new(layout: &Layout, options: &StreamOptions, epoch: u64) -> Result<Self> {
        options.check()?;
        let samples = layout.len();
        if samples == 0 {
            return Err(Error::input(
                "stream layout",
                "0 samples",
                "a stream needs at least one patch (check the split)",
            ));
        }
        let c = u64::from(options.partitions);
        let unit = c * u64::from(options.chunk);
        let part_len = match options.tail {
            Tail::Drop => samples / unit * u64::from(options.chunk),
            Tail::Pad => samples.div_ceil(unit) * u64::from(options.chunk),
        };
        if part_len == 0 {
            return Err(Error::input(
                "stream options",
                format!("{samples} samples, partitions × chunk = {unit}"),
                "tail = drop leaves no sample: lower partitions or chunk, or use tail = pad",
            ));
        }
        // Pad repeats fewer than C·u positions, but options may come from a (hostile) state:
        // refuse an epoch that would hold more than twice the samples plus 2^20 positions
        // (its pieces are allocated up front).
        let total = c * part_len;
        if total > 2 * samples + (1 << 20) {
            return Err(Error::input(
                "stream options",
                format!("{samples} samples, partitions × chunk = {unit}, tail = pad"),
                format!("the epoch would hold {total} positions: lower partitions or chunk"),
            ));
        }
        // Consecutive entries of one shard move together.
        let mut groups: Vec<&[(u32, Range<u32>)]> =
            layout.shards.chunk_by(|a, b| a.0 == b.0).collect();
        if options.shuffle {
            let mut rng = SplitMix64::new(derive_seed(options.seed, &[TAG_STREAM_SHARDS, epoch]));
            shuffle(&mut groups, &mut rng);
        }
        let order: Vec<(u32, Range<u32>)> = groups.into_iter().flatten().cloned().collect();
        let (pieces, blocks) = partition_pieces(&order, part_len, options);
        Ok(EpochOrder {
            epoch,
            options: options.clone(),
            part_len,
            samples,
            pieces,
            blocks,
        })
    }

    /// The epoch.
    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    /// The options.
    pub fn options(&self) -> &StreamOptions {
        &self.options
    }

    /// Positions in the epoch's global order: partitions × samples per partition.
    pub fn len(&self) -> u64 {
        u64::from(self.options.partitions) * self.part_len
    }

    /// Never true: an order holds at least one position.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Samples per partition (L).
    pub fn partition_len(&self) -> u64 {
        self.part_len
    }

    /// Samples of the layout (N).
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Samples of the layout left out of this epoch by `tail = drop` (N − C·L).
    pub fn dropped(&self) -> u64 {
        self.samples.saturating_sub(self.len())
    }

    /// Positions that repeat a sample under `tail = pad` (C·L − N).
    pub fn padded(&self) -> u64 {
        self.len().saturating_sub(self.samples)
    }

    /// `(partition, partition index)` of global position `p < len` (step 5).
    pub fn locate(&self, p: u64) -> (usize, u64) {
        let u = u64::from(self.options.chunk);
        let c = u64::from(self.options.partitions);
        let q = p / u;
        ((q % c) as usize, (q / c) * u + p % u)
    }

    /// The number of shuffle blocks of partition `c`.
    pub fn blocks_in(&self, c: usize) -> usize {
        self.blocks[c].len()
    }

    /// `(block, offset in block)` of partition index `i`.
    fn block_of(&self, c: usize, i: u64) -> (usize, u64) {
        let blocks = &self.blocks[c];
        let b = blocks.partition_point(|blk| blk.start <= i) - 1;
        (b, i - blocks[b].start)
    }

    /// Partition index range `[start, end)` of block `b` of partition `c`.
    fn block_range(&self, c: usize, b: usize) -> Range<u64> {
        let blocks = &self.blocks[c];
        let end = blocks.get(b + 1).map_or(self.part_len, |n| n.start);
        blocks[b].start..end
    }

    /// The distinct shards block `b` of partition `c` reads.
    pub fn block_shards(&self, c: usize, b: usize) -> Vec<u32> {
        let mut shards: Vec<u32> = self.pieces[self.blocks[c][b].pieces.clone()]
            .iter()
            .map(|s| s.shard)
            .collect();
        shards.sort_unstable();
        shards.dedup();
        shards
    }

    /// The dataset indices of block `b` of partition `c`, in order (shuffled unless
    /// `shuffle = false`).
    pub fn block_indices(&self, c: usize, b: usize) -> Vec<u32> {
        let mut out: Vec<u32> = self.pieces[self.blocks[c][b].pieces.clone()]
            .iter()
            .flat_map(|s| s.indices.clone())
            .collect();
        if self.options.shuffle {
            let words = [TAG_STREAM_BLOCK, self.epoch, c as u64, b as u64];
            shuffle(
                &mut out,
                &mut SplitMix64::new(derive_seed(self.options.seed, &words)),
            );
        }
        out
    }

    /// A reader of this order that keeps the last few blocks it used.
    pub fn cursor(self: &Arc<Self>) -> Cursor {
        Cursor {
            order: Arc::clone(self),
            blocks: Vec::new(),
        }
    }

    /// The largest number of blocks of any partition that a window of `w` consecutive partition
    /// indices overlaps (the worst window starts at the last index of some block).
    pub fn max_blocks_in_window(&self, w: u64) -> u64 {
        let mut most = 0u64;
        for (c, blocks) in self.blocks.iter().enumerate() {
            let mut last = 0usize;
            for first in 0..blocks.len() {
                let reach = self.block_range(c, first).end - 1 + (w.max(1) - 1);
                last = last.max(first);
                while last + 1 < blocks.len() && blocks[last + 1].start <= reach {
                    last += 1;
                }
                most = most.max((last - first + 1) as u64);
            }
        }
        most
    }

    /// Distinct shards of the layout this epoch reads.
    pub fn distinct_shards(&self) -> u64 {
        let mut shards: Vec<u32> = self.pieces.iter().map(|s| s.shard).collect();
        shards.sort_unstable();
        shards.dedup();
        shards.len() as u64
    }
}

/// Steps 2–4: the shard-ordered samples (repeated cyclically under pad) cut into partitions of
/// `part_len`, each into pieces at entry and partition boundaries, pieces into spans at shard
/// changes, and spans into blocks of `block_shards`.
fn partition_pieces(
    order: &[(u32, Range<u32>)],
    part_len: u64,
    options: &StreamOptions,
) -> (Vec<Piece>, Vec<Vec<Block>>) {
    let per_block = options.block_shards as usize;
    let mut pieces = Vec::new();
    let mut blocks: Vec<Vec<Block>> = Vec::with_capacity(options.partitions as usize);
    let mut source = order.iter().cycle().cloned();
    let mut pending: Option<(u32, Range<u32>)> = None;
    for _ in 0..options.partitions {
        let mut part_blocks: Vec<Block> = Vec::new();
        let (mut filled, mut spans_in_block) = (0u64, 0usize);
        let mut previous: Option<u32> = None;
        while filled < part_len {
            // Invariant: `order` is non-empty (the layout has samples), so the cycle never ends.
            let (shard, range) = pending
                .take()
                .unwrap_or_else(|| source.next().expect("cycle"));
            let take = u64::from(range.end - range.start).min(part_len - filled) as u32;
            let cut = range.start + take;
            if cut < range.end {
                pending = Some((shard, cut..range.end));
            }
            if previous != Some(shard) {
                if spans_in_block == per_block || part_blocks.is_empty() {
                    part_blocks.push(Block {
                        start: filled,
                        pieces: pieces.len()..pieces.len(),
                    });
                    spans_in_block = 0;
                }
                spans_in_block += 1;
                previous = Some(shard);
            }
            pieces.push(Piece {
                shard,
                indices: range.start..cut,
            });
            part_blocks.last_mut().expect("pushed above").pieces.end = pieces.len();
            filled += u64::from(take);
        }
        blocks.push(part_blocks);
    }
    (pieces, blocks)
}

/// `((partition, block), its indices in order)`.
type CachedBlock = ((usize, usize), Arc<[u32]>);

/// Reads positions of an [`EpochOrder`], keeping recently used blocks' permutations.
#[derive(Debug)]
pub struct Cursor {
    order: Arc<EpochOrder>,
    /// Most recent last.
    blocks: Vec<CachedBlock>,
}

impl Cursor {
    /// The order read.
    pub fn order(&self) -> &Arc<EpochOrder> {
        &self.order
    }

    /// The dataset index at global position `p` (`p ≥ len` wraps: the pad rule of step 6).
    pub fn index_at(&mut self, p: u64) -> u32 {
        let order = Arc::clone(&self.order);
        let (c, i) = order.locate(p % order.len());
        let (b, offset) = order.block_of(c, i);
        let indices = self.block(c, b);
        indices[offset as usize]
    }

    /// Appends the dataset indices at global positions `positions` (wrapping as
    /// [`Cursor::index_at`]) to `out`: the same values, copied a run at a time (a run stays in
    /// one chunk and one block), without a division per position.
    pub fn extend_indices(&mut self, positions: Range<u64>, out: &mut Vec<u32>) {
        let order = Arc::clone(&self.order);
        let (len, chunk) = (order.len(), u64::from(order.options.chunk));
        // With one partition consecutive chunks are consecutive in it: a run crosses them.
        let one_partition = order.options.partitions == 1;
        let mut p = positions.start;
        while p < positions.end {
            let q = p % len;
            let (c, i) = order.locate(q);
            let (b, offset) = order.block_of(c, i);
            let in_chunk = if one_partition {
                u64::MAX
            } else {
                chunk - q % chunk
            };
            let run = in_chunk
                .min(order.block_range(c, b).end - i)
                .min(len - q)
                .min(positions.end - p);
            let indices = self.block(c, b);
            out.extend_from_slice(&indices[offset as usize..(offset + run) as usize]);
            p += run;
        }
    }

    /// Block `(c, b)`'s indices, computed on a miss; keeps one block per partition and two more.
    fn block(&mut self, c: usize, b: usize) -> Arc<[u32]> {
        if let Some(k) = self.blocks.iter().position(|(key, _)| *key == (c, b)) {
            let hit = self.blocks.remove(k);
            let indices = Arc::clone(&hit.1);
            self.blocks.push(hit);
            return indices;
        }
        let keep = self.order.options.partitions as usize + 2;
        if self.blocks.len() >= keep {
            self.blocks.remove(0);
        }
        let indices: Arc<[u32]> = self.order.block_indices(c, b).into();
        debug_assert_eq!(
            indices.len() as u64,
            self.order.block_range(c, b).end - self.order.block_range(c, b).start
        );
        self.blocks.push(((c, b), Arc::clone(&indices)));
        indices
    }
}
