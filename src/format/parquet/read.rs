//! The strict reader of canonical Parquet (SPEC.md §4.0). It accepts a table only in the one
//! layout whose bytes (and so whose id) every writer reproduces, and its memory is bounded by
//! the bytes it verified:
//!
//! 1. the footer is read and checked whole before any page is decoded ([`super::footer`]): the
//!    kind's columns first, in order, no name twice, `num_rows` as the manifest declares,
//!    chunks tiling the file, and the footer's bytes equal to its canonical re-encoding;
//! 2. every page header is compared with its canonical encoding and every page's size is
//!    checked against its rows (a fixed-width column's page is exactly rows × width bytes, so
//!    the rows are bounded by the file's bytes before anything is allocated for them);
//! 3. the pages of the kind's columns are decoded, each checked for the canonical form as it
//!    is read (maximal RLE runs, minimal varints, zero padding, nothing after the values);
//!    appended columns get the same checks and are never decoded into memory.

use super::footer::{self, Expected, Footer};
use super::write::page_header;
use super::{Column, ColumnType, Table};

/// Decodes the kind's columns of a canonical Parquet file. The error says which part broke
/// which rule.
pub(crate) fn decode(bytes: &[u8], expected: &Expected) -> Result<Table, String> {
    let len = bytes.len();
    if len < 12 || &bytes[..4] != b"PAR1" || &bytes[len - 4..] != b"PAR1" {
        return Err(format!(
            "{len} bytes without PAR1 at both ends: not a Parquet file (truncated?)"
        ));
    }
    let footer = footer::read(bytes, expected)?;
    let pages = pages(bytes, &footer)?;
    let width = footer.columns.len();
    let mut columns: Vec<Column> = expected
        .columns
        .iter()
        .map(|(_, ty)| Column::with_capacity(*ty, footer.rows))
        .collect();
    for (i, (data, chunk)) in pages.iter().zip(&footer.chunks).enumerate() {
        let (g, c) = (i / width, i % width);
        let (name, ty) = footer.columns[c];
        Page { data, pos: 0 }
            .decode(
                ty,
                footer.group_rows(g),
                chunk.num_values,
                columns.get_mut(c),
            )
            .map_err(|e| format!("row group {g}, column {name:?}: {e}"))?;
    }
    Ok(Table {
        columns: expected
            .columns
            .iter()
            .map(|(n, _)| n.to_string())
            .zip(columns)
            .collect(),
    })
}

/// The page data of every chunk, after checking each page header is canonical and each page's
/// size fits its rows.
fn pages<'a>(bytes: &'a [u8], footer: &Footer) -> Result<Vec<&'a [u8]>, String> {
    let width = footer.columns.len();
    footer
        .chunks
        .iter()
        .enumerate()
        .map(|(i, chunk)| {
            let (g, c) = (i / width, i % width);
            let (name, ty) = footer.columns[c];
            // Invariant: footer::read checked every chunk lies inside the file.
            let chunk_bytes = &bytes[chunk.offset..chunk.offset + chunk.size];
            page(chunk_bytes, ty, footer.group_rows(g), chunk.num_values)
                .map_err(|e| format!("row group {g}, column {name:?}: {e}"))
        })
        .collect()
}

/// The data of the one page a chunk holds: its header must be the canonical header of the
/// rest of the chunk, and the data's size must fit `rows` values of `ty`.
fn page(chunk: &[u8], ty: ColumnType, rows: usize, entries: usize) -> Result<&[u8], String> {
    // A canonical header is at most 34 bytes (six varints); search the few lengths it can have.
    let fits = (1..=40.min(chunk.len())).find_map(|header_len| {
        let header = page_header(chunk.len() - header_len, entries).ok()?;
        (header.len() == header_len && chunk[..header_len] == header[..]).then_some(header_len)
    });
    let header_len = fits.ok_or_else(|| {
        format!(
            "the page header is not the canonical header of a {}-byte chunk holding {entries} values (the canonical table layout of SPEC.md §4.0)",
            chunk.len()
        )
    })?;
    let data = &chunk[header_len..];
    check_size(ty, rows, entries, data.len())?;
    Ok(data)
}

