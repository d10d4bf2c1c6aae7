//! Import: a UBC PhotoTour directory (sheets, `info.txt`, `interest.txt`, every `m50_*.txt`) as a
//! one-subject version.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde_json::Value;

use super::bmp::{decode_sheet, CELLS, SHEET_SIZE};
use super::m50::{self, select, Segment};
use super::{ImportOptions, ImportReport, IMPORT_BUILDER};
use crate::error::{Error, Result};
use crate::format::check_subject_id;
use crate::format::manifest::{Builder, Generator, Provenance, Source};
use crate::format::{PairRow, PATCH_BYTES, PATCH_SIZE};
use crate::progress::Progress;
use crate::store::{RefExpect, Store};
use crate::writer::{
    CommitOptions, PairSource, PatchInput, PointInput, SubjectInput, VersionWriter,
};

/// Sheets decoded per parallel batch (bounds the memory held besides the final pixel buffer).
const BATCH: usize = 32;

fn read_text(path: &Path) -> Result<String> {
    let bytes = fs::read(path).map_err(|e| Error::io(path, e))?;
    String::from_utf8(bytes).map_err(|e| {
        let line = 1 + e.as_bytes()[..e.utf8_error().valid_up_to()]
            .iter()
            .filter(|&&b| b == b'\n')
            .count();
        Error::parse(path, format!("line {line}"), "not UTF-8 text")
    })
}

/// Every sheet holds at least its 1024 × 1024 pixel bytes (an uncompressed 8-bit BMP), checked
/// before the patches' buffer is allocated: a directory of empty sheet files and a long
/// `info.txt` must not size gigabytes.
fn check_sheet_sizes(sheets: &[PathBuf]) -> Result<()> {
    let least = (SHEET_SIZE * SHEET_SIZE) as u64;
    for path in sheets {
        let len = fs::metadata(path).map_err(|e| Error::io(path, e))?.len();
        if len < least {
            // Small enough to read: the sheet decoder says what is wrong with it, if it can.
            let bytes = fs::read(path).map_err(|e| Error::io(path, e))?;
            decode_sheet(path, &bytes)?;
            return Err(Error::parse(
                path,
                "file size",
                format!("{len} bytes: a UBC patch sheet is an uncompressed 1024×1024 8-bit BMP of at least {least} bytes"),
            ));
        }
    }
    Ok(())
}

/// The point id (first column) of every `info.txt` line.
fn read_info(path: &Path) -> Result<Vec<u64>> {
    read_text(path)?
        .lines()
        .enumerate()
        .map(|(k, line)| {
            let first = line.split_ascii_whitespace().next().unwrap_or("");
            first.parse::<u64>().map_err(|_| {
                Error::parse(
                    path,
                    format!("line {}", k + 1),
                    format!("{line:?}: expected `<3D point id> 0` with a non-negative integer id"),
                )
            })
        })
        .collect()
}

/// `(image id, x, y)` of every `interest.txt` line.
fn read_interest(path: &Path) -> Result<Vec<(u32, f32, f32)>> {
    read_text(path)?
        .lines()
        .enumerate()
        .map(|(k, line)| {
            // Only the three columns read (a line of many fields costs no more than a short one).
            let cols: Vec<&str> = line.split_ascii_whitespace().take(3).collect();
            let parsed = (cols.len() >= 3)
                .then(|| {
                    let image = cols[0].parse::<u32>().ok()?;
                    let x = cols[1].parse::<f32>().ok().filter(|v| v.is_finite())?;
                    let y = cols[2].parse::<f32>().ok().filter(|v| v.is_finite())?;
                    Some((image, x, y))
                })
                .flatten();
            parsed.ok_or_else(|| {
                Error::parse(
                    path,
                    format!("line {}", k + 1),
                    format!("{line:?}: expected `<image id> <x> <y> <orientation> <scale>` with an integer image id and finite x, y"),
                )
            })
        })
        .collect()
}

/// The m50 files of a directory: (size, file name), by size.
type M50Names = Vec<(usize, String)>;

