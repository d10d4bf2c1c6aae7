//! The strict reader of canonical Parquet (SPEC.md §4.0): decodes what the layout allows, then
//! re-encodes the values and requires the same bytes, so a table is accepted only in the one
//! layout whose bytes (and so whose id) every writer reproduces.

use super::thrift::{read_struct, Value};
use super::write::{
    encode_with_capacity, BOOLEAN, BYTE_ARRAY, DOUBLE, FLOAT, INT32, INT64, OPTIONAL, REPEATED,
    REQUIRED,
};
use super::{Column, ColumnType, Table, ROW_GROUP_ROWS};

/// Decodes a canonical Parquet file. The error says which part broke which rule.
pub(crate) fn decode(bytes: &[u8]) -> Result<Table, String> {
    let len = bytes.len();
    if len < 12 || &bytes[..4] != b"PAR1" || &bytes[len - 4..] != b"PAR1" {
        return Err(format!(
            "{len} bytes without PAR1 at both ends: not a Parquet file (truncated?)"
        ));
    }
    // Invariant: len >= 12, so the 4 bytes before the trailing magic exist.
    let meta_len = u32::from_le_bytes(bytes[len - 8..len - 4].try_into().expect("4 bytes"));
    let meta_start = (len - 8)
        .checked_sub(meta_len as usize)
        .filter(|&s| s >= 4)
        .ok_or_else(|| format!("footer length {meta_len} exceeds the file ({len} bytes)"))?;
    let mut pos = meta_start;
    let meta = read_struct(&bytes[..len - 8], &mut pos).map_err(|e| format!("footer: {e}"))?;
    if pos != len - 8 {
        return Err(format!(
            "footer: {} bytes after the metadata",
            len - 8 - pos
        ));
    }
    let schema = columns_of(&meta)?;
    let total_rows = nonneg(meta.int(3), "num_rows")?;
    if total_rows > u64::from(u32::MAX) {
        return Err(format!("num_rows {total_rows} exceeds 2^32 - 1"));
    }
    let mut columns: Vec<Column> = schema.iter().map(|(_, ty)| Column::empty(*ty)).collect();
    let groups = meta.list(4).ok_or("footer: no row_groups list")?;
    let mut rows_seen = 0u64;
    for (g, group) in groups.iter().enumerate() {
        let rows = nonneg(group.int(3), "row group num_rows")?;
        if rows == 0 || rows > ROW_GROUP_ROWS as u64 {
            return Err(format!("row group {g}: {rows} rows (1 to 2^20 allowed)"));
        }
        rows_seen += rows;
        let chunks = group.list(1).ok_or("row group without columns")?;
        if chunks.len() != schema.len() {
            return Err(format!(
                "row group {g}: {} column chunks for {} columns",
                chunks.len(),
                schema.len()
            ));
        }
        for (c, chunk) in chunks.iter().enumerate() {
            let (name, ty) = &schema[c];
            read_chunk(bytes, chunk, *ty, rows as usize, &mut columns[c])
                .map_err(|e| format!("row group {g}, column {name:?}: {e}"))?;
        }
    }
    if rows_seen != total_rows {
        return Err(format!(
            "row groups hold {rows_seen} rows, num_rows says {total_rows}"
        ));
    }
    let table = Table {
        columns: schema.into_iter().map(|(n, _)| n).zip(columns).collect(),
    };
    check_canonical(bytes, &table)?;
    Ok(table)
}

fn nonneg(v: Option<i64>, what: &str) -> Result<u64, String> {
    v.and_then(|v| u64::try_from(v).ok())
        .ok_or_else(|| format!("{what} missing or negative"))
}

fn check_canonical(bytes: &[u8], table: &Table) -> Result<(), String> {
    let canonical = encode_with_capacity(table, bytes.len())?;
    if canonical != bytes {
        let at = crate::format::first_difference(&canonical, bytes);
        return Err(format!(
            "not in the canonical table layout of SPEC.md §4.0: re-encoding its values gives {} bytes, first differing at byte {at} of {}",
            canonical.len(),
            bytes.len()
        ));
    }
    Ok(())
}

/// The top-level columns of the schema with their types.
fn columns_of(meta: &Value) -> Result<Vec<(String, ColumnType)>, String> {
    let elements = meta.list(2).ok_or("footer: no schema")?;
    let root = elements.first().ok_or("footer: empty schema")?;
    let n = nonneg(root.int(5), "schema root num_children")? as usize;
    let mut out = Vec::new();
    let mut i = 1;
    while out.len() < n {
        let e = elements
            .get(i)
            .ok_or_else(|| format!("schema: {n} columns declared, {} found", out.len()))?;
        let name = e
            .binary(4)
            .and_then(|b| std::str::from_utf8(b).ok())
            .ok_or_else(|| format!("schema element {i}: no UTF-8 name"))?
            .to_string();
        let (ty, used) = if e.field(5).is_some() {
            (list_type(&elements[i..], &name)?, 3)
        } else {
            (leaf_type(e, &name)?, 1)
        };
        out.push((name, ty));
        i += used;
    }
    if i != elements.len() {
        return Err(format!(
            "schema: {} elements after the columns",
            elements.len() - i
        ));
    }
    Ok(out)
}

