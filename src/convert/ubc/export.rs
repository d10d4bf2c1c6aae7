//! Export: a version's patches, labels, centres and pairs as a UBC PhotoTour directory, written
//! into a hidden sibling temp directory (`.<name>.tmp-<pid>`) and renamed into place, so a
//! partial export never looks complete. What a killed export left beside the output (its temp
//! directory, or the previous export moved aside as `.<name>.old-<pid>`) is removed by the next
//! export of that directory, once that process is gone.

use std::fmt::Write as _;
use std::fs;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::bmp::{encode_sheet, CELLS};
use super::m50::{self, select};
use super::{ExportOptions, ExportReport, M50File, PairOrigin, DEFAULT_PAIRS, M50_SEED};
use crate::error::{Error, Result};
use crate::format::{PairRow, PATCH_BYTES};
use crate::load::Dataset;
use crate::progress::Progress;
use crate::store::{fsutil, process_is_gone};
use crate::writer::pairs::{random_pairs, PairUniverse};

/// The largest m50 file export writes (its patch ids are u32 like the format's).
pub const MAX_M50_PAIRS: u64 = u32::MAX as u64;

/// Removes the temp directory unless disarmed (also when a panic unwinds through the export).
struct TempDir {
    path: PathBuf,
    armed: bool,
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if self.armed {
            let _ = fs::remove_dir_all(&self.path);
        }
    }
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = fsutil::create_new(path)?;
    f.write_all(bytes).map_err(|e| Error::io(path, e))?;
    fsutil::sync_file(&f, path)
}

/// The output's parent, base name and torchvision cache path; checks the target is usable.
fn check_target(out: &Path, options: &ExportOptions) -> Result<(PathBuf, String, PathBuf)> {
    let base = out
        .file_name()
        .and_then(|b| b.to_str())
        .filter(|b| !b.is_empty() && *b != "..")
        .ok_or_else(|| {
            Error::input(
                "output directory",
                out.display(),
                "must end in a UTF-8 directory name (torchvision's `name`)",
            )
        })?
        .to_string();
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let cache = parent.join(format!("{base}.pt"));
    if cache.exists() && !options.remove_stale_cache {
        return Err(Error::input(
            "output directory",
            out.display(),
            format!(
                "{} exists: torchvision's PhotoTour would load that stale cache instead of this export; delete it or pass --remove-stale-cache",
                cache.display()
            ),
        ));
    }
    if out.exists() {
        if !out.is_dir() {
            return Err(Error::input(
                "output directory",
                out.display(),
                "exists and is not a directory",
            ));
        }
        let non_empty = fs::read_dir(out)
            .map_err(|e| Error::io(out, e))?
            .next()
            .is_some();
        if non_empty && !options.force {
            return Err(Error::input(
                "output directory",
                out.display(),
                "exists and is not empty (pass --force to replace it)",
            ));
        }
    }
    Ok((parent, base, cache))
}