/// A fixed-width column's page is exactly its values; other columns need at least their
/// levels' or lengths' bytes. Checked before any value is decoded.
fn check_size(ty: ColumnType, rows: usize, entries: usize, len: usize) -> Result<(), String> {
    let exact = match ty {
        ColumnType::Bool => Some(rows.div_ceil(8)),
        ColumnType::UInt8 | ColumnType::UInt32 | ColumnType::Int32 | ColumnType::Float32 => {
            rows.checked_mul(4)
        }
        ColumnType::UInt64 | ColumnType::Float64 => rows.checked_mul(8),
        ColumnType::Utf8 | ColumnType::NullableUtf8 | ColumnType::ListFloat64 => None,
    };
    if let Some(want) = exact {
        if len != want {
            return Err(format!(
                "a page of {len} bytes for {rows} {} values ({want} bytes)",
                ty.name()
            ));
        }
    }
    let min = match ty {
        ColumnType::Utf8 => rows.saturating_mul(4),
        _ => 0,
    };
    let entries_ok = match ty {
        // One entry per row, plus one per 8-byte item.
        ColumnType::ListFloat64 => entries >= rows && entries - rows <= len / 8,
        _ => entries == rows,
    };
    if len < min || !entries_ok {
        return Err(format!(
            "{entries} values in a page of {len} bytes for {rows} rows"
        ));
    }
    Ok(())
}

impl Column {
    /// An empty column of `ty` with room for `rows` values (bounded: the footer checks tie the
    /// rows to the bytes of the file's fixed-width pages).
    fn with_capacity(ty: ColumnType, rows: usize) -> Column {
        match ty {
            ColumnType::Utf8 => Column::Utf8(super::Strings::default()),
            ColumnType::NullableUtf8 => Column::NullableUtf8(Vec::with_capacity(rows)),
            ColumnType::Bool => Column::Bool(Vec::with_capacity(rows)),
            ColumnType::UInt8 => Column::UInt8(Vec::with_capacity(rows)),
            ColumnType::UInt32 => Column::UInt32(Vec::with_capacity(rows)),
            ColumnType::Int32 => Column::Int32(Vec::with_capacity(rows)),
            ColumnType::UInt64 => Column::UInt64(Vec::with_capacity(rows)),
            ColumnType::Float32 => Column::Float32(Vec::with_capacity(rows)),
            ColumnType::Float64 => Column::Float64(Vec::with_capacity(rows)),
            ColumnType::ListFloat64 => Column::ListFloat64(Vec::with_capacity(rows)),
        }
    }
}

