//! Patches of persisted points seen in the same image (paired by image name): how far their
//! centres moved, optionally how much their pixels changed; and which of A's verification
//! pairs are still pairs of B. A subject whose shard objects are the same in both versions has
//! the same patches: nothing is read for it.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::points::Matched;
use super::subjects::{Detail, Side, SubjectsDiff, Tables};
use super::summary::Summary;
use crate::error::Result;
use crate::format::{PairRow, PointRow, PATCH_BYTES};
use crate::load::Dataset;

/// A subject's patches of persisted points.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PatchMatch {
    /// The shard objects are the same: patches equal by construction, none read.
    pub identical_shards: bool,
    /// Patch pairs compared (same point, same image).
    pub compared: u64,
    /// Patches of persisted points in A whose image has no patch of the point in B.
    pub only_a: u64,
    /// The same for B.
    pub only_b: u64,
    /// Distance between the patch centres, pixels.
    pub centre_displacement_px: Summary,
    /// Mean absolute difference of the 4096 pixel values (0–255), with `--pixels`.
    pub mean_abs_diff: Option<Summary>,
}

/// Patches over all subjects compared.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PatchesDiff {
    /// Subjects compared.
    pub subjects: u64,
    /// Of those, with the same shard objects (not read).
    pub identical_shards: u64,
    /// Patch pairs compared.
    pub compared: u64,
    /// See [`PatchMatch::only_a`].
    pub only_a: u64,
    /// See [`PatchMatch::only_b`].
    pub only_b: u64,
    /// Pooled over subjects.
    pub centre_displacement_px: Summary,
    /// Pooled, with `--pixels`.
    pub mean_abs_diff: Option<Summary>,
}

/// Why a patch of A has no counterpart in B.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Lost {
    /// Its point did not persist.
    Point,
    /// The point persisted, but not seen in that image.
    View,
}

/// A subject's compared patches, with the raw values pooled into [`PatchesDiff`].
pub(super) struct Compared {
    identical_shards: bool,
    only_a: u64,
    only_b: u64,
    centre: Vec<f64>,
    mad: Vec<f64>,
    /// The subject's patches of A's pairs: `(A patch, B patch or why none)`, sorted.
    pairs: Vec<(u32, std::result::Result<u32, Lost>)>,
}

impl Compared {
    pub fn report(&self, pixels: bool) -> PatchMatch {
        PatchMatch {
            identical_shards: self.identical_shards,
            compared: self.centre.len() as u64,
            only_a: self.only_a,
            only_b: self.only_b,
            centre_displacement_px: Summary::of(self.centre.clone()),
            mean_abs_diff: pixels.then(|| Summary::of(self.mad.clone())),
        }
    }
}

impl PatchesDiff {
    pub(super) fn pool(details: &[Detail], pixels: bool) -> Self {
        let mut out = PatchesDiff::default();
        let (mut centre, mut mad) = (Vec::new(), Vec::new());
        for c in details.iter().filter_map(|d| d.compared.as_ref()) {
            out.subjects += 1;
            out.identical_shards += u64::from(c.identical_shards);
            out.only_a += c.only_a;
            out.only_b += c.only_b;
            centre.extend_from_slice(&c.centre);
            mad.extend_from_slice(&c.mad);
        }
        out.compared = centre.len() as u64;
        out.centre_displacement_px = Summary::of(centre);
        out.mean_abs_diff = pixels.then(|| Summary::of(mad));
        out
    }
}

/// Every patch index of A's pairs, sorted, distinct.
pub(super) fn pair_patches(pairs: &[PairRow]) -> Vec<u32> {
    let mut v: Vec<u32> = pairs.iter().flat_map(|p| [p.patch_a, p.patch_b]).collect();
    v.sort_unstable();
    v.dedup();
    v
}

/// One side's patches of a point, keyed by image name: (name, patch index).
fn views(
    side: &Side<'_>,
    names: &BTreeMap<u32, String>,
    p: &PointRow,
    read: bool,
) -> Result<Vec<(String, u32)>> {
    let range = side.ds.patches_of(p.label)?;
    if !read {
        return Ok(range.map(|i| (String::new(), i)).collect());
    }
    range
        .map(|i| {
            let image = side.ds.meta(i as usize)?.image_id;
            // Without cameras rows the image id is the only name there is.
            let name = names
                .get(&image)
                .cloned()
                .unwrap_or_else(|| format!("#{image}"));
            Ok((name, i))
        })
        .collect()
}

fn image_names(side: &Side<'_>, id: &str) -> BTreeMap<u32, String> {
    side.cameras_of(id)
        .iter()
        .map(|c| (c.image_id, c.name.clone()))
        .collect()
}

