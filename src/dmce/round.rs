//! One DMCE round up to the choice of the next generator (Algorithm 1, lines 13–21): every
//! candidate descriptor's features and matches per subject ([`extract_and_match`]), COLMAP
//! mapping by a helper program (`tools/dmce_map.py`, pycolmap), the reconstruction metrics
//! table, and the selection rule. [`prepare_next_build`] then turns the winner's
//! reconstructions into the subject list the builder reads.
//!
//! Work directory layout (names are indices, never data: subject ids and candidate names come
//! from files and the command line):
//!
//! ```text
//! WORK/c{i}/s{j}/database.db     candidate i, subject j: features and matches
//! WORK/c{i}/s{j}/sparse/N/       the mapper's models
//! WORK/next/s{j}/                the winner's subject j as a builder workspace:
//!                                images/ (hard links), sparse/0 (its largest model),
//!                                fused.ply + fused.ply.vis (sparse points and their tracks)
//! WORK/next/subjects.toml        ids, splits and frontal images of the input list
//! ```

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use serde::Serialize;

use super::features::{extract_and_match, image_dir, FeatureOptions};
use super::select::{select, Candidate, Selection};
use super::sparse_cloud::{write_sparse_as_fused, SparseCloud};
use super::table::{mean_row, MetricsRow, MetricsTable, SubjectRow};
use crate::build::subjects::SubjectSpec;
use crate::colmap::metrics::{model_dirs, recon_metrics, MetricsInputs};
use crate::colmap::write::write_binary;
use crate::colmap::{read_database_stats, read_model};
use crate::describe::Descriptor;
use crate::error::{Error, Result};
use crate::progress::Progress;

/// Largest mapper report read (one JSON line).
const MAX_MAPPER_OUTPUT: usize = 1 << 20;

/// A candidate of a round.
pub struct RoundCandidate<'a> {
    /// Its name in the table and the selection (e.g. the model file's stem).
    pub name: String,
    /// The descriptor.
    pub descriptor: &'a dyn Descriptor,
}

/// Options of [`evaluate_candidates`].
#[derive(Clone, Debug)]
pub struct RoundOptions {
    /// Work directory (created; earlier databases in it are replaced).
    pub work: PathBuf,
    /// The mapper: program and leading arguments; `--db DB --images DIR --out SPARSE` follow.
    pub mapper: Vec<String>,
    /// Features and matching (`overwrite` is forced on inside the work directory).
    pub features: FeatureOptions,
    /// The selection tolerance τ (the paper's 0.05).
    pub tolerance: f64,
}

/// Wall-clock seconds of one candidate's stages, summed over subjects.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct CandidateSeconds {
    /// `extract_and_match`.
    pub features: f64,
    /// The mapper (verification and mapping).
    pub mapping: f64,
    /// Reading the models and databases back.
    pub metrics: f64,
}

/// One candidate's outcome.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CandidateReport {
    /// Its name.
    pub name: String,
    /// Its metrics per subject and the "All Subjects" mean.
    pub table: MetricsTable,
    /// Time per stage.
    pub seconds: CandidateSeconds,
}

/// What [`evaluate_candidates`] found.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RoundReport {
    /// Per candidate, in the order given.
    pub candidates: Vec<CandidateReport>,
    /// The selection over the "All Subjects" rows.
    pub selection: Selection,
    /// Index of the winner in `candidates`.
    pub winner: usize,
}

fn candidate_dir(work: &Path, candidate: usize, subject: usize) -> PathBuf {
    work.join(format!("c{candidate}"))
        .join(format!("s{subject}"))
}