fn leaf_type(e: &Value, name: &str) -> Result<ColumnType, String> {
    let physical = e.int(1).unwrap_or(-1);
    let repetition = e.int(3).unwrap_or(-1);
    let converted = e.int(6);
    let ty = match (physical as i32, repetition as i32, converted) {
        (BYTE_ARRAY, REQUIRED, Some(0)) => ColumnType::Utf8,
        (BYTE_ARRAY, OPTIONAL, Some(0)) => ColumnType::NullableUtf8,
        (BOOLEAN, REQUIRED, None) => ColumnType::Bool,
        (INT32, REQUIRED, Some(11)) => ColumnType::UInt8,
        (INT32, REQUIRED, Some(13)) => ColumnType::UInt32,
        (INT32, REQUIRED, None) => ColumnType::Int32,
        (INT64, REQUIRED, Some(14)) => ColumnType::UInt64,
        (FLOAT, REQUIRED, None) => ColumnType::Float32,
        (DOUBLE, REQUIRED, None) => ColumnType::Float64,
        _ => {
            return Err(format!(
                "column {name:?}: physical type {physical}, repetition {repetition}, converted type {converted:?} is not a column type of the format"
            ))
        }
    };
    Ok(ty)
}

/// `required group <name> (LIST) { repeated group list { optional double item } }`.
fn list_type(elements: &[Value], name: &str) -> Result<ColumnType, String> {
    let shape = elements.len() >= 3
        && elements[0].int(3) == Some(i64::from(REQUIRED))
        && elements[0].int(5) == Some(1)
        && elements[1].int(3) == Some(i64::from(REPEATED))
        && elements[1].int(5) == Some(1)
        && elements[2].int(1) == Some(i64::from(DOUBLE))
        && elements[2].int(3) == Some(i64::from(OPTIONAL))
        && elements[2].field(5).is_none();
    if !shape {
        return Err(format!(
            "column {name:?}: a group that is not the format's list<float64> shape"
        ));
    }
    Ok(ColumnType::ListFloat64)
}

fn read_chunk(
    bytes: &[u8],
    chunk: &Value,
    ty: ColumnType,
    rows: usize,
    column: &mut Column,
) -> Result<(), String> {
    let meta = chunk.field(3).ok_or("no column metadata")?;
    let offset = nonneg(meta.int(9), "data_page_offset")? as usize;
    let mut pos = offset;
    let header = read_struct(bytes, &mut pos).map_err(|e| format!("page header: {e}"))?;
    let page_size = nonneg(header.int(3), "compressed_page_size")? as usize;
    let data = pos
        .checked_add(page_size)
        .and_then(|end| bytes.get(pos..end))
        .ok_or_else(|| format!("page of {page_size} bytes at {pos} runs past the file"))?;
    let data_header = header.field(5).ok_or("not a v1 data page")?;
    let entries = nonneg(data_header.int(1), "page num_values")? as usize;
    // Bound the decoded entries before allocating: one per row, plus one per 8-byte list item.
    let bound = rows
        + if ty == ColumnType::ListFloat64 {
            data.len() / 8
        } else {
            0
        };
    if entries > bound || (ty != ColumnType::ListFloat64 && entries != rows) {
        return Err(format!("{entries} values in a page of {rows} rows"));
    }
    Page { data, pos: 0 }.decode(ty, rows, entries, column)
}

