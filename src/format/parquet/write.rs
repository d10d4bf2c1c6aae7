//! The canonical Parquet writer (SPEC.md §4.0).

use super::thrift::{Writer, BINARY, I32, STRUCT};
use super::{Column, ColumnType, Table, ROW_GROUP_ROWS};

// Parquet enum values (parquet.thrift).
pub(super) const BOOLEAN: i32 = 0;
pub(super) const INT32: i32 = 1;
pub(super) const INT64: i32 = 2;
pub(super) const FLOAT: i32 = 4;
pub(super) const DOUBLE: i32 = 5;
pub(super) const BYTE_ARRAY: i32 = 6;
pub(super) const REQUIRED: i32 = 0;
pub(super) const OPTIONAL: i32 = 1;
pub(super) const REPEATED: i32 = 2;
const PLAIN: i32 = 0;
const RLE: i32 = 3;
const CONVERTED_UTF8: i32 = 0;
const CONVERTED_LIST: i32 = 3;
const CONVERTED_UINT_8: i32 = 11;
const CONVERTED_UINT_32: i32 = 13;
const CONVERTED_UINT_64: i32 = 14;

/// How a column type is stored: physical type, repetition and annotations of its leaf.
pub(super) struct Leaf {
    pub(super) physical: i32,
    pub(super) repetition: i32,
    /// `(converted_type, logical type)`, where the logical type is STRING (`None`) or
    /// INTEGER(bit width, unsigned) (`Some(width)`).
    annotation: Option<(i32, Option<i8>)>,
}

pub(super) fn leaf(ty: ColumnType) -> Leaf {
    let plain = |physical| Leaf {
        physical,
        repetition: REQUIRED,
        annotation: None,
    };
    let unsigned = |physical, converted, width| Leaf {
        physical,
        repetition: REQUIRED,
        annotation: Some((converted, Some(width))),
    };
    let utf8 = |repetition| Leaf {
        physical: BYTE_ARRAY,
        repetition,
        annotation: Some((CONVERTED_UTF8, None)),
    };
    match ty {
        ColumnType::Utf8 => utf8(REQUIRED),
        ColumnType::NullableUtf8 => utf8(OPTIONAL),
        ColumnType::Bool => plain(BOOLEAN),
        ColumnType::UInt8 => unsigned(INT32, CONVERTED_UINT_8, 8),
        ColumnType::UInt32 => unsigned(INT32, CONVERTED_UINT_32, 32),
        ColumnType::Int32 => plain(INT32),
        ColumnType::UInt64 => unsigned(INT64, CONVERTED_UINT_64, 64),
        ColumnType::Float32 => plain(FLOAT),
        ColumnType::Float64 => plain(DOUBLE),
        ColumnType::ListFloat64 => Leaf {
            physical: DOUBLE,
            repetition: OPTIONAL,
            annotation: None,
        },
    }
}

/// Encodes `table` in the canonical layout. Fails only when a page would exceed Parquet's i32
/// sizes or the columns differ in length.
pub(crate) fn encode(table: &Table) -> Result<Vec<u8>, String> {
    let rows = table.rows();
    if let Some((name, c)) = table.columns.iter().find(|(_, c)| c.len() != rows) {
        return Err(format!(
            "column {name:?} has {} rows, expected {rows}",
            c.len()
        ));
    }
    let mut out = Vec::new();
    out.extend_from_slice(b"PAR1");
    let mut chunks = Vec::new();
    for start in (0..rows).step_by(ROW_GROUP_ROWS) {
        let end = (start + ROW_GROUP_ROWS).min(rows);
        for (name, column) in &table.columns {
            chunks.push(write_chunk(&mut out, name, column, start..end)?);
        }
    }
    let schema: Vec<(&str, ColumnType)> = table
        .columns
        .iter()
        .map(|(n, c)| (n.as_str(), c.column_type()))
        .collect();
    let meta = file_metadata(&schema, rows, &chunks);
    let len = u32::try_from(meta.len()).map_err(|_| "footer beyond 4 GiB".to_string())?;
    out.extend_from_slice(&meta);
    out.extend_from_slice(&len.to_le_bytes());
    out.extend_from_slice(b"PAR1");
    Ok(out)
}

/// What the footer records of one column chunk beyond its column's name and type.
#[derive(Clone, Copy, Debug)]
pub(super) struct ChunkLayout {
    /// Level entries (SPEC.md §4.0's `V`).
    pub(super) num_values: usize,
    /// File offset of the page header.
    pub(super) offset: usize,
    /// Bytes of page header and page data.
    pub(super) size: usize,
}