/// Exports the patches of `options.split` (all by default) of `ds` into directory `out` in the
/// UBC PhotoTour layout (module docs); returns what was written.
pub fn export_ubc(
    ds: &Dataset,
    out: &Path,
    options: &ExportOptions,
    progress: &dyn Progress,
) -> Result<ExportReport> {
    let view = match options.split {
        Some(s) => ds.split(s),
        None => ds.all(),
    };
    let split_name = options.split.map_or("all", |s| s.as_str());
    if view.is_empty() {
        return Err(Error::input(
            "split",
            split_name,
            "has no patches to export",
        ));
    }
    let sizes = requested_sizes(ds, options)?;
    let (parent, base, cache) = check_target(out, options)?;
    let globals: Vec<u32> = view.indices().collect();
    let n = globals.len();

    // Dense point ids in export order (labels are non-decreasing in dataset order).
    let mut point_ids = Vec::with_capacity(n);
    let mut label_first = Vec::new(); // (first local index, count) per point id
    let mut previous = None;
    for (j, &g) in globals.iter().enumerate() {
        let label = ds.label_of(g as usize)?;
        if previous != Some(label) {
            previous = Some(label);
            label_first.push((j as u32, 0u32));
        }
        // Invariant: pushed above for the first patch.
        label_first.last_mut().expect("one label per patch").1 += 1;
        point_ids.push((label_first.len() - 1) as u32);
    }

    fs::create_dir_all(&parent).map_err(|e| Error::io(&parent, e))?;
    remove_dead_leftovers(&parent, &base)?;
    let tmp = TempDir {
        path: parent.join(format!(".{base}.tmp-{}", std::process::id())),
        armed: true,
    };
    if tmp.path.exists() {
        fs::remove_dir_all(&tmp.path).map_err(|e| Error::io(&tmp.path, e))?;
    }
    fs::create_dir(&tmp.path).map_err(|e| Error::io(&tmp.path, e))?;

    let sheets = n.div_ceil(CELLS);
    let width = (sheets - 1).to_string().len().max(4);
    progress.stage("export ubc patches", n as u64);
    (0..sheets)
        .into_par_iter()
        .try_for_each(|s| -> Result<()> {
            let cells = &globals[s * CELLS..((s + 1) * CELLS).min(n)];
            let mut pixels = Vec::with_capacity(cells.len() * PATCH_BYTES);
            for &g in cells {
                pixels.extend_from_slice(ds.patch(g as usize)?);
            }
            let path = tmp.path.join(format!("patches{s:0width$}.bmp"));
            write_synced(&path, &encode_sheet(&pixels)?)?;
            progress.advance(cells.len() as u64);
            Ok(())
        })?;

    let mut info = String::with_capacity(n * 8);
    let mut interest = String::with_capacity(n * 24);
    for (&g, &id) in globals.iter().zip(&point_ids) {
        let m = ds.meta(g as usize)?;
        // Writing to a String cannot fail.
        let _ = writeln!(info, "{id} 0");
        let _ = writeln!(interest, "{} {} {} 0 1", m.image_id, m.x, m.y);
    }
    write_synced(&tmp.path.join("info.txt"), info.as_bytes())?;
    write_synced(&tmp.path.join("interest.txt"), interest.as_bytes())?;

    let files = m50_files(ds, &globals, &point_ids, &label_first, &sizes)?;
    let mut m50 = Vec::with_capacity(files.len());
    for (file, pairs, origin) in files {
        write_synced(
            &tmp.path.join(&file),
            m50::text(&pairs, &point_ids).as_bytes(),
        )?;
        m50.push(M50File {
            file,
            pairs: pairs.len(),
            origin,
        });
    }
    fsutil::sync_dir(&tmp.path)?;

    let removed_cache = if cache.exists() {
        fsutil::remove_file(&cache).map_err(|e| Error::io(&cache, e))?;
        Some(cache)
    } else {
        None
    };
    publish(&tmp.path, out, &parent, &base)?;
    let mut tmp = tmp;
    tmp.armed = false;
    fsutil::sync_dir(&parent)?;
    Ok(ExportReport {
        dir: out.to_path_buf(),
        patches: n,
        points: label_first.len(),
        sheets,
        m50,
        removed_cache,
    })
}

/// Removes `.<base>.tmp-<pid>` and `.<base>.old-<pid>` in `parent` whose process no longer runs
/// (a killed export's leftovers). Where liveness cannot be told (no `/proc`), nothing is removed:
/// a live export's directory is never touched.
fn remove_dead_leftovers(parent: &Path, base: &str) -> Result<()> {
    let entries = fs::read_dir(parent).map_err(|e| Error::io(parent, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(parent, e))?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        let pid = [".tmp-", ".old-"].iter().find_map(|kind| {
            name.strip_prefix('.')?
                .strip_prefix(base)?
                .strip_prefix(kind)?
                .parse::<u32>()
                .ok()
        });
        if let Some(pid) = pid {
            if process_is_gone(pid) {
                let path = entry.path();
                fsutil::remove_dir_all(&path).map_err(|e| Error::io(&path, e))?;
            }
        }
    }
    Ok(())
}

/// Renames `tmp` to `out`. A non-empty `out` (only with `force`) is first moved aside and
/// deleted afterwards, so `out` is never a mix of old and new files.
fn publish(tmp: &Path, out: &Path, parent: &Path, base: &str) -> Result<()> {
    let empty_dir = out.is_dir()
        && fs::read_dir(out)
            .map_err(|e| Error::io(out, e))?
            .next()
            .is_none();
    if !out.exists() || empty_dir {
        return fsutil::rename(tmp, out);
    }
    let old = parent.join(format!(".{base}.old-{}", std::process::id()));
    if old.exists() {
        fsutil::remove_dir_all(&old).map_err(|e| Error::io(&old, e))?;
    }
    fsutil::rename(out, &old)?;
    if let Err(e) = fsutil::rename(tmp, out) {
        let _ = fs::rename(&old, out);
        return Err(e);
    }
    fsutil::remove_dir_all(&old).map_err(|e| Error::io(&old, e))
}

