//! The footer of a canonical Parquet file (SPEC.md §4.0), read and checked before any page is
//! decoded: the schema against the table kind's columns, `num_rows` against the rows the
//! manifest declares, and every column chunk's byte range (contiguous, non-overlapping, inside
//! the file). Nothing here allocates more than a few words per column and per chunk, and the
//! footer's bytes are then compared with the canonical footer re-encoded from what was read.

use super::thrift::{Reader, BOOL_FALSE, BOOL_TRUE, STRUCT};
use super::write::{
    file_metadata, ChunkLayout, BOOLEAN, BYTE_ARRAY, DOUBLE, FLOAT, INT32, INT64, OPTIONAL,
    REPEATED, REQUIRED,
};
use super::{ColumnType, ROW_GROUP_ROWS};

/// The largest footer a reader accepts. A canonical footer takes about 50 bytes per column
/// chunk: 4,096 row groups (2^32 rows) of the widest table kind (15 columns) need 3 MiB.
pub const MAX_FOOTER_BYTES: usize = 16 << 20;

/// What a table's reader expects: the kind's columns, in order, and the rows the manifest
/// declares (when it declares them).
pub(crate) struct Expected<'e> {
    /// The table kind's columns; the file's schema starts with exactly these.
    pub(crate) columns: &'e [(&'e str, ColumnType)],
    /// `num_rows` must equal this.
    pub(crate) rows: Option<u64>,
}

/// One column chunk's place in the file and its level entries.
#[derive(Clone, Copy, Debug)]
pub(super) struct Chunk {
    /// File offset of the page header (= of the chunk).
    pub(super) offset: usize,
    /// Bytes of page header and page data.
    pub(super) size: usize,
    /// Level entries of the page (SPEC.md §4.0's `V`).
    pub(super) num_values: usize,
}

/// A footer that passed every check of this module.
pub(super) struct Footer<'a> {
    /// Every column of the schema: the expected ones first, then any appended ones.
    pub(super) columns: Vec<(&'a str, ColumnType)>,
    /// The table's rows.
    pub(super) rows: usize,
    /// Per row group, one chunk per column (`chunks[g * columns.len() + c]`).
    pub(super) chunks: Vec<Chunk>,
}

impl Footer<'_> {
    /// Rows of row group `g`.
    pub(super) fn group_rows(&self, g: usize) -> usize {
        (self.rows - g * ROW_GROUP_ROWS).min(ROW_GROUP_ROWS)
    }
}

/// Reads and checks the footer of `bytes` (a whole file whose magic numbers were checked).
pub(super) fn read<'a>(bytes: &'a [u8], expected: &Expected) -> Result<Footer<'a>, String> {
    let len = bytes.len();
    // Invariant: the caller checked len >= 12, so the 4 bytes before the trailing magic exist.
    let meta_len =
        u32::from_le_bytes(bytes[len - 8..len - 4].try_into().expect("4 bytes")) as usize;
    if meta_len > MAX_FOOTER_BYTES {
        return Err(format!(
            "footer length {meta_len} exceeds the reader limit of {MAX_FOOTER_BYTES} bytes"
        ));
    }
    let meta_start = (len - 8)
        .checked_sub(meta_len)
        .filter(|&s| s >= 4)
        .ok_or_else(|| format!("footer length {meta_len} exceeds the file ({len} bytes)"))?;
    let meta = &bytes[..len - 8];
    let mut r = Reader::new(meta, meta_start);
    let footer = parse(&mut r, expected).map_err(|e| format!("footer: {e}"))?;
    if r.pos() != len - 8 {
        return Err(format!(
            "footer: {} bytes after the metadata",
            len - 8 - r.pos()
        ));
    }
    check_chunk_ranges(&footer, meta_start)?;
    let layouts: Vec<ChunkLayout> = footer
        .chunks
        .iter()
        .map(|c| ChunkLayout {
            num_values: c.num_values,
            offset: c.offset,
            size: c.size,
        })
        .collect();
    let canonical = file_metadata(&footer.columns, footer.rows, &layouts);
    if canonical != bytes[meta_start..len - 8] {
        let at = crate::format::first_difference(&canonical, &bytes[meta_start..len - 8]);
        return Err(format!(
            "footer not in the canonical table layout of SPEC.md §4.0: first difference at footer byte {at} (file byte {})",
            meta_start + at
        ));
    }
    Ok(footer)
}

