//! Patch shards (SPEC.md §3): one Arrow IPC file per subject (or per part of a large subject),
//! holding exactly one record batch, readable zero-copy from a memory map.
//!
//! A shard's bytes are fixed by its rows: the Arrow metadata is the template
//! `schema/shard-template.hex` with the row-dependent integers patched in (SPEC.md §3.2), so any
//! implementation writes the same bytes, and this reader checks a shard by comparing against
//! the template rather than by parsing FlatBuffers.

use std::io::Write;
use std::path::Path;
use std::sync::OnceLock;

use bytes::Bytes;

use super::manifest::{LabelLayout, PATCH_BYTES};
use crate::error::{Error, Result};

/// Where a patch was cut from and which 3D point it shows.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PatchMeta {
    /// Dense, dataset-wide 3D point index.
    pub label: u32,
    /// The point's id in its subject's reconstruction.
    pub point_id: u64,
    /// The COLMAP image id the patch was cut from.
    pub image_id: u32,
    /// Patch centre in the source image, COLMAP pixel convention (top-left pixel centre at 0.5).
    pub x: f32,
    /// See `x`.
    pub y: f32,
}

/// The shard's columns (name, `schema/` type name), in order; all non-nullable (SPEC.md §3.1).
pub const SHARD_COLUMNS: [(&str, &str); 6] = [
    ("label", "uint32"),
    ("point_id", "uint64"),
    ("image_id", "uint32"),
    ("x", "float32"),
    ("y", "float32"),
    ("pixels", "fixed_size_binary[4096]"),
];

/// Bytes per row of each column, in schema order: label, point_id, image_id, x, y, pixels.
const WIDTHS: [usize; 6] = [4, 8, 4, 4, 4, PATCH_BYTES];
/// Byte offsets patched in the template's header (SPEC.md §3.2).
const BODY_LENGTH_AT: usize = 544;
const ROWS_AT: usize = 584;
const NODES_AT: usize = 600;
const BUFFERS_AT: usize = 704;
const TAIL_BODY_LENGTH_AT: usize = 424;

/// The template's header and tail sections.
fn template() -> &'static (Vec<u8>, Vec<u8>) {
    static TEMPLATE: OnceLock<(Vec<u8>, Vec<u8>)> = OnceLock::new();
    TEMPLATE.get_or_init(|| {
        let text = include_str!("../../schema/shard-template.hex");
        let mut sections = [Vec::new(), Vec::new()];
        let mut current = None;
        for line in text.lines().filter(|l| !l.starts_with('#')) {
            match line {
                "[header]" => current = Some(0),
                "[tail]" => current = Some(1),
                hex => {
                    // Invariant: the committed template is well-formed hex (tested).
                    let section = &mut sections[current.expect("hex before a section")];
                    for pair in hex.as_bytes().chunks(2) {
                        let digits = std::str::from_utf8(pair).expect("ASCII hex");
                        section.push(u8::from_str_radix(digits, 16).expect("hex digit pair"));
                    }
                }
            }
        }
        let [header, tail] = sections;
        (header, tail)
    })
}

fn padded(n: usize) -> usize {
    n.div_ceil(64) * 64
}

/// The layout of a shard of `rows` rows: each column's start within the file, the body length
/// and the file size; `None` when it would not fit in memory.
fn layout(rows: usize) -> Option<([usize; 6], usize, usize)> {
    let (header, tail) = template();
    let mut starts = [0usize; 6];
    let mut body = 0usize;
    for (c, width) in WIDTHS.iter().enumerate() {
        starts[c] = header.len().checked_add(body)?;
        body = body.checked_add(padded(rows.checked_mul(*width)?))?;
    }
    let size = header.len().checked_add(body)?.checked_add(tail.len())?;
    Some((starts, body, size))
}

/// The exact file size of a shard of `rows` rows (SPEC.md §3.2); `None` beyond memory.
pub fn shard_size(rows: u64) -> Option<u64> {
    layout(usize::try_from(rows).ok()?).map(|(_, _, size)| size as u64)
}

/// The header and tail of a shard of `rows` rows (the template with its integers patched).
fn frame(rows: usize, starts: &[usize; 6], body: usize) -> (Vec<u8>, Vec<u8>) {
    let (header, tail) = template();
    let (mut header, mut tail) = (header.clone(), tail.clone());
    let put = |buf: &mut Vec<u8>, at: usize, v: usize| {
        buf[at..at + 8].copy_from_slice(&(v as u64).to_le_bytes());
    };
    put(&mut header, BODY_LENGTH_AT, body);
    put(&mut header, ROWS_AT, rows);
    for k in 0..6 {
        put(&mut header, NODES_AT + 16 * k, rows);
        let offset = starts[k] - starts[0];
        put(&mut header, BUFFERS_AT + 32 * k, offset);
        put(&mut header, BUFFERS_AT + 32 * k + 16, offset);
        put(&mut header, BUFFERS_AT + 32 * k + 24, rows * WIDTHS[k]);
    }
    put(&mut tail, TAIL_BODY_LENGTH_AT, body);
    (header, tail)
}

