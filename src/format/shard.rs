//! Patch shards (SPEC.md §3): one Arrow IPC file per subject (or per part of a large subject),
//! holding exactly one record batch, readable zero-copy from a memory map.

use std::io::Write;
use std::path::Path;
use std::sync::Arc;

use arrow_array::{
    Array, FixedSizeBinaryArray, Float32Array, RecordBatch, UInt32Array, UInt64Array,
};
use arrow_buffer::Buffer;
use arrow_ipc::reader::{read_footer_length, FileDecoder};
use arrow_ipc::writer::{FileWriter, IpcWriteOptions};
use arrow_schema::{DataType, Field, Schema, SchemaRef};

use super::manifest::PATCH_BYTES;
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

/// The Arrow schema every shard has, exactly (names, types, non-nullable, no metadata).
pub fn shard_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("label", DataType::UInt32, false),
        Field::new("point_id", DataType::UInt64, false),
        Field::new("image_id", DataType::UInt32, false),
        Field::new("x", DataType::Float32, false),
        Field::new("y", DataType::Float32, false),
        Field::new(
            "pixels",
            DataType::FixedSizeBinary(PATCH_BYTES as i32),
            false,
        ),
    ]))
}

/// An Arrow error while writing a shard to `path`: an I/O failure (a full disk) stays an
/// [`Error::Io`] on that path, anything else is an [`Error::Encode`].
fn arrow_error(e: arrow_schema::ArrowError, path: &Path) -> Error {
    match e {
        arrow_schema::ArrowError::IoError(_, io) => Error::io(path, io),
        other => Error::encode("shard", path, other),
    }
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
    let schema = shard_schema();
    let column = |f: &dyn Fn(&PatchMeta) -> u32| UInt32Array::from_iter_values(meta.iter().map(f));
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![
            Arc::new(column(&|m| m.label)),
            Arc::new(UInt64Array::from_iter_values(
                meta.iter().map(|m| m.point_id),
            )),
            Arc::new(column(&|m| m.image_id)),
            Arc::new(Float32Array::from_iter_values(meta.iter().map(|m| m.x))),
            Arc::new(Float32Array::from_iter_values(meta.iter().map(|m| m.y))),
            Arc::new(
                FixedSizeBinaryArray::try_new(PATCH_BYTES as i32, Buffer::from_vec(pixels), None)
                    .map_err(|e| arrow_error(e, path))?,
            ),
        ],
    )
    .map_err(|e| arrow_error(e, path))?;
    // Default IPC options are the format's: metadata V5, 64-byte alignment, no compression.
    let options = IpcWriteOptions::default();
    let arrow_err = |e: arrow_schema::ArrowError| arrow_error(e, path);
    let mut writer = FileWriter::try_new_with_options(out, &schema, options).map_err(arrow_err)?;
    writer.write(&batch).map_err(arrow_err)?;
    writer.finish().map_err(arrow_err)?;
    Ok(())
}

/// A decoded shard whose columns borrow from one buffer (normally a memory map): reading a
/// patch is a slice of the mapped file, no copy.
#[derive(Debug)]
pub struct ShardColumns {
    /// `label` column.
    pub labels: UInt32Array,
    /// `point_id` column.
    pub point_ids: UInt64Array,
    /// `image_id` column.
    pub image_ids: UInt32Array,
    /// `x` column.
    pub xs: Float32Array,
    /// `y` column.
    pub ys: Float32Array,
    /// `pixels` column.
    pub pixels: FixedSizeBinaryArray,
}

impl ShardColumns {
    /// Number of patches.
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    /// True for a shard without rows (never written by this crate).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The pixels of row `row` (caller checks `row < len`).
    #[inline]
    pub fn pixels_of(&self, row: usize) -> &[u8; PATCH_BYTES] {
        let start = row * PATCH_BYTES;
        let slice = &self.pixels.value_data()[start..start + PATCH_BYTES];
        // Invariant: the slice is exactly PATCH_BYTES long.
        slice.try_into().expect("slice of PATCH_BYTES")
    }

    /// The whole pixel buffer, `len * 4096` bytes in row order.
    pub fn pixel_data(&self) -> &[u8] {
        &self.pixels.value_data()[..self.len() * PATCH_BYTES]
    }

    /// The metadata of row `row` (caller checks `row < len`).
    pub fn meta_of(&self, row: usize) -> PatchMeta {
        PatchMeta {
            label: self.labels.value(row),
            point_id: self.point_ids.value(row),
            image_id: self.image_ids.value(row),
            x: self.xs.value(row),
            y: self.ys.value(row),
        }
    }
}