/// Chunks in file order must tile `[4, meta_start)` exactly: each starts where the previous
/// ended, so no two chunks share a byte and every byte of the file is accounted for once.
fn check_chunk_ranges(footer: &Footer, meta_start: usize) -> Result<(), String> {
    let mut next = 4usize;
    for (i, c) in footer.chunks.iter().enumerate() {
        let (g, col) = (i / footer.columns.len(), i % footer.columns.len());
        if c.offset != next {
            return Err(format!(
                "row group {g}, column {:?}: chunk at byte {}, expected {next} (chunks are contiguous, in schema order)",
                footer.columns[col].0, c.offset
            ));
        }
        next = c
            .offset
            .checked_add(c.size)
            .filter(|&end| end <= meta_start)
            .ok_or_else(|| {
                format!(
                    "row group {g}, column {:?}: chunk of {} bytes at {} runs into the footer at {meta_start}",
                    footer.columns[col].0, c.size, c.offset
                )
            })?;
    }
    if next != meta_start {
        return Err(format!(
            "{} bytes between the last column chunk and the footer",
            meta_start - next
        ));
    }
    Ok(())
}

fn parse<'a>(r: &mut Reader<'a>, expected: &Expected) -> Result<Footer<'a>, String> {
    r.begin()?;
    let mut columns = None;
    let mut rows = None;
    let mut chunks = None;
    while let Some((id, kind)) = r.field()? {
        match id {
            1 | 6 => skip_scalar(r, kind)?,
            2 => columns = Some(schema(r, kind, expected)?),
            3 => {
                let n = r.int(kind)?;
                rows = Some(check_rows(n, expected)?);
            }
            4 => {
                let cols: &Vec<(&str, ColumnType)> =
                    columns.as_ref().ok_or("row_groups before the schema")?;
                let rows = rows.ok_or("row_groups before num_rows")?;
                chunks = Some(row_groups(r, kind, rows, cols.len())?);
            }
            other => return Err(format!("field {other} is not in the canonical layout")),
        }
    }
    Ok(Footer {
        columns: columns.ok_or("no schema")?,
        rows: rows.ok_or("no num_rows")?,
        chunks: chunks.ok_or("no row_groups")?,
    })
}

fn check_rows(n: i64, expected: &Expected) -> Result<usize, String> {
    let rows = u64::try_from(n)
        .ok()
        .filter(|&v| v <= u64::from(u32::MAX))
        .ok_or_else(|| format!("num_rows {n}: must be 0 to 2^32 - 1"))?;
    if let Some(want) = expected.rows {
        if rows != want {
            return Err(format!("num_rows {rows}, the manifest declares {want}"));
        }
    }
    usize::try_from(rows).map_err(|_| format!("num_rows {rows} exceeds this platform"))
}

/// An integer or binary value read and dropped (its value is checked by the re-encoding).
fn skip_scalar(r: &mut Reader, kind: u8) -> Result<(), String> {
    match kind {
        super::thrift::BINARY => r.binary(kind).map(drop),
        BOOL_TRUE | BOOL_FALSE => Ok(()),
        _ => r.int(kind).map(drop),
    }
}

/// A struct whose fields are all integers, binaries or bools (dropped), or empty structs.
fn skip_flat_struct(r: &mut Reader) -> Result<(), String> {
    r.begin()?;
    while let Some((_, kind)) = r.field()? {
        if kind == STRUCT {
            skip_flat_struct(r)?;
        } else {
            skip_scalar(r, kind)?;
        }
    }
    Ok(())
}

/// One schema element's fields that decide a column's type.
#[derive(Default)]
struct Element<'a> {
    physical: Option<i64>,
    repetition: Option<i64>,
    name: Option<&'a [u8]>,
    children: Option<i64>,
    converted: Option<i64>,
}

fn element<'a>(r: &mut Reader<'a>) -> Result<Element<'a>, String> {
    r.begin()?;
    let mut e = Element::default();
    while let Some((id, kind)) = r.field()? {
        match id {
            1 => e.physical = Some(r.int(kind)?),
            3 => e.repetition = Some(r.int(kind)?),
            4 => e.name = Some(r.binary(kind)?),
            5 => e.children = Some(r.int(kind)?),
            6 => e.converted = Some(r.int(kind)?),
            // The logical type follows from the converted type; the re-encoding checks it.
            10 => {
                r.expect(kind, STRUCT, "logicalType")?;
                skip_flat_struct(r)?;
            }
            other => {
                return Err(format!(
                    "schema element field {other} is not in the canonical layout"
                ))
            }
        }
    }
    Ok(e)
}