/// Compares subject `id`'s patches of the points `m` matched.
pub(super) fn compare_subject(
    t: &Tables<'_>,
    id: &str,
    m: &Matched,
    pixels: bool,
    pair_patches: &[u32],
) -> Result<Compared> {
    let (pa, pb) = (t.a.points_of(id), t.b.points_of(id));
    let same: Vec<_> =
        t.a.shards_of(id)
            .map(|s| t.a.ds.manifest().shards[s].id)
            .collect();
    let identical = same
        == t.b
            .shards_of(id)
            .map(|s| t.b.ds.manifest().shards[s].id)
            .collect::<Vec<_>>();
    let (na, nb) = (image_names(&t.a, id), image_names(&t.b, id));
    let mut c = Compared {
        identical_shards: identical,
        only_a: 0,
        only_b: 0,
        centre: Vec::new(),
        mad: Vec::new(),
        pairs: Vec::new(),
    };
    let mut mapped: BTreeMap<u32, u32> = BTreeMap::new();
    let mut persisted = vec![false; pa.len()];
    for &(i, j) in &m.pairs {
        persisted[i] = true;
        let (va, vb) = (
            views(&t.a, &na, &pa[i], !identical)?,
            views(&t.b, &nb, &pb[j], !identical)?,
        );
        if identical {
            // The same shard rows: patch k of the point is patch k in both.
            for (x, y) in va.iter().zip(&vb) {
                c.centre.push(0.0);
                c.mad.extend(pixels.then_some(0.0));
                mapped.insert(x.1, y.1);
            }
            continue;
        }
        let by_name: BTreeMap<&str, u32> = vb.iter().map(|(n, k)| (n.as_str(), *k)).collect();
        for (name, ka) in &va {
            let Some(&kb) = by_name.get(name.as_str()) else {
                c.only_a += 1;
                continue;
            };
            let (ma, mb) = (t.a.ds.meta(*ka as usize)?, t.b.ds.meta(kb as usize)?);
            c.centre
                .push(f64::from(ma.x - mb.x).hypot(f64::from(ma.y - mb.y)));
            if pixels {
                c.mad.push(mean_abs_diff(
                    t.a.ds.patch(*ka as usize)?,
                    t.b.ds.patch(kb as usize)?,
                ));
            }
            mapped.insert(*ka, kb);
        }
        // Saturating: a hostile shard may name one image twice for a point.
        let paired = va
            .iter()
            .filter(|(n, _)| by_name.contains_key(n.as_str()))
            .count();
        c.only_b += (vb.len() as u64).saturating_sub(paired as u64);
    }
    c.pairs = subject_pairs(t.a.ds, pa, &persisted, &mapped, pair_patches)?;
    Ok(c)
}

/// For the subject's patches among `pair_patches`: their B patch, or why there is none.
fn subject_pairs(
    ds: &Dataset,
    points: &[PointRow],
    persisted: &[bool],
    mapped: &BTreeMap<u32, u32>,
    pair_patches: &[u32],
) -> Result<Vec<(u32, std::result::Result<u32, Lost>)>> {
    let (Some(first), Some(last)) = (points.first(), points.last()) else {
        return Ok(Vec::new());
    };
    let (lo, hi) = (
        ds.patches_of(first.label)?.start,
        ds.patches_of(last.label)?.end,
    );
    let from = pair_patches.partition_point(|&p| p < lo);
    let to = pair_patches.partition_point(|&p| p < hi);
    pair_patches[from..to]
        .iter()
        .map(|&p| {
            let row = (ds.label_of(p as usize)? - first.label) as usize;
            let found = match mapped.get(&p) {
                Some(&q) => Ok(q),
                None if persisted.get(row) == Some(&true) => Err(Lost::View),
                None => Err(Lost::Point),
            };
            Ok((p, found))
        })
        .collect()
}

fn mean_abs_diff(a: &[u8; PATCH_BYTES], b: &[u8; PATCH_BYTES]) -> f64 {
    let sum: u64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| u64::from(x.abs_diff(*y)))
        .sum();
    sum as f64 / PATCH_BYTES as f64
}

/// A's verification pairs in B.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PairsDiff {
    /// Pairs in A's table.
    pub total: u64,
    /// Both patches have a counterpart in B (same point, same image), and the pair is still a
    /// match or still a non-match there.
    pub valid: u64,
    /// Both have counterparts, but matching changed (never, when points match one to one).
    pub changed_match: u64,
    /// A patch's subject is gone from B, failed there, or could not be compared.
    pub lost_subject: u64,
    /// A patch's point did not persist.
    pub lost_point: u64,
    /// A patch's point persisted but is not seen in that image in B.
    pub lost_view: u64,
}

/// Where each of A's patches of pairs went.
pub(super) fn pairs(
    a: &Dataset,
    b: &Dataset,
    t: &Tables<'_>,
    subjects: &SubjectsDiff,
    details: &[Detail],
) -> Result<PairsDiff> {
    // Identical subjects: the same rows at (perhaps) another offset.
    let mut shift: Vec<(u32, u32, i64)> = Vec::new();
    for id in &subjects.identical {
        if let (Some(va), Some(vb)) = (a.subject(id), b.subject(id)) {
            if let (Some(ra), Some(rb)) = (va.ranges().first(), vb.ranges().first()) {
                shift.push((ra.start, ra.end, i64::from(rb.start) - i64::from(ra.start)));
            }
        }
    }
    shift.sort_unstable();
    let mut found: BTreeMap<u32, std::result::Result<u32, Lost>> = BTreeMap::new();
    for d in details {
        if let Some(c) = &d.compared {
            found.extend(c.pairs.iter().copied());
        }
    }
    let locate = |p: u32| -> Option<std::result::Result<u32, Lost>> {
        let at = shift.partition_point(|s| s.0 <= p);
        if let Some(&(start, end, delta)) = at.checked_sub(1).map(|k| &shift[k]) {
            if p >= start && p < end {
                // In range by construction: the same subject's rows in B.
                return Some(Ok((i64::from(p) + delta) as u32));
            }
        }
        found.get(&p).copied()
    };
    let mut out = PairsDiff {
        total: t.pairs_a.len() as u64,
        ..PairsDiff::default()
    };
    for pair in &t.pairs_a {
        match (locate(pair.patch_a), locate(pair.patch_b)) {
            (Some(Ok(x)), Some(Ok(y))) => {
                let same = b.label_of(x as usize)? == b.label_of(y as usize)?;
                if same == pair.is_match {
                    out.valid += 1;
                } else {
                    out.changed_match += 1;
                }
            }
            (None, _) | (_, None) => out.lost_subject += 1,
            (Some(Err(Lost::Point)), _) | (_, Some(Err(Lost::Point))) => out.lost_point += 1,
            _ => out.lost_view += 1,
        }
    }
    Ok(out)
}
