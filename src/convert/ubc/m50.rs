//! m50 pair files: names, text, parsing and the balanced selection of rule 4 (module docs).

use std::path::Path;

use serde_json::Value;

use super::IMPORT_BUILDER;
use crate::error::{Error, Result};
use crate::format::manifest::Provenance;
use crate::format::PairRow;

/// The file name export writes for size `n`.
pub(super) fn file_name(n: usize) -> String {
    format!("m50_{n}_{n}_0.txt")
}

/// The three numbers of an m50 file name `m50_<n>_<a>_<b>.txt` (decimal, no leading zeros
/// except `0` itself); `None` for any other name.
fn name_numbers(name: &str) -> Option<[u64; 3]> {
    let parts: Vec<&str> = name
        .strip_prefix("m50_")?
        .strip_suffix(".txt")?
        .split('_')
        .collect();
    let number = |p: &str| -> Option<u64> {
        let canonical = !p.is_empty()
            && p.bytes().all(|b| b.is_ascii_digit())
            && (p == "0" || !p.starts_with('0'));
        canonical.then(|| p.parse().ok()).flatten()
    };
    match parts.as_slice() {
        [n, a, b] => Some([number(n)?, number(a)?, number(b)?]),
        _ => None,
    }
}

/// The size an m50 file name declares: `m50_<n>_<a>_<b>.txt` with decimal numbers.
pub(super) fn size_of_name(name: &str) -> Option<usize> {
    name_numbers(name).and_then(|[n, _, _]| usize::try_from(n).ok())
}

/// The file name to write for a segment an import recorded: rebuilt from the three numbers of
/// the recorded name, which must be a well-formed m50 name of the segment's size. The name is
/// never used as given, so a manifest cannot make export write outside its directory.
pub(super) fn segment_file_name(recorded: &str, size: usize) -> Option<String> {
    let [n, a, b] = name_numbers(recorded)?;
    (usize::try_from(n).ok() == Some(size)).then(|| format!("m50_{n}_{a}_{b}.txt"))
}

/// The first `⌈n/2⌉` matching and first `⌊n/2⌋` non-matching pairs of `seq`, in `seq` order;
/// `None` when `seq` has too few of either.
pub(super) fn select(seq: &[PairRow], n: usize) -> Option<Vec<PairRow>> {
    let (mut pos, mut neg) = (n.div_ceil(2), n / 2);
    // `n` may come from a manifest: never reserve more than `seq` can fill.
    let mut out = Vec::with_capacity(n.min(seq.len()));
    for p in seq {
        if pos == 0 && neg == 0 {
            break;
        }
        let quota = if p.is_match { &mut pos } else { &mut neg };
        if *quota > 0 {
            *quota -= 1;
            out.push(*p);
        }
    }
    (pos == 0 && neg == 0).then_some(out)
}

/// The text of an m50 file: `<patch 1> <point 1> 0 <patch 2> <point 2> 0` per pair.
pub(super) fn text(pairs: &[PairRow], point_ids: &[u32]) -> String {
    use std::fmt::Write;
    let mut s = String::with_capacity(pairs.len() * 32);
    for p in pairs {
        let (a, b) = (p.patch_a as usize, p.patch_b as usize);
        // Writing to a String cannot fail.
        let _ = writeln!(s, "{a} {} 0 {b} {} 0", point_ids[a], point_ids[b]);
    }
    s
}

/// Parses an m50 file against the point ids of `info.txt`; errors name the file and line.
pub(super) fn parse(path: &Path, text: &str, info: &[u64]) -> Result<Vec<PairRow>> {
    let n = info.len();
    let mut out = Vec::new();
    for (k, line) in text.lines().enumerate() {
        let record = format!("line {}", k + 1);
        // Only the five columns read: a line of a million fields costs no more than a short one.
        let cols: Vec<&str> = line.split_ascii_whitespace().take(5).collect();
        if cols.len() < 5 {
            return Err(Error::parse(
                path,
                record,
                format!("{line:?}: expected `patchID1 pointID1 0 patchID2 pointID2 0`"),
            ));
        }
        let num = |i: usize, what: &str| -> Result<u64> {
            cols[i].parse::<u64>().map_err(|_| {
                Error::parse(
                    path,
                    &record,
                    format!(
                        "column {} ({what}) = {:?}: not a non-negative integer",
                        i + 1,
                        cols[i]
                    ),
                )
            })
        };
        let (a, pa, b, pb) = (
            num(0, "patchID1")?,
            num(1, "pointID1")?,
            num(3, "patchID2")?,
            num(4, "pointID2")?,
        );
        for (patch, point) in [(a, pa), (b, pb)] {
            let Some(&expected) = usize::try_from(patch).ok().and_then(|i| info.get(i)) else {
                return Err(Error::parse(
                    path,
                    &record,
                    format!("patch {patch} out of range: info.txt lists {n} patches (0..{n})"),
                ));
            };
            if expected != point {
                return Err(Error::parse(
                    path,
                    &record,
                    format!(
                        "patch {patch} has point id {point} here but {expected} in info.txt line {}",
                        patch + 1
                    ),
                ));
            }
        }
        out.push(PairRow {
            patch_a: a as u32,
            patch_b: b as u32,
            is_match: pa == pb,
        });
    }
    Ok(out)
}

/// A segment of an imported pairs table: one m50 file's rows.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(super) struct Segment {
    pub file: String,
    pub size: usize,
    pub start: usize,
    pub end: usize,
}

impl Segment {
    pub fn to_json(&self) -> Value {
        serde_json::json!({"file": self.file, "size": self.size, "start": self.start, "end": self.end})
    }
}

/// The m50 sizes and segments an import recorded in `provenance` (none for other versions).
pub(super) fn recorded(provenance: &Provenance) -> (Option<Vec<usize>>, Vec<Segment>) {
    let b = &provenance.builder;
    if b.name != IMPORT_BUILDER {
        return (None, Vec::new());
    }
    let as_usize = |v: &Value| v.as_u64().and_then(|x| usize::try_from(x).ok());
    let sizes = b
        .options
        .get("m50_sizes")
        .and_then(Value::as_array)
        .map(|a| a.iter().filter_map(as_usize).collect::<Vec<_>>())
        .filter(|s| !s.is_empty());
    let segments = b
        .options
        .get("m50_segments")
        .and_then(Value::as_array)
        .map(|a| {
            a.iter()
                .filter_map(|s| {
                    Some(Segment {
                        file: s.get("file")?.as_str()?.to_string(),
                        size: as_usize(s.get("size")?)?,
                        start: as_usize(s.get("start")?)?,
                        end: as_usize(s.get("end")?)?,
                    })
                })
                .collect()
        })
        .unwrap_or_default();
    (sizes, segments)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(a: u32, m: bool) -> PairRow {
        PairRow {
            patch_a: a,
            patch_b: a + 1,
            is_match: m,
        }
    }

    #[test]
    fn select_is_balanced_and_ordered() {
        let seq = [p(0, true), p(1, true), p(2, false), p(3, true), p(4, false)];
        assert_eq!(
            select(&seq, 4).unwrap(),
            vec![seq[0], seq[1], seq[2], seq[4]]
        );
        assert_eq!(select(&seq, 3).unwrap(), vec![seq[0], seq[1], seq[2]]);
        assert!(select(&seq, 6).is_none());
        assert_eq!(size_of_name("m50_1000_1000_0.txt"), Some(1000));
        assert_eq!(size_of_name("m50_1000_x_0.txt"), None);
    }
}
