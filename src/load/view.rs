//! Views: a split or a subject as an ordered list of patch ranges, with local indices.

use std::ops::Range;

use super::{Dataset, Normalize};
use crate::error::{Error, Result};
use crate::format::PATCH_BYTES;

/// A subset of a dataset's patches (a split, a subject), addressed by local index `0..len`.
/// Costs one range per subject, never per patch.
#[derive(Clone, Debug)]
pub struct View<'a> {
    dataset: &'a Dataset,
    ranges: Vec<Range<u32>>,
    /// `starts[k]` = local index of `ranges[k].start`.
    starts: Vec<usize>,
    len: usize,
}

impl<'a> View<'a> {
    pub(super) fn new(dataset: &'a Dataset, ranges: Vec<Range<u32>>) -> Self {
        let mut starts = Vec::with_capacity(ranges.len());
        let mut len = 0usize;
        for r in &ranges {
            starts.push(len);
            len += r.len();
        }
        View {
            dataset,
            ranges,
            starts,
            len,
        }
    }

    /// The dataset this view reads from.
    pub fn dataset(&self) -> &'a Dataset {
        self.dataset
    }

    /// Number of patches.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when the view holds no patch.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The dataset patch ranges making up the view.
    pub fn ranges(&self) -> &[Range<u32>] {
        &self.ranges
    }

    /// The dataset index of local patch `j`.
    pub fn global(&self, j: usize) -> Result<u32> {
        if j >= self.len {
            return Err(Error::IndexOutOfRange {
                index: j as u64,
                len: self.len as u64,
            });
        }
        let k = self.starts.partition_point(|&s| s <= j) - 1;
        Ok(self.ranges[k].start + (j - self.starts[k]) as u32)
    }

    /// Dataset indices of all patches, in order.
    pub fn indices(&self) -> impl Iterator<Item = u32> + '_ {
        self.ranges.iter().flat_map(|r| r.clone())
    }

    /// The labels whose patches the view holds, as ranges (labels never straddle subjects).
    pub fn label_ranges(&self) -> Result<Vec<Range<u32>>> {
        self.ranges
            .iter()
            .filter(|r| !r.is_empty())
            .map(|r| {
                let first = self.dataset.label_of(r.start as usize)?;
                let last = self.dataset.label_of(r.end as usize - 1)?;
                Ok(first..last + 1)
            })
            .collect()
    }

    /// The pixels of local patch `j`.
    pub fn patch(&self, j: usize) -> Result<&'a [u8; PATCH_BYTES]> {
        self.dataset.patch(self.global(j)? as usize)
    }

    /// Gathers local patches into `out` (see [`Dataset::gather`]).
    pub fn gather(&self, local: &[u32], out: &mut [u8]) -> Result<()> {
        let global = self.to_global(local)?;
        self.dataset.gather(&global, out)
    }

    /// Gathers local patches as f32 (see [`Dataset::gather_f32`]).
    pub fn gather_f32(
        &self,
        local: &[u32],
        size: usize,
        normalize: Normalize,
        out: &mut [f32],
    ) -> Result<()> {
        let global = self.to_global(local)?;
        self.dataset.gather_f32(&global, size, normalize, out)
    }

    fn to_global(&self, local: &[u32]) -> Result<Vec<u32>> {
        local.iter().map(|&j| self.global(j as usize)).collect()
    }
}