/// The columns of the schema list, checked against the expected ones as they are read.
fn schema<'a>(
    r: &mut Reader<'a>,
    kind: u8,
    expected: &Expected,
) -> Result<Vec<(&'a str, ColumnType)>, String> {
    let (elem_kind, n) = r.list(kind)?;
    r.expect(elem_kind, STRUCT, "schema element")?;
    if n == 0 {
        return Err("empty schema".into());
    }
    let root = element(r)?;
    let want = root
        .children
        .and_then(|c| usize::try_from(c).ok())
        .ok_or("schema root without num_children")?;
    let mut columns: Vec<(&str, ColumnType)> = Vec::new();
    let mut read = 1;
    while columns.len() < want {
        if read >= n {
            return Err(format!(
                "schema: {want} columns declared, {} found",
                columns.len()
            ));
        }
        let e = element(r)?;
        let name = e
            .name
            .and_then(|b| std::str::from_utf8(b).ok())
            .ok_or_else(|| format!("schema element {read}: no UTF-8 name"))?;
        let ty = if e.children.is_some() {
            if read + 3 > n {
                return Err(format!(
                    "column {name:?}: a list group without its two elements"
                ));
            }
            list_type(&e, &element(r)?, &element(r)?, name)?;
            read += 3;
            ColumnType::ListFloat64
        } else {
            read += 1;
            leaf_type(&e, name)?
        };
        check_column(columns.len(), name, ty, &columns, expected)?;
        columns.push((name, ty));
    }
    if read != n {
        return Err(format!("schema: {} elements after the columns", n - read));
    }
    if columns.len() < expected.columns.len() {
        let (missing, _) = expected.columns[columns.len()];
        return Err(format!("missing column {missing:?}"));
    }
    Ok(columns)
}

/// Column `i` of the file: the kind's column `i` (same name and type) while there is one, after
/// that an appended column whose name is new.
fn check_column(
    i: usize,
    name: &str,
    ty: ColumnType,
    before: &[(&str, ColumnType)],
    expected: &Expected,
) -> Result<(), String> {
    let nullable = |t: ColumnType| if t.nullable() { " (nullable)" } else { "" };
    if let Some(&(want, want_ty)) = expected.columns.get(i) {
        if name != want {
            return Err(if expected.columns.iter().any(|(n, _)| *n == name) {
                format!("column {i} is {name:?}, expected {want:?} (the kind's columns come first, in order)")
            } else {
                format!("missing column {want:?} (column {i} is {name:?})")
            });
        }
        if ty != want_ty {
            return Err(format!(
                "column {name:?} has type {}{}, expected {}{}",
                ty.name(),
                nullable(ty),
                want_ty.name(),
                nullable(want_ty)
            ));
        }
    } else if before.iter().any(|(n, _)| *n == name) {
        return Err(format!("a second column named {name:?}"));
    }
    Ok(())
}

fn leaf_type(e: &Element, name: &str) -> Result<ColumnType, String> {
    let physical = e.physical.unwrap_or(-1);
    let repetition = e.repetition.unwrap_or(-1);
    let ty = match (physical, repetition, e.converted) {
        (p, REQUIRED_I, Some(0)) if p == BYTE_ARRAY as i64 => ColumnType::Utf8,
        (p, OPTIONAL_I, Some(0)) if p == BYTE_ARRAY as i64 => ColumnType::NullableUtf8,
        (p, REQUIRED_I, None) if p == BOOLEAN as i64 => ColumnType::Bool,
        (p, REQUIRED_I, Some(11)) if p == INT32 as i64 => ColumnType::UInt8,
        (p, REQUIRED_I, Some(13)) if p == INT32 as i64 => ColumnType::UInt32,
        (p, REQUIRED_I, None) if p == INT32 as i64 => ColumnType::Int32,
        (p, REQUIRED_I, Some(14)) if p == INT64 as i64 => ColumnType::UInt64,
        (p, REQUIRED_I, None) if p == FLOAT as i64 => ColumnType::Float32,
        (p, REQUIRED_I, None) if p == DOUBLE as i64 => ColumnType::Float64,
        _ => {
            return Err(format!(
                "column {name:?}: physical type {physical}, repetition {repetition}, converted type {:?} is not a column type of the format",
                e.converted
            ))
        }
    };
    Ok(ty)
}

