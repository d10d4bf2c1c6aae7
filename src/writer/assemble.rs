//! Assembling a version from its subjects' parts: labels, tables, pairs and the manifest, from
//! metadata alone (no pixel is read here).

use std::collections::BTreeMap;

use crate::error::{Error, Result};
use crate::format::manifest::{
    created_now, LabelLayout, Manifest, ObjectRef, PairProvenance, ShardRef, Stats, TableRef,
    Tables, FORMAT, FORMAT_2_2, LOCAL_LABELS,
};
use crate::format::tables;
use crate::format::{
    ObjectKind, PairRow, PointRow, Split, SubjectRow, SubjectStatus, TableKind, VersionId,
};
use crate::store::Store;

use super::subject::SubjectPart;
use super::{pairs, CommitOptions, PairSource};

/// Commits a version of `parts` (any order; ids unique) whose shards were written with labels
/// in `layout`: assigns dataset labels in subject-id order, writes the tables and the manifest,
/// and returns the version id. Touches no ref. The result depends only on the set of parts and
/// `options`, never on their order.
pub fn assemble_version(
    store: &Store,
    parts: Vec<SubjectPart>,
    layout: LabelLayout,
    options: CommitOptions,
) -> Result<VersionId> {
    let mut by_id = BTreeMap::new();
    for part in parts {
        part.check()
            .map_err(|reason| Error::input(format!("subject {}", part.id), "part", reason))?;
        let id = part.id.clone();
        if by_id.insert(id.clone(), part).is_some() {
            return Err(Error::input("subject id", id, "added twice"));
        }
    }
    let parts: Vec<SubjectPart> = by_id.into_values().collect();
    let (shards, totals) = shard_refs(&parts)?;
    let (subject_rows, camera_rows, point_rows, stats) = tables_and_stats(&parts);
    let pairs = make_pairs(&options.pairs, &parts, totals.patches)?;
    let put_table = |kind: TableKind, rows: usize, bytes: Vec<u8>| -> Result<TableRef> {
        let ObjectRef { id, kind, raw_size } = store.put(ObjectKind::Table(kind), &bytes)?;
        Ok(TableRef {
            id,
            kind,
            raw_size,
            rows: rows as u64,
        })
    };
    let tables = Tables {
        subjects: put_table(
            TableKind::Subjects,
            subject_rows.len(),
            tables::encode_subjects(&subject_rows)?,
        )?,
        cameras: put_table(
            TableKind::Cameras,
            camera_rows.len(),
            tables::encode_cameras(&camera_rows)?,
        )?,
        points: put_table(
            TableKind::Points,
            point_rows.len(),
            tables::encode_points(&point_rows)?,
        )?,
        pairs: put_table(
            TableKind::Pairs,
            pairs.len(),
            tables::encode_pairs(TableKind::Pairs, &pairs)?,
        )?,
        pairs_hard: None,
    };
    let mut provenance = options.provenance;
    provenance.source.subjects = parts.iter().map(|p| p.id.clone()).collect();
    let (format, required_features) = match layout {
        LabelLayout::Dataset => (FORMAT, Vec::new()),
        LabelLayout::Local => (FORMAT_2_2, vec![LOCAL_LABELS.to_string()]),
    };
    let manifest = Manifest {
        format: format.to_string(),
        required_features,
        dataset: options.dataset,
        label: options.label,
        parents: options.parents,
        created: match options.created {
            Some(c) => c,
            None => created_now()?,
        },
        provenance,
        tables,
        shards,
        pair_source: match &options.pairs {
            PairSource::None => PairProvenance::None,
            PairSource::Random { count, seed } => PairProvenance::Random {
                count: *count as u64,
                seed: seed.to_string(),
            },
            PairSource::Explicit(_) => PairProvenance::Explicit,
        },
        stats,
    };
    manifest.validate("<new manifest>")?;
    store.put_manifest(&manifest)
}

/// Dataset-wide patch and label counts.
struct Totals {
    patches: u64,
}

