//! Geometric hard negatives: other 3D points of the same subject near a label on the face.
//! Neighbouring pores look alike, so these are the hardest real negatives.

use std::collections::{BTreeMap, HashMap};

use rayon::prelude::*;

use super::kdtree::{Hit, KdTree};
use crate::error::{Error, Result};
use crate::format::PointRow;
use crate::load::Dataset;
use crate::rng::SplitMix64;

/// One k-d tree per subject over the points table (`PointRow::xyz`), queried by label.
///
/// Distances are Euclidean in world units: `d² = dx² + dy² + dz²` summed in that order in f64;
/// "within `radius`" means `d² ≤ radius²`. Results are ordered nearest first, ties by smaller
/// label, and equal exactly what a brute-force scan with the same formula returns.
#[derive(Clone, Debug)]
pub struct GeometricNegatives {
    subjects: Vec<String>,
    trees: Vec<KdTree>,
    /// label → (subject index, position).
    points: HashMap<u32, (u32, [f64; 3])>,
}

impl GeometricNegatives {
    /// Builds the trees. Labels must be unique and positions finite.
    pub fn new(points: &[PointRow]) -> Result<Self> {
        let mut by_subject: BTreeMap<&str, Vec<([f64; 3], u32)>> = BTreeMap::new();
        let mut index = HashMap::with_capacity(points.len());
        for (row, p) in points.iter().enumerate() {
            if !p.xyz.iter().all(|v| v.is_finite()) {
                return Err(Error::input(
                    format!("points row {row} (label {}) xyz", p.label),
                    format!("{:?}", p.xyz),
                    "must be finite",
                ));
            }
            if index.insert(p.label, (0u32, p.xyz)).is_some() {
                return Err(Error::input(
                    format!("points row {row} label"),
                    p.label,
                    "labels must be unique",
                ));
            }
            by_subject
                .entry(p.subject.as_str())
                .or_default()
                .push((p.xyz, p.label));
        }
        let subjects: Vec<String> = by_subject.keys().map(|s| s.to_string()).collect();
        for (s, items) in by_subject.values().enumerate() {
            for &(_, label) in items {
                if let Some(entry) = index.get_mut(&label) {
                    entry.0 = s as u32;
                }
            }
        }
        let trees = by_subject
            .into_values()
            .collect::<Vec<_>>()
            .into_par_iter()
            .map(KdTree::build)
            .collect();
        Ok(GeometricNegatives {
            subjects,
            trees,
            points: index,
        })
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// True when built from no points.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The subject of `label`, if it is in the table.
    pub fn subject_of(&self, label: u32) -> Option<&str> {
        self.points
            .get(&label)
            .map(|&(s, _)| self.subjects[s as usize].as_str())
    }

    /// True when `label` is in the table.
    pub fn contains(&self, label: u32) -> bool {
        self.points.contains_key(&label)
    }

    fn locate(&self, label: u32) -> Result<(&KdTree, [f64; 3])> {
        let &(s, xyz) = self
            .points
            .get(&label)
            .ok_or_else(|| Error::input("label", label, "is not in the points table"))?;
        Ok((&self.trees[s as usize], xyz))
    }

    /// Labels of the same subject within `radius` (world units) of `label`'s point, excluding
    /// itself, nearest first (ties: smaller label first).
    pub fn within(&self, label: u32, radius: f64) -> Result<Vec<u32>> {
        Ok(self
            .within_d2(label, radius)?
            .into_iter()
            .map(|h| h.id)
            .collect())
    }

    /// Like [`within`](Self::within), with each label's distance.
    pub fn within_distances(&self, label: u32, radius: f64) -> Result<Vec<(u32, f64)>> {
        Ok(self
            .within_d2(label, radius)?
            .into_iter()
            .map(|h| (h.id, h.d2.sqrt()))
            .collect())
    }

    fn within_d2(&self, label: u32, radius: f64) -> Result<Vec<Hit>> {
        if !(radius.is_finite() && radius >= 0.0) {
            return Err(Error::input(
                "radius",
                radius,
                "must be finite and non-negative",
            ));
        }
        let (tree, q) = self.locate(label)?;
        let mut out = Vec::new();
        tree.within(&q, radius * radius, label, &mut out);
        out.sort_unstable();
        Ok(out)
    }

    /// The `k` labels of the same subject nearest to `label` (fewer if the subject has fewer
    /// other points), excluding itself, nearest first (ties: smaller label first).
    pub fn nearest(&self, label: u32, k: usize) -> Result<Vec<u32>> {
        let (tree, q) = self.locate(label)?;
        Ok(tree
            .nearest(&q, k, label)
            .into_iter()
            .map(|h| h.id)
            .collect())
    }

    /// A hard negative patch for `label`: a uniformly random label among [`within`](Self::within)
    /// `(label, radius)`, then a uniformly random patch of it (`rng.below` twice). `None` when no
    /// other point of the subject lies within `radius`.
    pub fn negative_patch(
        &self,
        ds: &Dataset,
        label: u32,
        radius: f64,
        rng: &mut SplitMix64,
    ) -> Result<Option<u32>> {
        let near = self.within(label, radius)?;
        if near.is_empty() {
            return Ok(None);
        }
        let other = near[rng.below(near.len() as u64) as usize];
        let patches = ds.patches_of(other)?;
        if patches.is_empty() {
            return Ok(None);
        }
        Ok(Some(patches.start + rng.below(patches.len() as u64) as u32))
    }

    /// [`negative_patch`](Self::negative_patch) for the label of dataset patch `patch`.
    pub fn negative_for_patch(
        &self,
        ds: &Dataset,
        patch: u32,
        radius: f64,
        rng: &mut SplitMix64,
    ) -> Result<Option<u32>> {
        let label = ds.label_of(patch as usize)?;
        self.negative_patch(ds, label, radius, rng)
    }
}