const REQUIRED_I: i64 = REQUIRED as i64;
const OPTIONAL_I: i64 = OPTIONAL as i64;

/// `required group <name> (LIST) { repeated group list { optional double item } }`.
fn list_type(group: &Element, list: &Element, item: &Element, name: &str) -> Result<(), String> {
    let shape = group.repetition == Some(REQUIRED_I)
        && group.children == Some(1)
        && list.repetition == Some(i64::from(REPEATED))
        && list.children == Some(1)
        && item.physical == Some(i64::from(DOUBLE))
        && item.repetition == Some(OPTIONAL_I)
        && item.children.is_none();
    if shape {
        Ok(())
    } else {
        Err(format!(
            "column {name:?}: a group that is not the format's list<float64> shape"
        ))
    }
}

/// The row groups: exactly the canonical count for `rows`, each with one chunk per column.
fn row_groups(r: &mut Reader, kind: u8, rows: usize, columns: usize) -> Result<Vec<Chunk>, String> {
    let (elem_kind, n) = r.list(kind)?;
    r.expect(elem_kind, STRUCT, "row group")?;
    let want = rows.div_ceil(ROW_GROUP_ROWS);
    if n != want {
        return Err(format!(
            "{n} row groups for {rows} rows (the layout has {want}: 2^20 rows each, the last holds the rest)"
        ));
    }
    // Bounded: `want` ≤ 4096 groups, and each chunk takes more footer bytes than a `Chunk`
    // needs words (the list header's count was checked against the bytes left).
    let mut chunks = Vec::with_capacity(want.saturating_mul(columns).min(r.remaining()));
    for g in 0..n {
        r.begin()?;
        let mut seen = false;
        while let Some((id, kind)) = r.field()? {
            match id {
                1 => {
                    let (elem_kind, count) = r.list(kind)?;
                    r.expect(elem_kind, STRUCT, "column chunk")?;
                    if count != columns {
                        return Err(format!(
                            "row group {g}: {count} column chunks for {columns} columns"
                        ));
                    }
                    for _ in 0..count {
                        chunks.push(chunk(r)?);
                    }
                    seen = true;
                }
                2 | 3 => drop(r.int(kind)?),
                other => {
                    return Err(format!(
                        "row group field {other} is not in the canonical layout"
                    ))
                }
            }
        }
        if !seen {
            return Err(format!("row group {g} without columns"));
        }
    }
    Ok(chunks)
}

fn chunk(r: &mut Reader) -> Result<Chunk, String> {
    r.begin()?;
    let mut out = None;
    while let Some((id, kind)) = r.field()? {
        match id {
            2 => drop(r.int(kind)?),
            3 => {
                r.expect(kind, STRUCT, "column metadata")?;
                out = Some(column_meta(r)?);
            }
            other => {
                return Err(format!(
                    "column chunk field {other} is not in the canonical layout"
                ))
            }
        }
    }
    out.ok_or_else(|| "a column chunk without metadata".to_string())
}

fn column_meta(r: &mut Reader) -> Result<Chunk, String> {
    r.begin()?;
    let (mut num_values, mut size, mut offset) = (None, None, None);
    let to_usize = |v: i64, what: &str| {
        usize::try_from(v).map_err(|_| format!("column chunk {what} {v}: must be >= 0"))
    };
    while let Some((id, kind)) = r.field()? {
        match id {
            1 | 4 | 6 => drop(r.int(kind)?),
            2 | 3 => {
                let (elem_kind, n) = r.list(kind)?;
                for _ in 0..n {
                    skip_scalar(r, elem_kind)?;
                }
            }
            5 => num_values = Some(to_usize(r.int(kind)?, "num_values")?),
            7 => size = Some(to_usize(r.int(kind)?, "total_compressed_size")?),
            9 => offset = Some(to_usize(r.int(kind)?, "data_page_offset")?),
            other => {
                return Err(format!(
                    "column metadata field {other} is not in the canonical layout"
                ))
            }
        }
    }
    Ok(Chunk {
        num_values: num_values.ok_or("column metadata without num_values")?,
        size: size.ok_or("column metadata without total_compressed_size")?,
        offset: offset.ok_or("column metadata without data_page_offset")?,
    })
}