/// The manifest's shard list: the parts' shards in subject order, labels made dataset-wide.
fn shard_refs(parts: &[SubjectPart]) -> Result<(Vec<ShardRef>, Totals)> {
    let mut shards = Vec::new();
    let mut label_base = 0u64;
    let mut patches = 0u64;
    for part in parts.iter().filter(|p| p.failure.is_none()) {
        for s in &part.shards {
            shards.push(ShardRef {
                id: s.id,
                kind: ObjectKind::Shard,
                raw_size: s.raw_size,
                subject: part.id.clone(),
                rows: s.rows,
                first_label: label_base + u64::from(s.labels.start),
                labels: u64::from(s.labels.end - s.labels.start),
            });
        }
        label_base += part.points.len() as u64;
        patches += part.n_patches();
        if label_base > u64::from(u32::MAX) || patches > u64::from(u32::MAX) {
            return Err(Error::input(
                "version size",
                format!("{patches} patches, {label_base} labels"),
                "format 2 indexes patches and labels with u32",
            ));
        }
    }
    Ok((shards, Totals { patches }))
}

fn tables_and_stats(
    parts: &[SubjectPart],
) -> (
    Vec<SubjectRow>,
    Vec<crate::format::CameraRow>,
    Vec<PointRow>,
    Stats,
) {
    let mut subjects = Vec::new();
    let mut cameras = Vec::new();
    let mut points = Vec::new();
    let mut stats = Stats::default();
    for s in parts {
        let n_patches = s.n_patches();
        subjects.push(SubjectRow {
            id: s.id.clone(),
            status: if s.failure.is_some() {
                SubjectStatus::Failed
            } else {
                SubjectStatus::Ok
            },
            reason: s.failure.clone(),
            split: s.split,
            n_images: s.cameras.len() as u32,
            n_points: s.points.len() as u32,
            n_patches,
        });
        if s.failure.is_some() {
            stats.subjects_failed += 1;
            continue;
        }
        stats.subjects_ok += 1;
        cameras.extend(s.cameras.iter().cloned());
        // shard_refs checked the labels fit in u32.
        points.extend(s.point_rows(points.len() as u32));
        stats.dense_points += s.points.len() as u64;
        stats.patches_total += n_patches;
        match s.split {
            Split::Train => stats.patches_train += n_patches,
            Split::Test => stats.patches_test += n_patches,
            Split::Holdout => stats.patches_holdout += n_patches,
        }
    }
    (subjects, cameras, points, stats)
}

fn make_pairs(source: &PairSource, parts: &[SubjectPart], total: u64) -> Result<Vec<PairRow>> {
    match source {
        PairSource::None => Ok(Vec::new()),
        PairSource::Explicit(pairs) => {
            for (i, p) in pairs.iter().enumerate() {
                if u64::from(p.patch_a.max(p.patch_b)) >= total {
                    return Err(Error::input(
                        format!("pairs[{i}]"),
                        format!("({}, {})", p.patch_a, p.patch_b),
                        format!("patch index must be below {total}"),
                    ));
                }
            }
            Ok(pairs.clone())
        }
        PairSource::Random { count, seed } => {
            // CSR of test labels in dataset order, and the image id of each test patch.
            let mut labels = Vec::new();
            let mut images = vec![u32::MAX; total as usize];
            let mut patch_base = 0u32;
            for part in parts.iter().filter(|p| p.failure.is_none()) {
                if part.split == Split::Test {
                    let mut start = patch_base;
                    for &views in &part.n_views {
                        labels.push((start, views));
                        start += views;
                    }
                    let at = patch_base as usize;
                    images[at..at + part.patch_images.len()].copy_from_slice(&part.patch_images);
                }
                patch_base += part.n_patches() as u32;
            }
            let image_of = |p: u32| images.get(p as usize).copied().unwrap_or(u32::MAX);
            let universe = pairs::PairUniverse {
                labels: &labels,
                image_of: &image_of,
            };
            Ok(pairs::random_pairs(&universe, *count, *seed))
        }
    }
}