/// The m50 sizes to write, ascending and unique (module docs, rule 1).
fn requested_sizes(ds: &Dataset, options: &ExportOptions) -> Result<Vec<usize>> {
    let (recorded_sizes, _) = m50::recorded(&ds.manifest().provenance);
    if let Some(recorded) = &recorded_sizes {
        // An import records the sizes of the m50 files whose pairs its table holds, so no
        // recorded size exceeds the table: a larger one is forged, and would size a draw.
        let rows = ds.manifest().tables.pairs.rows;
        if let Some(&bad) = recorded.iter().find(|&&s| s as u64 > rows) {
            return Err(Error::LimitExceeded {
                what: "provenance.builder.options.m50_sizes entry (an imported version records the sizes of the m50 files its pairs table holds)".into(),
                value: bad as u64,
                limit: rows,
            });
        }
    }
    let mut sizes = options
        .pair_sizes
        .clone()
        .or(recorded_sizes)
        .unwrap_or_else(|| vec![DEFAULT_PAIRS]);
    sizes.sort_unstable();
    sizes.dedup();
    if let Some(&bad) = sizes.iter().find(|&&s| s as u64 > MAX_M50_PAIRS) {
        return Err(Error::LimitExceeded {
            what: "m50 size".into(),
            value: bad as u64,
            limit: MAX_M50_PAIRS,
        });
    }
    if let Some(&bad) = sizes.iter().find(|&&s| s < 2) {
        return Err(Error::input(
            "m50 size",
            bad,
            "must be at least 2 (one matching and one non-matching pair)",
        ));
    }
    Ok(sizes)
}

/// The m50 files to write: (file name, pairs in local indices, origin), in size order.
fn m50_files(
    ds: &Dataset,
    globals: &[u32],
    point_ids: &[u32],
    label_first: &[(u32, u32)],
    sizes: &[usize],
) -> Result<Vec<(String, Vec<PairRow>, PairOrigin)>> {
    let (_, segments) = m50::recorded(&ds.manifest().provenance);
    // Table pairs with both patches exported, in local indices (globals is sorted ascending).
    let local = |g: u32| globals.binary_search(&g).ok().map(|j| j as u32);
    let table = ds.pairs()?;
    let mut candidates = Vec::new();
    let mut local_of_row = Vec::with_capacity(table.len());
    for (i, p) in table.iter().enumerate() {
        let row = match (local(p.patch_a), local(p.patch_b)) {
            (Some(a), Some(b)) => {
                let same = point_ids[a as usize] == point_ids[b as usize];
                if same != p.is_match {
                    return Err(Error::input(
                        format!("pairs[{i}].is_match"),
                        p.is_match,
                        format!(
                            "patches {} and {} {} the same label",
                            p.patch_a,
                            p.patch_b,
                            if same { "have" } else { "do not have" }
                        ),
                    ));
                }
                let row = PairRow {
                    patch_a: a,
                    patch_b: b,
                    is_match: p.is_match,
                };
                candidates.push(row);
                Some(row)
            }
            _ => None,
        };
        local_of_row.push(row);
    }
    let mut out = Vec::new();
    let mut rest = Vec::new();
    for &n in sizes {
        let segment = match segments.iter().find(|s| s.size == n) {
            None => None,
            Some(s) => {
                let file = m50::segment_file_name(&s.file, s.size).ok_or_else(|| {
                    Error::input(
                        "provenance.builder.options.m50_segments[].file",
                        format!("{:?}", s.file),
                        format!("must be an m50 file name m50_<n>_<a>_<b>.txt with n = the segment's size {} (export rebuilds the name from those numbers and never writes a path taken from a manifest)", s.size),
                    )
                })?;
                let rows = local_of_row.get(s.start..s.end);
                let pairs: Option<Vec<PairRow>> = rows.and_then(|r| r.iter().copied().collect());
                pairs.map(|p| (file, p))
            }
        };
        match segment {
            Some((file, pairs)) => out.push((n, file, pairs, PairOrigin::Recorded)),
            None => rest.push(n),
        }
    }
    if let Some(&largest) = rest.last() {
        let (seq, origin) = if select(&candidates, largest).is_some() {
            (candidates, PairOrigin::Table)
        } else {
            let image_ids = globals
                .iter()
                .map(|&g| Ok(ds.meta(g as usize)?.image_id))
                .collect::<Result<Vec<u32>>>()?;
            let image_of = |j: u32| image_ids.get(j as usize).copied().unwrap_or(u32::MAX);
            let universe = PairUniverse {
                labels: label_first,
                image_of: &image_of,
            };
            (
                random_pairs(&universe, largest, M50_SEED),
                PairOrigin::Sampled,
            )
        };
        for &n in &rest {
            let pairs = select(&seq, n).ok_or_else(|| {
                Error::input(
                    "m50 size",
                    n,
                    "cannot draw that many pairs: the exported patches need at least two points, one of them with two patches",
                )
            })?;
            out.push((n, m50::file_name(n), pairs, origin));
        }
    }
    out.sort_by(|a, b| (a.0, &a.1).cmp(&(b.0, &b.1)));
    Ok(out.into_iter().map(|(_, f, p, o)| (f, p, o)).collect())
}
