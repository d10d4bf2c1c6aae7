//! Distance files computed elsewhere (SPEC.md §8.6): CSV with a `distance,is_match` header, or a
//! NumPy `.npy` array of shape N×2 (float32 or float64, little-endian, C order).

use std::path::Path;

use crate::error::{Error, Result};

/// Reads a distance file: `.npy` when the file starts with the NumPy magic, CSV otherwise.
/// Returns (distances, is_match). Errors name the file and the line (CSV, 1-based, the header
/// is line 1) or row (npy, 0-based).
pub fn read_distances(path: &Path) -> Result<(Vec<f32>, Vec<bool>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    if bytes.starts_with(NPY_MAGIC) {
        parse_npy(path, &bytes)
    } else {
        let text = std::str::from_utf8(&bytes).map_err(|e| {
            Error::parse(
                path,
                format!("byte {}", e.valid_up_to()),
                "not UTF-8 text (expected CSV `distance,is_match` or a .npy file)",
            )
        })?;
        parse_csv(path, text)
    }
}

/// Parses CSV text: header `distance,is_match`, then one `distance,is_match` per line;
/// `is_match` is 0/1 (also `0.0`/`1.0`) or true/false in any case. Blank lines are skipped.
/// Distances are parsed to the nearest f32.
pub fn parse_csv(path: &Path, text: &str) -> Result<(Vec<f32>, Vec<bool>)> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines = text.split('\n').enumerate();
    let unquote = |s: &str| {
        let s = s.trim();
        s.strip_prefix('"')
            .and_then(|s| s.strip_suffix('"'))
            .unwrap_or(s)
            .to_string()
    };
    let header = lines.next().map(|(_, l)| l).unwrap_or("");
    // Fields are counted before any is copied: a line of many commas costs nothing.
    let fields: Vec<String> = header.split(',').take(3).map(unquote).collect();
    if fields.len() != 2
        || !fields[0].eq_ignore_ascii_case("distance")
        || !fields[1].eq_ignore_ascii_case("is_match")
    {
        return Err(Error::parse(
            path,
            "line 1",
            format!(
                "header is {:?}, expected `distance,is_match`",
                header.trim_end_matches('\r')
            ),
        ));
    }
    let (mut d, mut m) = (Vec::new(), Vec::new());
    for (i, line) in lines {
        let line = line.trim_end_matches('\r');
        if line.trim().is_empty() {
            continue;
        }
        let at = || format!("line {}", i + 1);
        let count = line.split(',').count();
        if count != 2 {
            return Err(Error::parse(
                path,
                at(),
                format!("{line:?} has {count} fields, expected 2"),
            ));
        }
        let fields: Vec<String> = line.split(',').map(unquote).collect();
        let dist: f32 = fields[0].parse().map_err(|_| {
            Error::parse(
                path,
                at(),
                format!("distance {:?} is not a number", fields[0]),
            )
        })?;
        if dist.is_nan() {
            return Err(Error::parse(path, at(), "distance is NaN"));
        }
        let label = parse_label(&fields[1]).ok_or_else(|| {
            Error::parse(
                path,
                at(),
                format!("is_match {:?} is not 0/1 or true/false", fields[1]),
            )
        })?;
        d.push(dist);
        m.push(label);
    }
    Ok((d, m))
}

fn parse_label(s: &str) -> Option<bool> {
    if s.eq_ignore_ascii_case("true") {
        return Some(true);
    }
    if s.eq_ignore_ascii_case("false") {
        return Some(false);
    }
    let v: f64 = s.parse().ok()?;
    if v == 1.0 {
        Some(true)
    } else if v == 0.0 {
        Some(false)
    } else {
        None
    }
}

const NPY_MAGIC: &[u8] = b"\x93NUMPY";

/// The value of `key` in a NumPy header dict (`{'descr': '<f4', 'fortran_order': False,
/// 'shape': (10, 2), }`), as raw text.
fn header_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let at = [format!("'{key}'"), format!("\"{key}\"")]
        .iter()
        .find_map(|k| header.find(k.as_str()).map(|p| p + k.len()))?;
    let rest = header[at..].trim_start().strip_prefix(':')?.trim_start();
    let end = match rest.chars().next()? {
        '(' => rest.find(')')? + 1,
        q @ ('\'' | '"') => rest[1..].find(q)? + 2,
        _ => rest.find([',', '}']).unwrap_or(rest.len()),
    };
    Some(rest[..end].trim())
}

