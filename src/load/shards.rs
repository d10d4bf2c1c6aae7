//! Shard-level access for streaming readers: which patches a shard holds, its split, and
//! mapping a shard without keeping it (the caller's handle pins it; dropping the handle lets a
//! bounded cache evict it).

use std::ops::Range;

use super::Dataset;
use crate::error::{Error, Result};
use crate::format::shard::ShardColumns;
use crate::format::Split;

impl Dataset {
    /// The store the version was opened from.
    pub fn store(&self) -> &crate::store::Store {
        &self.store
    }

    fn check_shard(&self, s: usize) -> Result<()> {
        if s < self.shards.len() {
            Ok(())
        } else {
            Err(Error::IndexOutOfRange {
                index: s as u64,
                len: self.shards.len() as u64,
            })
        }
    }

    /// The dataset indices shard `s` holds.
    pub fn shard_range(&self, s: usize) -> Result<Range<u32>> {
        self.check_shard(s)?;
        // Invariant: open checked that the starts are cumulative and total ≤ u32::MAX.
        Ok(self.shard_starts[s] as u32..self.shard_starts[s + 1] as u32)
    }

    /// The shard that holds patch `index`.
    pub fn shard_of(&self, index: usize) -> Result<usize> {
        self.check_index(index)?;
        let i = index as u64;
        Ok(self.shard_starts.partition_point(|&start| start <= i) - 1)
    }

    /// The split of shard `s`'s subject (`None` when the subjects table does not name it,
    /// which open has ruled out).
    pub fn shard_split(&self, s: usize) -> Option<Split> {
        let subject = &self.manifest.shards.get(s)?.subject;
        self.subjects
            .iter()
            .find(|row| &row.id == subject)
            .map(|row| row.split)
    }

    /// Shard `s`, mapped into the dataset and kept there (as random access does), shared.
    pub fn kept_shard(&self, s: usize) -> Result<ShardColumns> {
        self.check_shard(s)?;
        self.shard(s).cloned()
    }

    /// True when shard `s` is mapped in the dataset (read once and kept), so reading it
    /// again maps, checks and fetches nothing.
    pub fn is_mapped(&self, s: usize) -> bool {
        self.shards.get(s).is_some_and(|c| c.get().is_some())
    }

    /// Shard `s`, checked as on first use, without keeping it in the dataset: a shard the
    /// dataset has already mapped is shared; otherwise the returned columns own the only
    /// mapping (and, for a remote store, the pin on the cache entry), with every page faulted
    /// in up front (the caller is about to read the whole shard).
    pub fn load_shard(&self, s: usize) -> Result<ShardColumns> {
        self.check_shard(s)?;
        match self.shards[s].get() {
            Some(columns) => Ok(columns.clone()),
            None => self.map_shard_with(s, true),
        }
    }
}
