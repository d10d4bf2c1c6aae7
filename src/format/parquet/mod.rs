//! Canonical Parquet (SPEC.md §4.0): the one byte layout this format writes for a table, so that
//! equal rows give equal bytes in every implementation, and a strict reader that accepts exactly
//! that layout (it decodes, re-encodes and compares).
//!
//! The layout: `PAR1`; per row group of at most 2^20 rows and per column, one uncompressed v1
//! data page (PLAIN values, RLE-run levels); the Thrift-compact footer with a fixed field set
//! (no statistics, no key-value metadata, `created_by = "porepatch"`); its length; `PAR1`.

mod footer;
mod read;
mod thrift;
mod write;

pub(crate) use footer::Expected;
pub use footer::MAX_FOOTER_BYTES;
pub(crate) use read::decode;
pub(crate) use write::encode;

/// Rows per row group (the last group holds the rest; an empty table has no row group).
pub const ROW_GROUP_ROWS: usize = 1 << 20;

/// The logical type of a table column (the `.arrow.json` type names of `schema/`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum ColumnType {
    /// `utf8`, non-null.
    Utf8,
    /// `utf8`, nullable.
    NullableUtf8,
    /// `bool`.
    Bool,
    /// `uint8`.
    UInt8,
    /// `uint32`.
    UInt32,
    /// `int32`.
    Int32,
    /// `uint64`.
    UInt64,
    /// `float32`.
    Float32,
    /// `float64`.
    Float64,
    /// `list<float64>` (non-null list of non-null items).
    ListFloat64,
}

impl ColumnType {
    /// The type's name in `schema/*.arrow.json`.
    pub fn name(self) -> &'static str {
        match self {
            ColumnType::Utf8 | ColumnType::NullableUtf8 => "utf8",
            ColumnType::Bool => "bool",
            ColumnType::UInt8 => "uint8",
            ColumnType::UInt32 => "uint32",
            ColumnType::Int32 => "int32",
            ColumnType::UInt64 => "uint64",
            ColumnType::Float32 => "float32",
            ColumnType::Float64 => "float64",
            ColumnType::ListFloat64 => "list<float64>",
        }
    }

    /// Whether the column may hold nulls.
    pub fn nullable(self) -> bool {
        self == ColumnType::NullableUtf8
    }
}

/// A non-null UTF-8 column: every value in one buffer with its end offsets, so that decoding a
/// table of a million rows does not allocate a million strings.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Strings {
    data: String,
    /// `ends[i]` is the end of value `i` in `data` (its start is `ends[i - 1]`, or 0).
    ends: Vec<usize>,
}

impl Strings {
    /// Number of values.
    pub fn len(&self) -> usize {
        self.ends.len()
    }

    /// True when there is no value.
    pub fn is_empty(&self) -> bool {
        self.ends.is_empty()
    }

    /// Value `i`, or `None` past the end.
    pub fn get(&self, i: usize) -> Option<&str> {
        let end = *self.ends.get(i)?;
        let start = if i == 0 { 0 } else { self.ends[i - 1] };
        // Invariant: `push` records char boundaries of `data`, in increasing order.
        Some(&self.data[start..end])
    }

    /// The values in order.
    pub fn iter(&self) -> impl ExactSizeIterator<Item = &str> + '_ {
        (0..self.len()).map(|i| &self[i])
    }

    /// Room for `values` more values of `bytes` bytes in all.
    pub(crate) fn reserve(&mut self, values: usize, bytes: usize) {
        self.data.reserve(bytes);
        self.ends.reserve(values);
    }

    pub(crate) fn push(&mut self, value: &str) {
        self.data.push_str(value);
        self.ends.push(self.data.len());
    }
}

impl std::ops::Index<usize> for Strings {
    type Output = str;

    /// Value `i`; panics past the end, like a slice.
    fn index(&self, i: usize) -> &str {
        match self.get(i) {
            Some(s) => s,
            None => panic!("index {i} out of range for {} strings", self.len()),
        }
    }
}

impl<S: AsRef<str>> FromIterator<S> for Strings {
    fn from_iter<I: IntoIterator<Item = S>>(iter: I) -> Self {
        let mut out = Strings::default();
        iter.into_iter().for_each(|s| out.push(s.as_ref()));
        out
    }
}

/// The values of one column.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum Column {
    Utf8(Strings),
    NullableUtf8(Vec<Option<String>>),
    Bool(Vec<bool>),
    UInt8(Vec<u8>),
    UInt32(Vec<u32>),
    Int32(Vec<i32>),
    UInt64(Vec<u64>),
    Float32(Vec<f32>),
    Float64(Vec<f64>),
    ListFloat64(Vec<Vec<f64>>),
}

impl Column {
    pub(crate) fn column_type(&self) -> ColumnType {
        match self {
            Column::Utf8(_) => ColumnType::Utf8,
            Column::NullableUtf8(_) => ColumnType::NullableUtf8,
            Column::Bool(_) => ColumnType::Bool,
            Column::UInt8(_) => ColumnType::UInt8,
            Column::UInt32(_) => ColumnType::UInt32,
            Column::Int32(_) => ColumnType::Int32,
            Column::UInt64(_) => ColumnType::UInt64,
            Column::Float32(_) => ColumnType::Float32,
            Column::Float64(_) => ColumnType::Float64,
            Column::ListFloat64(_) => ColumnType::ListFloat64,
        }
    }

    pub(crate) fn len(&self) -> usize {
        match self {
            Column::Utf8(v) => v.len(),
            Column::NullableUtf8(v) => v.len(),
            Column::Bool(v) => v.len(),
            Column::UInt8(v) => v.len(),
            Column::UInt32(v) => v.len(),
            Column::Int32(v) => v.len(),
            Column::UInt64(v) => v.len(),
            Column::Float32(v) => v.len(),
            Column::Float64(v) => v.len(),
            Column::ListFloat64(v) => v.len(),
        }
    }
}

/// A table: named columns of equal length, in schema order.
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct Table {
    pub(crate) columns: Vec<(String, Column)>,
}

impl Table {
    pub(crate) fn rows(&self) -> usize {
        self.columns.first().map_or(0, |(_, c)| c.len())
    }
}

#[cfg(test)]
mod tests;