/// The canonical page header of a data page of `size` bytes holding `num_values` level entries.
/// Fails when a number exceeds Parquet's i32 fields.
pub(super) fn page_header(size: usize, num_values: usize) -> Result<Vec<u8>, String> {
    let size = i32::try_from(size).map_err(|_| format!("a page of {size} bytes exceeds i32"))?;
    let num_values = i32::try_from(num_values)
        .map_err(|_| format!("a page of {num_values} values exceeds i32"))?;
    let mut header = Writer::default();
    header.begin();
    header.i32(1, 0); // DATA_PAGE
    header.i32(2, size);
    header.i32(3, size);
    header.struct_field(5);
    header.i32(1, num_values);
    header.i32(2, PLAIN);
    header.i32(3, RLE);
    header.i32(4, RLE);
    header.end();
    header.end();
    Ok(header.out)
}

fn write_chunk(
    out: &mut Vec<u8>,
    name: &str,
    column: &Column,
    rows: std::ops::Range<usize>,
) -> Result<ChunkLayout, String> {
    let (num_values, data) = page_data(column, rows);
    let header =
        page_header(data.len(), num_values).map_err(|e| format!("column {name:?}: {e}"))?;
    let offset = out.len();
    out.extend_from_slice(&header);
    out.extend_from_slice(&data);
    Ok(ChunkLayout {
        num_values,
        offset,
        size: header.len() + data.len(),
    })
}

/// The levels and PLAIN values of `rows` of a column: (number of level entries, bytes).
fn page_data(column: &Column, rows: std::ops::Range<usize>) -> (usize, Vec<u8>) {
    let n = rows.len();
    // Exact for fixed-width columns; an estimate (4 bytes a row) for strings and lists.
    let capacity = match column.column_type() {
        ColumnType::Bool => n.div_ceil(8),
        ColumnType::UInt64 | ColumnType::Float64 => n.saturating_mul(8),
        _ => n.saturating_mul(4),
    };
    let mut out = Vec::with_capacity(capacity);
    match column {
        Column::Utf8(v) => rows.for_each(|i| byte_array(&mut out, &v[i])),
        Column::NullableUtf8(v) => {
            let v = &v[rows];
            let defs: Vec<u8> = v.iter().map(|s| u8::from(s.is_some())).collect();
            levels(&mut out, &defs);
            v.iter().flatten().for_each(|s| byte_array(&mut out, s));
        }
        Column::Bool(v) => {
            let mut bytes = vec![0u8; n.div_ceil(8)];
            for (i, _) in v[rows].iter().enumerate().filter(|(_, b)| **b) {
                bytes[i / 8] |= 1 << (i % 8);
            }
            out.extend_from_slice(&bytes);
        }
        Column::UInt8(v) => v[rows]
            .iter()
            .for_each(|&x| out.extend(u32::from(x).to_le_bytes())),
        Column::UInt32(v) => v[rows].iter().for_each(|x| out.extend(x.to_le_bytes())),
        Column::Int32(v) => v[rows].iter().for_each(|x| out.extend(x.to_le_bytes())),
        Column::UInt64(v) => v[rows].iter().for_each(|x| out.extend(x.to_le_bytes())),
        Column::Float32(v) => v[rows].iter().for_each(|x| out.extend(x.to_le_bytes())),
        Column::Float64(v) => v[rows].iter().for_each(|x| out.extend(x.to_le_bytes())),
        Column::ListFloat64(v) => {
            let lists = &v[rows];
            let (mut reps, mut defs) = (Vec::new(), Vec::new());
            for list in lists {
                if list.is_empty() {
                    reps.push(0);
                    defs.push(0);
                }
                for i in 0..list.len() {
                    reps.push(u8::from(i > 0));
                    defs.push(2);
                }
            }
            levels(&mut out, &reps);
            levels(&mut out, &defs);
            lists
                .iter()
                .flatten()
                .for_each(|x| out.extend(x.to_le_bytes()));
            return (reps.len(), out);
        }
    }
    (n, out)
}