/// The sheets (`*bmp`, sorted by name as torchvision does) and m50 files of `dir`.
fn list_dir(dir: &Path) -> Result<(Vec<PathBuf>, M50Names)> {
    let mut names = Vec::new();
    for entry in fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        if let Some(name) = entry.file_name().to_str() {
            names.push(name.to_string());
        }
    }
    names.sort();
    let sheets: Vec<&String> = names.iter().filter(|n| n.ends_with("bmp")).collect();
    if sheets.is_empty() {
        return Err(Error::parse(
            dir.join("patches0000.bmp"),
            "file",
            "missing: the directory holds no patchesNNNN.bmp sheet",
        ));
    }
    for (i, name) in sheets.iter().enumerate() {
        let number = name
            .strip_prefix("patches")
            .and_then(|r| r.strip_suffix(".bmp"))
            .filter(|d| !d.is_empty() && d.bytes().all(|b| b.is_ascii_digit()))
            .and_then(|d| d.parse::<usize>().ok());
        if number != Some(i) {
            return Err(Error::parse(
                dir.join(name.as_str()),
                "file name",
                format!(
                    "sheet {i} in name order: expected patches{i:04}.bmp (sheets are numbered from 0 without gaps, zero-padded so name order is number order)"
                ),
            ));
        }
    }
    let mut m50 = Vec::new();
    for name in names.iter().filter(|n| n.starts_with("m50_")) {
        let size = m50::size_of_name(name).ok_or_else(|| {
            Error::parse(
                dir.join(name.as_str()),
                "file name",
                "expected m50_<n>_<n>_0.txt",
            )
        })?;
        m50.push((size, name.clone()));
    }
    m50.sort();
    if let Some(w) = m50.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(Error::parse(
            dir.join(&w[1].1),
            "file name",
            format!("a second m50 file of size {} (also {})", w[0].0, w[0].1),
        ));
    }
    Ok((sheets.into_iter().map(|n| dir.join(n)).collect(), m50))
}