/// Checks a page of `rows` values of `ty` as an appended column's page is checked (for tests).
#[cfg(test)]
pub(super) fn check_page(
    data: &[u8],
    ty: ColumnType,
    rows: usize,
    entries: usize,
) -> Result<(), String> {
    Page { data, pos: 0 }.decode(ty, rows, entries, None)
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

    fn f64(&mut self) -> Result<f64, String> {
        // Invariant: `take(8)` returns 8 bytes.
        Ok(f64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }

    /// The runs of `n` levels, each at most `max`: a 4-byte length, then the runs' bytes.
    fn levels(&mut self, n: usize, max: u8) -> Result<Runs<'a>, String> {
        let len = self.u32()? as usize;
        Ok(Runs {
            page: Page {
                data: self.take(len)?,
                pos: 0,
            },
            left: n,
            max,
            previous: None,
            run: 0,
            level: 0,
        })
    }

    fn str(&mut self) -> Result<&'a str, String> {
        let n = self.u32()? as usize;
        let raw = self.take(n)?;
        std::str::from_utf8(raw).map_err(|_| "a string that is not UTF-8".to_string())
    }

    /// Decodes (`out` given) or only checks (an appended column) the page's values.
    fn decode(
        mut self,
        ty: ColumnType,
        rows: usize,
        entries: usize,
        out: Option<&mut Column>,
    ) -> Result<(), String> {
        match (ty, out) {
            (ColumnType::Utf8, Some(Column::Utf8(v))) => {
                // Each value takes at least its 4-byte length: the page bounds the count.
                v.reserve(rows.min(self.data.len() / 4), self.data.len());
                for _ in 0..rows {
                    v.push(self.str()?);
                }
            }
            (ColumnType::Utf8, None) => {
                for _ in 0..rows {
                    self.str()?;
                }
            }
            (ColumnType::NullableUtf8, mut v) => {
                let mut runs = self.levels(rows, 1)?;
                while let Some((run, level)) = runs.next_run()? {
                    for _ in 0..run {
                        let value = if level == 1 { Some(self.str()?) } else { None };
                        if let Some(Column::NullableUtf8(v)) = v.as_deref_mut() {
                            v.push(value.map(str::to_string));
                        }
                    }
                }
                runs.finish()?;
            }
            (ColumnType::Bool, v) => {
                let bits = self.take(rows.div_ceil(8))?;
                if !rows.is_multiple_of(8) && bits[rows / 8] >> (rows % 8) != 0 {
                    return Err("nonzero padding bits after the last bool".into());
                }
                if let Some(Column::Bool(v)) = v {
                    v.extend((0..rows).map(|i| bits[i / 8] >> (i % 8) & 1 == 1));
                }
            }
            (ColumnType::UInt8, v) => {
                // Stored as INT32: every value must fit 8 bits.
                let bytes = self.take(rows.checked_mul(4).ok_or("page too large")?)?;
                if let Some(c) = bytes.chunks_exact(4).find(|c| c[1..] != [0, 0, 0]) {
                    // Invariant: `chunks_exact(4)` yields slices of exactly 4 bytes.
                    let x = u32::from_le_bytes(c.try_into().expect("4 bytes"));
                    return Err(format!("uint8 value {x} exceeds 255"));
                }
                if let Some(Column::UInt8(v)) = v {
                    v.extend(bytes.chunks_exact(4).map(|c| c[0]));
                }
            }
            (ColumnType::UInt32, Some(Column::UInt32(v))) => {
                self.fixed(rows, v, u32::from_le_bytes)?
            }
            (ColumnType::Int32, Some(Column::Int32(v))) => {
                self.fixed(rows, v, i32::from_le_bytes)?
            }
            (ColumnType::UInt64, Some(Column::UInt64(v))) => {
                self.fixed(rows, v, u64::from_le_bytes)?
            }
            (ColumnType::Float32, Some(Column::Float32(v))) => {
                self.fixed(rows, v, f32::from_le_bytes)?
            }
            (ColumnType::Float64, Some(Column::Float64(v))) => {
                self.fixed(rows, v, f64::from_le_bytes)?
            }
            // Any bits are a canonical value; check_size checked the page holds exactly `rows`.
            (ColumnType::UInt32 | ColumnType::Int32 | ColumnType::Float32, None) => {
                self.take(rows * 4).map(|_| ())?
            }
            (ColumnType::UInt64 | ColumnType::Float64, None) => self.take(rows * 8).map(|_| ())?,
            (ColumnType::ListFloat64, v) => {
                let lists = match v {
                    Some(Column::ListFloat64(v)) => Some(v),
                    _ => None,
                };
                self.lists(rows, entries, lists)?
            }
            (ty, Some(c)) => {
                // Invariant: `decode` builds each column with its own type.
                unreachable!(
                    "a {} page for a {} column",
                    ty.name(),
                    c.column_type().name()
                )
            }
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

    /// Appends `rows` little-endian values of `N` bytes: one bounds check for the whole run,
    /// then a loop the compiler vectorizes.
    fn fixed<T, const N: usize>(
        &mut self,
        rows: usize,
        v: &mut Vec<T>,
        from: fn([u8; N]) -> T,
    ) -> Result<(), String> {
        let bytes = self.take(rows.checked_mul(N).ok_or("page too large")?)?;
        v.reserve(rows);
        // Invariant: `chunks_exact(N)` yields slices of exactly N bytes.
        v.extend(
            bytes
                .chunks_exact(N)
                .map(|c| from(c.try_into().expect("N bytes"))),
        );
        Ok(())
    }

    /// A `list<float64>` page: repetition and definition levels walked together, items read as
    /// their entries come.
    fn lists(
        &mut self,
        rows: usize,
        entries: usize,
        mut out: Option<&mut Vec<Vec<f64>>>,
    ) -> Result<(), String> {
        let mut reps = self.levels(entries, 1)?;
        let mut defs = self.levels(entries, 2)?;
        let (mut lists, mut open) = (0usize, false);
        for i in 0..entries {
            let (rep, def) = (reps.next_level()?, defs.next_level()?);
            match (rep, def) {
                (0, 0) => {
                    lists += 1;
                    open = false;
                    if let Some(v) = out.as_deref_mut() {
                        v.push(Vec::new());
                    }
                }
                (0, 2) => {
                    lists += 1;
                    open = true;
                    let x = self.f64()?;
                    if let Some(v) = out.as_deref_mut() {
                        v.push(vec![x]);
                    }
                }
                (1, 2) if open => {
                    let x = self.f64()?;
                    if let Some(v) = out.as_deref_mut() {
                        // Invariant: `open` is set only after a list was pushed.
                        v.last_mut().expect("open list").push(x);
                    }
                }
                _ => return Err(format!("level entry {i}: repetition {rep}, definition {def} (null items and nested lists are not allowed)")),
            }
        }
        reps.finish()?;
        defs.finish()?;
        if lists != rows {
            return Err(format!("{lists} lists, expected {rows}"));
        }
        Ok(())
    }
}

/// The RLE runs of one level stream, checked for the canonical form as they are read: every
/// run maximal (a run's level differs from the previous run's), at least 1 long, its varint
/// minimal, its level at most `max`, and exactly the expected number of levels in all.
struct Runs<'a> {
    page: Page<'a>,
    /// Levels not yet handed out (by runs or one at a time).
    left: usize,
    max: u8,
    previous: Option<u8>,
    /// What is left of the current run (for `next_level`) and its level.
    run: usize,
    level: u8,
}