fn byte_array(out: &mut Vec<u8>, s: &str) {
    // Invariant: strings of the format are bounded far below 4 GiB by the page size check.
    out.extend((s.len() as u32).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

/// Levels as a 4-byte length and maximal RLE runs (`varint(run << 1)`, then the level in one
/// byte: every level of the format fits 8 bits).
fn levels(out: &mut Vec<u8>, values: &[u8]) {
    let mut w = Writer::default();
    let mut i = 0;
    while i < values.len() {
        let run = values[i..].iter().take_while(|&&v| v == values[i]).count();
        w.varint((run as u64) << 1);
        w.out.push(values[i]);
        i += run;
    }
    out.extend((w.out.len() as u32).to_le_bytes());
    out.extend_from_slice(&w.out);
}

/// The canonical FileMetaData of a table with `columns`, `rows` rows and `chunks` (per row
/// group, one per column, in schema order).
pub(super) fn file_metadata(
    columns: &[(&str, ColumnType)],
    rows: usize,
    chunks: &[ChunkLayout],
) -> Vec<u8> {
    let mut w = Writer::default();
    w.begin();
    w.i32(1, 1);
    let elements: usize = columns
        .iter()
        .map(|(_, ty)| if *ty == ColumnType::ListFloat64 { 3 } else { 1 })
        .sum();
    w.list_field(2, STRUCT, elements + 1);
    w.begin();
    w.binary(4, b"schema");
    w.i32(5, columns.len() as i32);
    w.end();
    for (name, ty) in columns {
        schema_elements(&mut w, name, *ty);
    }
    w.i64(3, rows as i64);
    let groups: Vec<&[ChunkLayout]> = if columns.is_empty() {
        Vec::new()
    } else {
        chunks.chunks(columns.len()).collect()
    };
    w.list_field(4, STRUCT, groups.len());
    for (g, group) in groups.iter().enumerate() {
        let group_rows = (rows - g * ROW_GROUP_ROWS).min(ROW_GROUP_ROWS);
        w.begin();
        w.list_field(1, STRUCT, group.len());
        for (c, (name, ty)) in group.iter().zip(columns) {
            column_chunk(&mut w, c, name, *ty);
        }
        w.i64(2, group.iter().map(|c| c.size as i64).sum());
        w.i64(3, group_rows as i64);
        w.end();
    }
    w.binary(6, b"porepatch");
    w.end();
    w.out
}

fn schema_elements(w: &mut Writer, name: &str, ty: ColumnType) {
    let leaf = leaf(ty);
    if ty == ColumnType::ListFloat64 {
        w.begin();
        w.i32(3, REQUIRED);
        w.binary(4, name.as_bytes());
        w.i32(5, 1);
        w.i32(6, CONVERTED_LIST);
        w.struct_field(10);
        w.struct_field(3);
        w.end();
        w.end();
        w.end();
        w.begin();
        w.i32(3, REPEATED);
        w.binary(4, b"list");
        w.i32(5, 1);
        w.end();
    }
    w.begin();
    w.i32(1, leaf.physical);
    w.i32(3, leaf.repetition);
    w.binary(
        4,
        if ty == ColumnType::ListFloat64 {
            b"item"
        } else {
            name.as_bytes()
        },
    );
    if let Some((converted, logical)) = leaf.annotation {
        w.i32(6, converted);
        w.struct_field(10);
        match logical {
            None => {
                w.struct_field(1);
                w.end();
            }
            Some(width) => {
                w.struct_field(10);
                w.byte(1, width);
                w.bool(2, false);
                w.end();
            }
        }
        w.end();
    }
    w.end();
}

fn column_chunk(w: &mut Writer, c: &ChunkLayout, name: &str, ty: ColumnType) {
    let leaf = leaf(ty);
    w.begin();
    w.i64(2, 0);
    w.struct_field(3);
    w.i32(1, leaf.physical);
    let encodings: &[i32] = if leaf.repetition != REQUIRED {
        &[PLAIN, RLE]
    } else {
        &[PLAIN]
    };
    w.list_field(2, I32, encodings.len());
    encodings.iter().for_each(|&e| w.elem_i32(e));
    let path: &[&[u8]] = if ty == ColumnType::ListFloat64 {
        &[name.as_bytes(), b"list", b"item"]
    } else {
        &[name.as_bytes()]
    };
    w.list_field(3, BINARY, path.len());
    path.iter().for_each(|p| w.elem_binary(p));
    w.i32(4, 0); // UNCOMPRESSED
    w.i64(5, c.num_values as i64);
    w.i64(6, c.size as i64);
    w.i64(7, c.size as i64);
    w.i64(9, c.offset as i64);
    w.end();
    w.end();
}
