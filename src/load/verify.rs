//! [`verify_store`]: everything [`Store::verify`] checks (every object re-hashed, refs, manifests)
//! plus the rules only a reader of the tables and shards can check (SPEC.md §3.3, §4, §5.4):
//! table row counts and schemas, the points table's `n_views` against every shard's rows and
//! labels, the subjects table against the manifest's `stats`, the pairs tables' indices and
//! `is_match`, and the per-row rules of §5.4: a shard row's `point_id` and subject are its
//! label's, its centre lies inside its image, `anchor_dist_px` is within the anchor threshold,
//! no pair joins a patch to itself, quaternions and normals are unit (or zero normals).

use std::collections::HashMap;

use super::{Dataset, OpenOptions};
use crate::error::{Error, Result};
use crate::format::shard::{decode_shard, shard_size, ShardColumns, ShardPlace};
use crate::format::{CameraRow, ObjectKind, PointRow};
use crate::progress::Progress;
use crate::store::{Encoding, Problem, Store, VerifyReport};

/// `| |q| - 1 |` allowed for a camera quaternion (f64, normalized by COLMAP).
pub const QUATERNION_TOLERANCE: f64 = 1e-6;
/// `| |n| - 1 |` allowed for a point normal (f32), unless it is all zeros (unknown).
pub const NORMAL_TOLERANCE: f32 = 1e-3;

/// Verifies a store completely; problems are collected, never returned as errors, so one report
/// names them all. Never modifies the store.
pub fn verify_store(store: &Store, progress: &dyn Progress) -> Result<VerifyReport> {
    let mut report = store.verify(progress)?;
    let versions = store.readable_versions()?;
    progress.stage("verify versions", versions.len() as u64);
    for id in versions {
        if let Err(e) = check_version(store, &id.to_hex()) {
            report.problems.push(Problem {
                object: id.to_hex(),
                kind: "version".into(),
                problem: e.to_string(),
            });
        }
        progress.advance(1);
    }
    Ok(report)
}

/// Opens a version (tables and their cross-checks), decodes every shard and pairs table, and
/// checks the per-row rules.
fn check_version(store: &Store, id: &str) -> Result<()> {
    // Objects were hashed by Store::verify; this pass checks structure and agreement.
    let ds = Dataset::open_with(store, id, OpenOptions::default())?;
    let points = ds.points()?;
    let cameras = ds.cameras()?;
    check_points_and_cameras(&ds, &points, &cameras)?;
    let images: HashMap<(&str, u32), &CameraRow> = cameras
        .iter()
        .map(|c| ((c.subject.as_str(), c.image_id), c))
        .collect();
    for s in 0..ds.num_shards() {
        let r = &ds.manifest().shards[s];
        // A zstd store's shard is decoded into memory here: verify never writes `cache/`.
        let decoded;
        let columns = if store.encoding() == Encoding::Raw {
            ds.shard(s)?
        } else {
            // Bounded by the size its rows give, so a forged raw_size cannot make the decoder
            // fill memory before decode_shard would refuse the size.
            let limit = shard_size(r.rows).unwrap_or(0);
            let bytes = store.get(&r.id, ObjectKind::Shard, Some(r.raw_size), limit)?;
            let place = ShardPlace::of(r, ds.manifest().label_layout());
            decoded = decode_shard(&r.id.to_hex(), bytes.into(), place)?;
            &decoded
        };
        check_shard_rows(&ds, s, columns, &points, &images)?;
    }
    let hard = ds.pairs_hard()?.unwrap_or_default();
    for (name, pairs) in [("pairs", &ds.pairs()?), ("pairs_hard", &hard)] {
        if let Some((row, p)) = pairs
            .iter()
            .enumerate()
            .find(|(_, p)| p.patch_a == p.patch_b)
        {
            let reason = format!("{name}[{row}] pairs patch {} with itself", p.patch_a);
            return Err(rule(&ds, reason));
        }
    }
    Ok(())
}

fn rule(ds: &Dataset, reason: String) -> Error {
    Error::InvalidManifest {
        id: ds.id().to_hex(),
        reason: format!("{reason} (SPEC.md §5.4)"),
    }
}

fn check_points_and_cameras(
    ds: &Dataset,
    points: &[PointRow],
    cameras: &[CameraRow],
) -> Result<()> {
    let threshold = ds.manifest().provenance.anchor_threshold_px;
    for p in points {
        if f64::from(p.anchor_dist_px) > threshold
            || !p.anchor_dist_px.is_finite()
            || p.anchor_dist_px < 0.0
        {
            return Err(rule(ds, format!("points label {}: anchor_dist_px {} outside [0, anchor_threshold_px = {threshold}]", p.label, p.anchor_dist_px)));
        }
        let n = p.normal.iter().map(|v| v * v).sum::<f32>().sqrt();
        if p.normal != [0.0; 3] && (n - 1.0).abs() > NORMAL_TOLERANCE {
            return Err(rule(ds, format!("points label {}: normal {:?} has length {n}, not 1 (tolerance {NORMAL_TOLERANCE}) or all zeros", p.label, p.normal)));
        }
    }
    for c in cameras {
        let q = c.qvec.iter().map(|v| v * v).sum::<f64>().sqrt();
        if (q - 1.0).abs() > QUATERNION_TOLERANCE {
            return Err(rule(ds, format!("cameras {} image {}: quaternion {:?} has length {q}, not 1 (tolerance {QUATERNION_TOLERANCE})", c.subject, c.image_id, c.qvec)));
        }
    }
    Ok(())
}

/// Every row of shard `s`: its label's point id and subject, a camera for its image when the
/// subject has cameras, and a centre inside that image.
fn check_shard_rows(
    ds: &Dataset,
    s: usize,
    columns: &ShardColumns,
    points: &[PointRow],
    images: &HashMap<(&str, u32), &CameraRow>,
) -> Result<()> {
    let r = &ds.manifest().shards[s];
    let has_cameras = images.keys().any(|(subject, _)| *subject == r.subject);
    for row in 0..columns.len() {
        let m = columns.meta_of(row);
        let bad = |what: String| rule(ds, format!("shard {} row {row}: {what}", r.id.short()));
        // Invariant: decode_shard and Dataset::open checked the label lies in the points table.
        let Some(p) = points.get(m.label as usize) else {
            return Err(bad(format!("label {} has no points row", m.label)));
        };
        if p.point_id != m.point_id || p.subject != r.subject {
            return Err(bad(format!(
                "point_id {} of subject {} but label {} is point {} of {}",
                m.point_id, r.subject, m.label, p.point_id, p.subject
            )));
        }
        if !has_cameras {
            continue;
        }
        let Some(camera) = images.get(&(r.subject.as_str(), m.image_id)) else {
            return Err(bad(format!(
                "image_id {} is not among subject {}'s cameras",
                m.image_id, r.subject
            )));
        };
        let inside = (0.0..=camera.width as f32).contains(&m.x)
            && (0.0..=camera.height as f32).contains(&m.y);
        if !inside {
            return Err(bad(format!(
                "centre ({}, {}) outside image {} ({}x{})",
                m.x, m.y, m.image_id, camera.width, camera.height
            )));
        }
    }
    Ok(())
}