/// Decodes and checks a shard held in `buf` (SPEC.md §3.3): magic, footer, exact schema, one
/// record batch, aligned buffers (so nothing is copied), no nulls, `expected_rows` rows, labels in
/// `first_label .. first_label + labels` in (label, image_id) order, finite coordinates.
pub fn decode_shard(
    id: &str,
    buf: Buffer,
    expected_rows: u64,
    first_label: u64,
    labels: u64,
) -> Result<ShardColumns> {
    let bad = |reason: String| Error::InvalidShard {
        id: id.to_string(),
        path: None,
        reason,
    };
    let len = buf.len();
    if len < 18 || &buf[..6] != b"ARROW1" {
        return Err(bad(format!(
            "{len} bytes without the leading ARROW1 magic: not an Arrow IPC file (truncated?)"
        )));
    }
    let mut trailer = [0u8; 10];
    trailer.copy_from_slice(&buf[len - 10..]);
    let footer_len =
        read_footer_length(trailer).map_err(|e| bad(format!("trailer: {e} (truncated?)")))?;
    if footer_len > len - 18 {
        return Err(bad(format!(
            "footer length {footer_len} exceeds file size {len}"
        )));
    }
    let footer_bytes = &buf[len - 10 - footer_len..len - 10];
    let footer =
        arrow_ipc::root_as_footer(footer_bytes).map_err(|e| bad(format!("footer: {e}")))?;
    let fb_schema = footer
        .schema()
        .ok_or_else(|| bad("footer has no schema".into()))?;
    let schema =
        arrow_ipc::convert::try_fb_to_schema(fb_schema).map_err(|e| bad(format!("schema: {e}")))?;
    let expected = shard_schema();
    if schema.fields() != expected.fields() {
        return Err(bad(format!(
            "schema {schema:?} differs from the shard schema (SPEC.md §3.1)"
        )));
    }
    if footer.dictionaries().is_some_and(|d| !d.is_empty()) {
        return Err(bad("dictionary batches are not allowed".into()));
    }
    let blocks = footer
        .recordBatches()
        .ok_or_else(|| bad("footer lists no record batches".into()))?;
    if blocks.len() != 1 {
        return Err(bad(format!(
            "{} record batches: a shard holds exactly one",
            blocks.len()
        )));
    }
    let block = blocks.get(0);
    let (offset, meta_len, body_len) = (block.offset(), block.metaDataLength(), block.bodyLength());
    let end = offset
        .checked_add(i64::from(meta_len))
        .and_then(|e| e.checked_add(body_len));
    let in_bounds = offset >= 8
        && meta_len >= 0
        && body_len >= 0
        && end.is_some_and(|e| e <= (len - 10 - footer_len) as i64);
    if !in_bounds {
        return Err(bad(format!("record batch block (offset {offset}, metadata {meta_len}, body {body_len}) lies outside the file")));
    }
    let block_len = meta_len as usize + body_len as usize;
    let data = buf.slice_with_length(offset as usize, block_len);
    let decoder = FileDecoder::new(expected.clone(), footer.version()).with_require_alignment(true);
    let batch = decoder
        .read_record_batch(block, &data)
        .map_err(|e| bad(format!("record batch: {e}")))?
        .ok_or_else(|| bad("record batch block holds no batch".into()))?;
    if batch.num_rows() as u64 != expected_rows {
        return Err(bad(format!(
            "{} rows, manifest declares {expected_rows}",
            batch.num_rows()
        )));
    }
    for (i, col) in batch.columns().iter().enumerate() {
        if col.null_count() != 0 {
            return Err(bad(format!(
                "column {:?} has {} nulls",
                expected.field(i).name(),
                col.null_count()
            )));
        }
    }
    let col = |i: usize| batch.column(i).clone();
    // Invariant: the decoder built the batch against `expected`, so the downcasts match.
    let columns = ShardColumns {
        labels: downcast::<UInt32Array>(&col(0)),
        point_ids: downcast::<UInt64Array>(&col(1)),
        image_ids: downcast::<UInt32Array>(&col(2)),
        xs: downcast::<Float32Array>(&col(3)),
        ys: downcast::<Float32Array>(&col(4)),
        pixels: downcast::<FixedSizeBinaryArray>(&col(5)),
    };
    check_rows(&columns, first_label, labels).map_err(bad)?;
    Ok(columns)
}

fn downcast<T: Array + Clone + 'static>(array: &arrow_array::ArrayRef) -> T {
    array
        .as_any()
        .downcast_ref::<T>()
        .expect("column type fixed by the shard schema")
        .clone()
}

fn check_rows(c: &ShardColumns, first_label: u64, labels: u64) -> std::result::Result<(), String> {
    let end_label = first_label
        .checked_add(labels)
        .filter(|&e| e <= u64::from(u32::MAX) + 1)
        .ok_or_else(|| {
            format!(
                "first_label {first_label} + labels {labels}: beyond the u32 labels of format 1"
            )
        })?;
    let mut previous: Option<(u32, u32)> = None;
    let mut distinct = 0u64;
    for row in 0..c.len() {
        let key = (c.labels.value(row), c.image_ids.value(row));
        let label = u64::from(key.0);
        if label < first_label || label >= end_label {
            return Err(format!(
                "row {row}: label {label} outside the manifest's range {first_label}..{end_label}"
            ));
        }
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
        let (x, y) = (c.xs.value(row), c.ys.value(row));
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