/// A cursor over one page's bytes.
struct Page<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Page<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.data.len())
            .ok_or_else(|| {
                format!(
                    "page: {n} bytes needed at byte {}, {} left",
                    self.pos,
                    self.data.len() - self.pos
                )
            })?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn u32(&mut self) -> Result<u32, String> {
        // Invariant: `take(4)` returns 4 bytes.
        Ok(u32::from_le_bytes(
            self.take(4)?.try_into().expect("4 bytes"),
        ))
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], String> {
        // Invariant: `take(N)` returns N bytes.
        Ok(self.take(N)?.try_into().expect("N bytes"))
    }

    /// `n` levels: a 4-byte length, then RLE runs (bit-packed runs are not canonical).
    fn levels(&mut self, n: usize) -> Result<Vec<u8>, String> {
        let len = self.u32()? as usize;
        let mut runs = Page {
            data: self.take(len)?,
            pos: 0,
        };
        let mut out = Vec::with_capacity(n);
        while runs.pos < runs.data.len() {
            let header = runs.varint()?;
            if header & 1 == 1 {
                return Err("bit-packed levels (the format writes RLE runs only)".into());
            }
            let run = usize::try_from(header >> 1).unwrap_or(usize::MAX);
            if run == 0 || run > n - out.len() {
                return Err(format!(
                    "a level run of {run} with {} levels left",
                    n - out.len()
                ));
            }
            let level = runs.take(1)?[0];
            out.resize(out.len() + run, level);
        }
        if out.len() != n {
            return Err(format!("{} levels, expected {n}", out.len()));
        }
        Ok(out)
    }

    fn varint(&mut self) -> Result<u64, String> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let b = self.take(1)?[0];
            v |= u64::from(b & 0x7F) << shift;
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err("a varint longer than 64 bits".into())
    }

    fn str(&mut self) -> Result<&'a str, String> {
        let n = self.u32()? as usize;
        let raw = self.take(n)?;
        std::str::from_utf8(raw).map_err(|_| "a string that is not UTF-8".to_string())
    }

    fn decode(
        mut self,
        ty: ColumnType,
        rows: usize,
        entries: usize,
        column: &mut Column,
    ) -> Result<(), String> {
        // Appends `rows` little-endian values of `$n` bytes, converted by `$from`, to `$v`:
        // one bounds check for the whole run, then a loop the compiler vectorizes.
        macro_rules! fixed {
            ($v:expr, $n:literal, $from:expr) => {{
                let bytes = self.take(rows.checked_mul($n).ok_or("page too large")?)?;
                $v.reserve(rows);
                // Invariant: `chunks_exact($n)` yields slices of exactly $n bytes.
                $v.extend(
                    bytes
                        .chunks_exact($n)
                        .map(|c| $from(c.try_into().expect("n bytes"))),
                );
            }};
        }
        match column {
            Column::Utf8(v) => {
                // Each value takes at least its 4-byte length: the page bounds the count.
                v.reserve(rows.min(self.data.len() / 4), self.data.len());
                for _ in 0..rows {
                    v.push(self.str()?);
                }
            }
            Column::NullableUtf8(v) => {
                for def in self.levels(rows)? {
                    v.push(match def {
                        0 => None,
                        1 => Some(self.str()?.to_string()),
                        d => return Err(format!("definition level {d} > 1")),
                    });
                }
            }
            Column::Bool(v) => {
                let bits = self.take(rows.div_ceil(8))?;
                v.extend((0..rows).map(|i| bits[i / 8] >> (i % 8) & 1 == 1));
            }
            Column::UInt8(v) => {
                // Stored as INT32: every value must fit 8 bits.
                let bytes = self.take(rows.checked_mul(4).ok_or("page too large")?)?;
                if let Some(c) = bytes.chunks_exact(4).find(|c| c[1..] != [0, 0, 0]) {
                    // Invariant: `chunks_exact(4)` yields slices of exactly 4 bytes.
                    let x = u32::from_le_bytes(c.try_into().expect("4 bytes"));
                    return Err(format!("uint8 value {x} exceeds 255"));
                }
                v.extend(bytes.chunks_exact(4).map(|c| c[0]));
            }
            Column::UInt32(v) => fixed!(v, 4, u32::from_le_bytes),
            Column::Int32(v) => fixed!(v, 4, i32::from_le_bytes),
            Column::UInt64(v) => fixed!(v, 8, u64::from_le_bytes),
            Column::Float32(v) => fixed!(v, 4, f32::from_le_bytes),
            Column::Float64(v) => fixed!(v, 8, f64::from_le_bytes),
            Column::ListFloat64(v) => self.lists(rows, entries, v)?,
        }
        if self.pos != self.data.len() {
            return Err(format!(
                "{} bytes after the {} values",
                self.data.len() - self.pos,
                ty.name()
            ));
        }
        Ok(())
    }

    fn lists(&mut self, rows: usize, entries: usize, v: &mut Vec<Vec<f64>>) -> Result<(), String> {
        let reps = self.levels(entries)?;
        let defs = self.levels(entries)?;
        let start = v.len();
        for (i, (&rep, &def)) in reps.iter().zip(&defs).enumerate() {
            match (rep, def) {
                (0, 0) => v.push(Vec::new()),
                (0, 2) => v.push(vec![f64::from_le_bytes(self.array()?)]),
                (1, 2) if v.len() > start && !v[v.len() - 1].is_empty() => {
                    let x = f64::from_le_bytes(self.array()?);
                    // Invariant: the guard checked that a non-empty list is open.
                    v.last_mut().expect("open list").push(x);
                }
                _ => return Err(format!("level entry {i}: repetition {rep}, definition {def} (null items and nested lists are not allowed)")),
            }
        }
        if v.len() - start != rows {
            return Err(format!("{} lists, expected {rows}", v.len() - start));
        }
        Ok(())
    }
}
