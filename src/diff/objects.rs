//! Objects shared by the two versions and not, by kind with raw bytes, and the cost of
//! publishing B where A is: what `porepatch push` of B sends to a store holding A.

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::format::{ObjectId, ObjectKind};
use crate::load::Dataset;
use crate::store::transfer::version_objects;

/// Objects of one kind.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct KindObjects {
    /// In both versions.
    pub shared: u64,
    /// Their raw bytes.
    pub shared_bytes: u64,
    /// Only in A.
    pub only_a: u64,
    /// Their raw bytes.
    pub only_a_bytes: u64,
    /// Only in B.
    pub only_b: u64,
    /// Their raw bytes.
    pub only_b_bytes: u64,
}

/// What a push of B sends to a store that holds A (and what A's parents bring along):
/// B's manifest and objects, through its parents present in B's store, less those.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PushCost {
    /// Objects sent.
    pub objects: u64,
    /// Raw bytes sent.
    pub bytes: u64,
    /// Objects the push needs that the store already holds.
    pub present: u64,
    /// Their raw bytes.
    pub present_bytes: u64,
}

/// The objects section.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Objects {
    /// By kind (`manifest`, `shard`, `table:points`, …): each version's manifest and the
    /// objects it lists.
    pub by_kind: BTreeMap<String, KindObjects>,
    /// Publishing B where A is.
    pub push: PushCost,
}

impl Objects {
    /// Objects only in A.
    pub fn only_a(&self) -> u64 {
        self.by_kind.values().map(|k| k.only_a).sum()
    }

    /// Objects only in B.
    pub fn only_b(&self) -> u64 {
        self.by_kind.values().map(|k| k.only_b).sum()
    }
}

type Listed = BTreeMap<ObjectId, (ObjectKind, u64)>;

fn listed(ds: &Dataset) -> Listed {
    let m = ds.manifest();
    // The manifest's own bytes count as the push counts them: its canonical JSON.
    let own = m.to_canonical_json().map_or(0, |j| j.len() as u64);
    let mut out: Listed = m
        .objects()
        .into_iter()
        .map(|o| (o.id, (o.kind, o.raw_size)))
        .collect();
    out.insert(ds.id(), (ObjectKind::Manifest, own));
    out
}

pub(super) fn objects(a: &Dataset, b: &Dataset) -> Result<Objects> {
    let (la, lb) = (listed(a), listed(b));
    let mut by_kind: BTreeMap<String, KindObjects> = BTreeMap::new();
    for (id, &(kind, size)) in &la {
        let k = by_kind.entry(kind.to_string()).or_default();
        if lb.contains_key(id) {
            k.shared += 1;
            k.shared_bytes += size;
        } else {
            k.only_a += 1;
            k.only_a_bytes += size;
        }
    }
    for (id, &(kind, size)) in &lb {
        if !la.contains_key(id) {
            let k = by_kind.entry(kind.to_string()).or_default();
            k.only_b += 1;
            k.only_b_bytes += size;
        }
    }
    let held: BTreeSet<ObjectId> = version_objects(a.store(), a.id())?
        .into_iter()
        .map(|(id, _, _)| id)
        .collect();
    let mut push = PushCost::default();
    for (id, _, size) in version_objects(b.store(), b.id())? {
        if held.contains(&id) {
            push.present += 1;
            push.present_bytes += size;
        } else {
            push.objects += 1;
            push.bytes += size;
        }
    }
    Ok(Objects { by_kind, push })
}