/// Encodes one shard into `out` (which writes to `path`, named in errors): `meta[i]` describes
/// the patch `pixels[i*4096 .. (i+1)*4096]`. Rows must already be in (label, image_id) order;
/// the caller (the version writer) sorts.
pub fn write_shard(
    meta: &[PatchMeta],
    pixels: Vec<u8>,
    out: &mut dyn Write,
    path: &Path,
) -> Result<()> {
    if pixels.len() != meta.len() * PATCH_BYTES {
        return Err(Error::input(
            "shard pixels",
            format!("{} bytes for {} patches", pixels.len(), meta.len()),
            format!("must be exactly {PATCH_BYTES} bytes per patch"),
        ));
    }
    let rows = meta.len();
    let (starts, body, _) = layout(rows).ok_or_else(|| Error::LimitExceeded {
        what: "shard rows".into(),
        value: rows as u64,
        limit: (usize::MAX / PATCH_BYTES) as u64,
    })?;
    let (header, tail) = frame(rows, &starts, body);
    let mut columns: Vec<Vec<u8>> = WIDTHS[..5]
        .iter()
        .map(|w| Vec::with_capacity(padded(rows * w)))
        .collect();
    for m in meta {
        columns[0].extend(m.label.to_le_bytes());
        columns[1].extend(m.point_id.to_le_bytes());
        columns[2].extend(m.image_id.to_le_bytes());
        columns[3].extend(m.x.to_le_bytes());
        columns[4].extend(m.y.to_le_bytes());
    }
    let io = |e| Error::io(path, e);
    out.write_all(&header).map_err(io)?;
    for column in &mut columns {
        column.resize(padded(column.len()), 0);
        out.write_all(column).map_err(io)?;
    }
    // 4096 bytes per row is already a multiple of 64: the pixels need no padding.
    out.write_all(&pixels).map_err(io)?;
    out.write_all(&tail).map_err(io)?;
    Ok(())
}

/// A checked shard whose columns borrow from one buffer (normally a memory map): reading a
/// patch is a slice of the mapped file, no copy.
#[derive(Clone, Debug)]
pub struct ShardColumns {
    data: Bytes,
    rows: usize,
    starts: [usize; 6],
    /// Added to the stored label: the shard's `first_label` under [`LabelLayout::Local`], else 0.
    label_base: u32,
}

impl ShardColumns {
    /// Number of patches.
    pub fn len(&self) -> usize {
        self.rows
    }

    /// True for a shard without rows (never written by this crate).
    pub fn is_empty(&self) -> bool {
        self.rows == 0
    }

    fn field<const N: usize>(&self, column: usize, row: usize) -> [u8; N] {
        let at = self.starts[column] + row * N;
        // Invariant: `decode_shard` checked the file holds `rows` values of every column, and
        // callers check `row < len`.
        self.data[at..at + N].try_into().expect("N bytes")
    }

    /// The dataset-wide label of row `row` (caller checks `row < len`), whatever the layout.
    #[inline]
    pub fn label(&self, row: usize) -> u32 {
        // `decode_shard` checked stored + base stays below first_label + labels <= 2^32; wrapping
        // only keeps a debug build from panicking on a check still in progress.
        self.stored_label(row).wrapping_add(self.label_base)
    }

    /// The label as stored in the shard's `label` column (caller checks `row < len`).
    #[inline]
    fn stored_label(&self, row: usize) -> u32 {
        u32::from_le_bytes(self.field(0, row))
    }

    /// The pixels of row `row` (caller checks `row < len`).
    #[inline]
    pub fn pixels_of(&self, row: usize) -> &[u8; PATCH_BYTES] {
        let start = self.starts[5] + row * PATCH_BYTES;
        // Invariant: the slice is exactly PATCH_BYTES long.
        self.data[start..start + PATCH_BYTES]
            .try_into()
            .expect("slice of PATCH_BYTES")
    }

    /// The whole pixel buffer, `len * 4096` bytes in row order.
    pub fn pixel_data(&self) -> &[u8] {
        &self.data[self.starts[5]..self.starts[5] + self.rows * PATCH_BYTES]
    }

    /// The metadata of row `row` (caller checks `row < len`).
    pub fn meta_of(&self, row: usize) -> PatchMeta {
        PatchMeta {
            label: self.label(row),
            point_id: u64::from_le_bytes(self.field(1, row)),
            image_id: u32::from_le_bytes(self.field(2, row)),
            x: f32::from_le_bytes(self.field(3, row)),
            y: f32::from_le_bytes(self.field(4, row)),
        }
    }
}

/// Where a shard sits in its version: what the manifest says about it (SPEC.md §3.3).
#[derive(Clone, Copy, Debug)]
pub struct ShardPlace {
    /// `rows` of the manifest entry.
    pub rows: u64,
    /// `first_label` of the manifest entry.
    pub first_label: u64,
    /// `labels` of the manifest entry.
    pub labels: u64,
    /// How the version stores labels.
    pub layout: LabelLayout,
}

impl ShardPlace {
    /// A shard of `rows` rows holding labels `first_label .. first_label + labels` of a version
    /// whose shards store labels by `layout`.
    pub fn new(rows: u64, first_label: u64, labels: u64, layout: LabelLayout) -> ShardPlace {
        ShardPlace {
            rows,
            first_label,
            labels,
            layout,
        }
    }