/// Parses a `.npy` file's bytes: N×2 `<f4` or `<f8`, C order. Column 0 is the distance
/// (float64 values are rounded to the nearest float32), column 1 is 0 or 1.
pub fn parse_npy(path: &Path, bytes: &[u8]) -> Result<(Vec<f32>, Vec<bool>)> {
    let bad = |record: &str, reason: String| Error::parse(path, record, reason);
    if bytes.len() < 10 || !bytes.starts_with(NPY_MAGIC) {
        return Err(bad(
            "header",
            "not a .npy file (no \\x93NUMPY magic)".into(),
        ));
    }
    let major = bytes[6];
    let (len, start): (usize, usize) = match major {
        1 => (usize::from(u16::from_le_bytes([bytes[8], bytes[9]])), 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        _ => {
            return Err(bad(
                "header",
                format!("unsupported .npy format version {major}.{}", bytes[7]),
            ))
        }
    };
    let end = start
        .checked_add(len)
        .filter(|&e| e <= bytes.len())
        .ok_or_else(|| {
            bad(
                "header",
                format!("header of {len} bytes runs past the end of the file"),
            )
        })?;
    let header = std::str::from_utf8(&bytes[start..end])
        .map_err(|_| bad("header", "header is not text".into()))?;
    let field = |key: &str| {
        header_value(header, key).ok_or_else(|| bad("header", format!("no {key:?} in {header:?}")))
    };
    let descr = field("descr")?.trim_matches(['\'', '"']);
    let size = match descr {
        "<f4" => 4,
        "<f8" => 8,
        ">f4" | ">f8" => {
            return Err(bad(
                "header",
                format!("big-endian data (descr {descr:?}) is not supported; save a.astype('<f4')"),
            ))
        }
        other => {
            return Err(bad(
                "header",
                format!("dtype {other:?} is not supported; need float32 or float64 ('<f4'/'<f8')"),
            ))
        }
    };
    match field("fortran_order")? {
        "False" => {}
        "True" => {
            return Err(bad(
                "header",
                "fortran_order True (column-major) is not supported; save np.ascontiguousarray(a)"
                    .into(),
            ))
        }
        other => return Err(bad("header", format!("fortran_order is {other:?}"))),
    }
    let shape_text = field("shape")?;
    let dims: Vec<&str> = shape_text
        .trim_start_matches('(')
        .trim_end_matches(')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .collect();
    let rows = match dims.as_slice() {
        [n, "2"] => n.parse::<usize>().ok(),
        _ => None,
    }
    .ok_or_else(|| {
        bad(
            "header",
            format!("shape {shape_text} is not N×2 (columns distance, is_match)"),
        )
    })?;
    let data = &bytes[end..];
    let need = rows.checked_mul(2 * size);
    if need != Some(data.len()) {
        return Err(bad(
            "data",
            format!(
                "{} data bytes, shape ({rows}, 2) of {descr} needs {}",
                data.len(),
                need.map_or("more than usize".to_string(), |n| n.to_string())
            ),
        ));
    }
    let value = |i: usize| -> f64 {
        let b = &data[i * size..(i + 1) * size];
        if size == 4 {
            f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        } else {
            f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]])
        }
    };
    let (mut d, mut m) = (Vec::with_capacity(rows), Vec::with_capacity(rows));
    for row in 0..rows {
        let dist = value(2 * row);
        let label = value(2 * row + 1);
        let at = || format!("row {row}");
        if dist.is_nan() {
            return Err(bad(&at(), "distance is NaN".into()));
        }
        let label = if label == 1.0 {
            true
        } else if label == 0.0 {
            false
        } else {
            return Err(bad(&at(), format!("is_match is {label}, expected 0 or 1")));
        };
        d.push(dist as f32);
        m.push(label);
    }
    Ok((d, m))
}