/// Runs features, mapping and metrics for every candidate over `subjects`, then the selection
/// rule over their "All Subjects" rows (dense points stand in only when every candidate has
/// them; the mapper makes none, so sparse points are the point cloud).
pub fn evaluate_candidates(
    subjects: &[SubjectSpec],
    candidates: &[RoundCandidate<'_>],
    options: &RoundOptions,
    progress: &dyn Progress,
) -> Result<RoundReport> {
    if candidates.is_empty() || subjects.is_empty() {
        return Err(Error::input(
            "dmce round",
            format_args!(
                "{} candidates, {} subjects",
                candidates.len(),
                subjects.len()
            ),
            "needs at least one candidate and one subject",
        ));
    }
    let features = FeatureOptions {
        overwrite: true,
        ..options.features.clone()
    };
    let mut reports = Vec::with_capacity(candidates.len());
    for (i, c) in candidates.iter().enumerate() {
        let mut seconds = CandidateSeconds::default();
        let mut measured = Vec::with_capacity(subjects.len());
        for (j, spec) in subjects.iter().enumerate() {
            let dir = candidate_dir(&options.work, i, j);
            std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
            let db = dir.join("database.db");
            let t = Instant::now();
            extract_and_match(&spec.workspace, c.descriptor, &db, &features, progress)?;
            seconds.features += t.elapsed().as_secs_f64();
            let t = Instant::now();
            let sparse = dir.join("sparse");
            // A model left by an earlier run must not be measured as this one's.
            if sparse.exists() {
                std::fs::remove_dir_all(&sparse).map_err(|e| Error::io(&sparse, e))?;
            }
            run_mapper(&options.mapper, &db, &image_dir(&spec.workspace), &sparse)?;
            seconds.mapping += t.elapsed().as_secs_f64();
            measured.push(SubjectSpec {
                workspace: dir,
                ..spec.clone()
            });
        }
        let t = Instant::now();
        let table = candidate_table(&measured)?;
        seconds.metrics = t.elapsed().as_secs_f64();
        reports.push(CandidateReport {
            name: c.name.clone(),
            table,
            seconds,
        });
    }
    let ranked: Vec<Candidate> = reports
        .iter()
        .map(|r| {
            let all = &r.table.all;
            Candidate::new(
                &r.name,
                all.dense_points,
                all.sparse_points,
                all.mean_reprojection_error,
            )
        })
        .collect();
    let selection = select(&ranked, options.tolerance)?;
    // select returns one of the names given, and names are compared in order.
    let winner = reports
        .iter()
        .position(|r| r.name == selection.winner)
        .expect("the winner is a candidate");
    Ok(RoundReport {
        candidates: reports,
        selection,
        winner,
    })
}

/// The metrics table of one candidate's work directories. A subject the mapper made no model
/// of counts as reconstructed with nothing (0 images, 0 points): the candidate ranks last on
/// points instead of stopping the round.
fn candidate_table(measured: &[SubjectSpec]) -> Result<MetricsTable> {
    let rows = measured
        .iter()
        .map(|s| {
            let metrics = if model_dirs(&s.workspace).is_empty() {
                let db = read_database_stats(&s.workspace.join("database.db"))?;
                MetricsRow {
                    registered_images: 0.0,
                    sparse_points: 0.0,
                    observations: Some(0.0),
                    mean_track_length: 0.0,
                    observations_per_image: Some(0.0),
                    mean_reprojection_error: 0.0,
                    dense_points: None,
                    inlier_pairs: Some(db.inlier_pairs as f64),
                    inlier_matches: Some(db.inlier_matches as f64),
                }
            } else {
                MetricsRow::from(&recon_metrics(&s.workspace, &MetricsInputs::default())?)
            };
            Ok(SubjectRow {
                subject: s.id.clone(),
                metrics,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    // evaluate_candidates refuses an empty subject list.
    let all = mean_row(rows.iter().map(|r| &r.metrics)).expect("at least one subject");
    Ok(MetricsTable {
        subjects: rows,
        all,
    })
}

/// Runs the mapper on one database; a failure names the command and ends with its stderr.
fn run_mapper(mapper: &[String], db: &Path, images: &Path, out: &Path) -> Result<()> {
    let Some((program, lead)) = mapper.split_first() else {
        return Err(Error::input("mapper", "(empty)", "needs a program"));
    };
    let mut cmd = Command::new(program);
    cmd.args(lead)
        .arg("--db")
        .arg(db)
        .arg("--images")
        .arg(images)
        .arg("--out")
        .arg(out);
    let shown = format!("{cmd:?}");
    let output = cmd.output().map_err(|e| Error::Subprocess {
        program: shown.clone(),
        reason: format!("could not start: {e}"),
    })?;
    if !output.status.success() || output.stdout.len() > MAX_MAPPER_OUTPUT {
        let err = String::from_utf8_lossy(&output.stderr);
        // The last 2000 characters: where a Python traceback says what failed.
        let start = err.char_indices().rev().nth(1999).map_or(0, |(i, _)| i);
        let tail = &err[start..];
        return Err(Error::Subprocess {
            program: shown,
            reason: format!(
                "{} ({} bytes of output): {tail}",
                output.status,
                output.stdout.len()
            ),
        });
    }
    Ok(())
}

/// The builder's subject list for the winner of a round: per subject, a workspace
/// `WORK/next/s{j}` with hard links to the images (copies where links fail), the candidate's
/// largest model as `sparse/0`, and its sparse points as `fused.ply` + `fused.ply.vis`
/// ([`write_sparse_as_fused`], points with at least `min_views` views). Subjects whose
/// candidate made no model are returned too (the builder then fails them, with the reason).
pub fn prepare_next_build(
    subjects: &[SubjectSpec],
    work: &Path,
    winner: usize,
    min_views: usize,
) -> Result<(Vec<SubjectSpec>, SparseCloud)> {
    let mut total = SparseCloud {
        points: 0,
        skipped: 0,
    };
    let mut specs = Vec::with_capacity(subjects.len());
    for (j, spec) in subjects.iter().enumerate() {
        let from = candidate_dir(work, winner, j);
        let to = work.join("next").join(format!("s{j}"));
        if to.exists() {
            std::fs::remove_dir_all(&to).map_err(|e| Error::io(&to, e))?;
        }
        link_images(&image_dir(&spec.workspace), &to.join("images"))?;
        if !model_dirs(&from).is_empty() {
            // The model recon_metrics measured: the one with the most registered images.
            let model = recon_metrics(&from, &MetricsInputs::default())?.model;
            let rec = read_model(&model)?;
            let sparse = to.join("sparse").join("0");
            std::fs::create_dir_all(&sparse).map_err(|e| Error::io(&sparse, e))?;
            write_binary(&sparse, &rec)?;
            let cloud = write_sparse_as_fused(&rec, &to, min_views)?;
            total.points += cloud.points;
            total.skipped += cloud.skipped;
        }
        specs.push(SubjectSpec {
            workspace: to,
            keypoints: None,
            ..spec.clone()
        });
    }
    Ok((specs, total))
}

/// Hard-links (else copies) the regular files of `from` into a new directory `to`.
fn link_images(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to).map_err(|e| Error::io(to, e))?;
    let entries = std::fs::read_dir(from).map_err(|e| Error::io(from, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(from, e))?;
        if !entry.file_type().map_err(|e| Error::io(from, e))?.is_file() {
            continue;
        }
        let dst = to.join(entry.file_name());
        if std::fs::hard_link(entry.path(), &dst).is_err() {
            std::fs::copy(entry.path(), &dst).map_err(|e| Error::io(&dst, e))?;
        }
    }
    Ok(())
}