/// Imports the UBC PhotoTour directory `dir` into `store` as one subject named `options.name`
/// and points `ref_name` at the new version (module docs give the rules).
pub fn import_ubc(
    dir: &Path,
    store: &Store,
    ref_name: &str,
    options: &ImportOptions,
    progress: &dyn Progress,
) -> Result<ImportReport> {
    check_subject_id(&options.name)?;
    crate::store::check_ref_name(ref_name)?;
    let (sheets, m50_names) = list_dir(dir)?;
    let info_path = dir.join("info.txt");
    let interest_path = dir.join("interest.txt");
    let info = read_info(&info_path)?;
    let interest = read_interest(&interest_path)?;
    let n = info.len();
    if n == 0 {
        return Err(Error::parse(
            &info_path,
            "line 1",
            "empty: no patches listed",
        ));
    }
    if n > u32::MAX as usize {
        return Err(Error::parse(
            &info_path,
            format!("line {n}"),
            "more than 2^32-1 patches",
        ));
    }
    let needed = n.div_ceil(CELLS);
    if sheets.len() < needed {
        return Err(Error::parse(
            &info_path,
            format!("line {}", sheets.len() * CELLS + 1),
            format!(
                "{n} patches listed, but the {} sheets hold only {} (no sheet {})",
                sheets.len(),
                sheets.len() * CELLS,
                dir.join(format!("patches{:04}.bmp", sheets.len()))
                    .display()
            ),
        ));
    }
    if sheets.len() > needed {
        return Err(Error::parse(
            &info_path,
            format!("line {}", n + 1),
            format!(
                "missing: {} lines, fewer than the patches of {} sheets (at least {}; {} holds patches beyond the last info line)",
                n,
                sheets.len(),
                (sheets.len() - 1) * CELLS + 1,
                sheets[needed].display()
            ),
        ));
    }
    if interest.len() != n {
        let line = interest.len().min(n) + 1;
        let what = if interest.len() < n {
            "missing"
        } else {
            "extra"
        };
        return Err(Error::parse(
            &interest_path,
            format!("line {line}"),
            format!("{what}: {} lines, info.txt has {n}", interest.len()),
        ));
    }
    let mut files = Vec::with_capacity(m50_names.len());
    for (size, name) in &m50_names {
        let path = dir.join(name);
        let pairs = m50::parse(&path, &read_text(&path)?, &info)?;
        files.push((*size, name.clone(), pairs));
    }

    // Canonical order (point id, image id, file order); inv maps file index → dataset index.
    let mut order: Vec<u32> = (0..n as u32).collect();
    order.sort_by_key(|&i| (info[i as usize], interest[i as usize].0, i));
    let mut inv = vec![0u32; n];
    for (k, &i) in order.iter().enumerate() {
        inv[i as usize] = k as u32;
    }

    check_sheet_sizes(&sheets)?;
    progress.stage("import ubc sheets", n as u64);
    // Bounded by the sheets' own bytes (checked above): n ≤ 256 × sheets, each ≥ 1 MiB.
    let mut pixels = vec![0u8; n * PATCH_BYTES];
    for batch in sheets.chunks(BATCH).enumerate() {
        let (b, paths) = batch;
        let decoded = paths
            .par_iter()
            .map(|path| {
                let bytes = fs::read(path).map_err(|e| Error::io(path, e))?;
                decode_sheet(path, &bytes)
            })
            .collect::<Result<Vec<_>>>()?;
        for (s, cells) in decoded.iter().enumerate() {
            let first = (b * BATCH + s) * CELLS;
            let count = CELLS.min(n - first);
            for c in 0..count {
                let dst = inv[first + c] as usize * PATCH_BYTES;
                pixels[dst..dst + PATCH_BYTES]
                    .copy_from_slice(&cells[c * PATCH_BYTES..(c + 1) * PATCH_BYTES]);
            }
            progress.advance(count as u64);
        }
    }

    let mut point_ids: Vec<u64> = info.clone();
    point_ids.sort_unstable();
    point_ids.dedup();
    let points = point_ids
        .iter()
        .map(|&point_id| PointInput {
            point_id,
            xyz: [0.0; 3],
            normal: [0.0; 3],
            rgb: [0; 3],
            anchor_dist_px: 0.0,
        })
        .collect::<Vec<_>>();
    let patches = order
        .iter()
        .map(|&i| {
            let (image_id, x, y) = interest[i as usize];
            PatchInput {
                point_id: info[i as usize],
                image_id,
                x,
                y,
            }
        })
        .collect();

    let remap = |pairs: &[PairRow]| -> Vec<PairRow> {
        pairs
            .iter()
            .map(|p| PairRow {
                patch_a: inv[p.patch_a as usize],
                patch_b: inv[p.patch_b as usize],
                is_match: p.is_match,
            })
            .collect()
    };
    let nested = files.last().is_some_and(|(_, _, largest)| {
        files.iter().all(|(size, name, pairs)| {
            *name == m50::file_name(*size) && select(largest, *size).as_ref() == Some(pairs)
        })
    });
    let mut builder_options = BTreeMap::new();
    builder_options.insert("name".to_string(), Value::from(options.name.clone()));
    builder_options.insert("split".to_string(), Value::from(options.split.as_str()));
    builder_options.insert("sheets".to_string(), Value::from(sheets.len()));
    let sizes: Vec<Value> = files.iter().map(|(s, _, _)| Value::from(*s)).collect();
    builder_options.insert("m50_sizes".to_string(), Value::from(sizes));
    let table = if nested {
        files.last().map(|(_, _, p)| remap(p)).unwrap_or_default()
    } else {
        let mut table = Vec::new();
        let mut segments = Vec::new();
        for (size, file, pairs) in &files {
            let start = table.len();
            table.extend(remap(pairs));
            segments.push(
                Segment {
                    file: file.clone(),
                    size: *size,
                    start,
                    end: table.len(),
                }
                .to_json(),
            );
        }
        if !segments.is_empty() {
            builder_options.insert("m50_segments".to_string(), Value::from(segments));
        }
        table
    };
    let report_files = files.iter().map(|(_, f, p)| (f.clone(), p.len())).collect();
    let pairs_len = table.len();

    let mut writer = VersionWriter::new(store)?;
    let n_points = points.len();
    writer.add_subject(SubjectInput {
        id: options.name.clone(),
        split: Some(options.split),
        cameras: Vec::new(),
        points,
        patches,
        pixels,
    })?;
    let commit = CommitOptions {
        dataset: options.dataset.clone(),
        label: options.label.clone(),
        parents: Vec::new(),
        provenance: provenance(&options.name, builder_options),
        pairs: PairSource::Explicit(table),
        created: options.created.clone(),
    };
    let version = writer.commit_to_ref(commit, ref_name, RefExpect::Any, progress)?;
    Ok(ImportReport {
        version,
        patches: n,
        points: n_points,
        pairs: pairs_len,
        m50: report_files,
        nested,
    })
}

fn provenance(name: &str, options: BTreeMap<String, Value>) -> Provenance {
    Provenance {
        generator: Generator {
            name: "UBC PhotoTour".into(),
            architecture: "unknown (imported)".into(),
            weights_blake3: None,
            trained_on: None,
        },
        keypoint_detector: "unknown (UBC PhotoTour import)".into(),
        anchor_threshold_px: 0.0,
        patch_size: PATCH_SIZE as u32,
        source: Source {
            dataset: format!("UBC PhotoTour/{name}"),
            subjects: Vec::new(),
        },
        builder: Builder {
            name: IMPORT_BUILDER.into(),
            version: env!("CARGO_PKG_VERSION").into(),
            options,
        },
    }
}