impl Runs<'_> {
    /// The next whole run: `(length, level)`, or `None` after the last.
    fn next_run(&mut self) -> Result<Option<(usize, u8)>, String> {
        if self.page.pos == self.page.data.len() {
            return Ok(None);
        }
        let header = self.varint()?;
        if header & 1 == 1 {
            return Err("bit-packed levels (the format writes RLE runs only)".into());
        }
        let run = usize::try_from(header >> 1).unwrap_or(usize::MAX);
        if run == 0 || run > self.left {
            return Err(format!(
                "a level run of {run} with {} levels left",
                self.left
            ));
        }
        let level = self.page.take(1)?[0];
        if level > self.max {
            return Err(format!("level {level} exceeds {}", self.max));
        }
        if self.previous == Some(level) {
            return Err(format!(
                "two runs of level {level} in a row (the format writes maximal runs)"
            ));
        }
        self.previous = Some(level);
        self.left -= run;
        Ok(Some((run, level)))
    }

    /// The next single level (for walking two streams together).
    fn next_level(&mut self) -> Result<u8, String> {
        if self.run == 0 {
            let (run, level) = self.next_run()?.ok_or("fewer levels than values")?;
            (self.run, self.level) = (run, level);
        }
        self.run -= 1;
        Ok(self.level)
    }

    /// Checks every level was read and nothing follows the runs.
    fn finish(mut self) -> Result<(), String> {
        if self.run != 0 || self.next_run()?.is_some() || self.left != 0 {
            return Err(format!(
                "{} levels missing or left over",
                self.left + self.run
            ));
        }
        Ok(())
    }

    /// A minimal unsigned LEB128 varint (no redundant trailing zero groups).
    fn varint(&mut self) -> Result<u64, String> {
        let mut v = 0u64;
        for (i, shift) in (0..64).step_by(7).enumerate() {
            let b = self.page.take(1)?[0];
            v |= u64::from(b & 0x7F) << shift;
            if b & 0x80 == 0 {
                if i > 0 && b == 0 {
                    return Err("a varint with a redundant zero group".into());
                }
                return Ok(v);
            }
        }
        Err("a varint longer than 64 bits".into())
    }
}