    /// The place of manifest entry `shard` in a version of `layout`.
    pub fn of(shard: &crate::format::manifest::ShardRef, layout: LabelLayout) -> ShardPlace {
        ShardPlace {
            rows: shard.rows,
            first_label: shard.first_label,
            labels: shard.labels,
            layout,
        }
    }
}

/// Decodes and checks a shard held in `data` (SPEC.md §3.3): the size and every metadata byte
/// are those of the template for `place.rows` rows, padding is zero, and the rows hold labels
/// in `first_label .. first_label + labels` (stored as `0 .. labels` under
/// [`LabelLayout::Local`]) in (label, image_id) order with finite centres.
pub fn decode_shard(id: &str, data: Bytes, place: ShardPlace) -> Result<ShardColumns> {
    let ShardPlace {
        rows: expected_rows,
        first_label,
        labels,
        layout: label_layout,
    } = place;
    let bad = |reason: String| Error::InvalidShard {
        id: id.to_string(),
        path: None,
        reason,
    };
    let rows = usize::try_from(expected_rows).ok();
    let (starts, body, size) = rows
        .and_then(layout)
        .ok_or_else(|| bad(format!("{expected_rows} rows do not fit in memory")))?;
    // Invariant: `layout` succeeded for this `rows`.
    let rows = rows.expect("checked above");
    if data.len() != size {
        return Err(bad(format!(
            "{} bytes: a shard of {rows} rows is {size} bytes (SPEC.md §3.2)",
            data.len()
        )));
    }
    let (header, tail) = frame(rows, &starts, body);
    let differs =
        |have: &[u8], want: &[u8]| (have != want).then(|| super::first_difference(have, want));
    if let Some(at) = differs(&data[..header.len()], &header) {
        return Err(bad(format!(
            "byte {at} differs from the Arrow metadata of the shard template for {rows} rows (SPEC.md §3.2): not a shard, or another schema or layout"
        )));
    }
    let tail_start = size - tail.len();
    if let Some(at) = differs(&data[tail_start..], &tail) {
        return Err(bad(format!(
            "byte {} (in the Arrow footer) differs from the shard template for {rows} rows (SPEC.md §3.2)",
            tail_start + at
        )));
    }
    for c in 0..5 {
        let (end, next) = (starts[c] + rows * WIDTHS[c], starts[c + 1]);
        if let Some(at) = data[end..next].iter().position(|&b| b != 0) {
            return Err(bad(format!(
                "byte {}: padding after column {c} is not zero",
                end + at
            )));
        }
    }
    first_label
        .checked_add(labels)
        .filter(|&e| e <= u64::from(u32::MAX) + 1)
        .ok_or_else(|| {
            bad(format!(
                "first_label {first_label} + labels {labels}: beyond the u32 labels of format 2"
            ))
        })?;
    let (label_base, stored_from) = match label_layout {
        // Invariant: first_label < end_label <= 2^32 here (labels >= 1 is the manifest's rule;
        // with labels = 0 no row can pass the range check below).
        LabelLayout::Local => (u32::try_from(first_label).unwrap_or(u32::MAX), 0),
        LabelLayout::Dataset => (0, first_label),
    };
    let columns = ShardColumns {
        data,
        rows,
        starts,
        label_base,
    };
    check_rows(&columns, stored_from, labels, label_layout).map_err(bad)?;
    Ok(columns)
}

/// Checks the rows: stored labels in `stored_from .. stored_from + labels` (`stored_from +
/// labels` <= 2^32, checked by the caller), sorted, exactly `labels` distinct, finite centres.
fn check_rows(
    c: &ShardColumns,
    stored_from: u64,
    labels: u64,
    layout: LabelLayout,
) -> std::result::Result<(), String> {
    let stored_end = stored_from + labels;
    let which = match layout {
        LabelLayout::Local => " (stored relative to first_label: local-labels)",
        LabelLayout::Dataset => "",
    };
    let mut previous: Option<(u32, u32)> = None;
    let mut distinct = 0u64;
    for row in 0..c.len() {
        let meta = c.meta_of(row);
        let stored = u64::from(c.stored_label(row));
        if stored < stored_from || stored >= stored_end {
            return Err(format!(
                "row {row}: label {stored}{which} outside the manifest's range {stored_from}..{stored_end}"
            ));
        }
        let key = (meta.label, meta.image_id);
        match previous {
            Some(p) if key < p => {
                return Err(format!(
                    "row {row}: (label, image_id) = {key:?} after {p:?}: rows must be sorted"
                ))
            }
            Some(p) if key.0 == p.0 => {}
            _ => distinct += 1,
        }
        previous = Some(key);
        let (x, y) = (meta.x, meta.y);
        if !x.is_finite() || !y.is_finite() {
            return Err(format!("row {row}: patch centre ({x}, {y}) is not finite"));
        }
    }
    if distinct != labels {
        return Err(format!(
            "{distinct} distinct labels, manifest declares {labels}"
        ));
    }
    Ok(())
}
