//! The subset of Thrift's compact protocol that Parquet metadata uses (SPEC.md §4.0): a writer
//! that emits fields in the order it is called, and a bounded reader into a small value tree.

/// Compact-protocol type nibbles.
pub(super) const BOOL_TRUE: u8 = 1;
pub(super) const BOOL_FALSE: u8 = 2;
pub(super) const BYTE: u8 = 3;
pub(super) const I16: u8 = 4;
pub(super) const I32: u8 = 5;
pub(super) const I64: u8 = 6;
pub(super) const DOUBLE: u8 = 7;
pub(super) const BINARY: u8 = 8;
pub(super) const LIST: u8 = 9;
pub(super) const SET: u8 = 10;
pub(super) const MAP: u8 = 11;
pub(super) const STRUCT: u8 = 12;

/// Nesting the reader accepts (Parquet's own metadata nests at most 6 deep).
const MAX_DEPTH: usize = 16;

/// Builds compact-protocol bytes. Structs are opened with [`Writer::begin`] (after a field or
/// list header) and closed with [`Writer::end`]; field ids must increase within a struct.
#[derive(Default)]
pub(super) struct Writer {
    pub(super) out: Vec<u8>,
    last_field: Vec<i16>,
}

impl Writer {
    pub(super) fn varint(&mut self, mut v: u64) {
        while v >= 0x80 {
            self.out.push((v as u8) | 0x80);
            v >>= 7;
        }
        self.out.push(v as u8);
    }

    fn zigzag(&mut self, v: i64) {
        self.varint(((v << 1) ^ (v >> 63)) as u64);
    }

    fn field_header(&mut self, id: i16, kind: u8) {
        // Invariant: every field is written inside a struct opened with `begin`.
        let last = self
            .last_field
            .last_mut()
            .expect("thrift field outside a struct");
        let delta = id - *last;
        *last = id;
        if (1..=15).contains(&delta) {
            self.out.push(((delta as u8) << 4) | kind);
        } else {
            self.out.push(kind);
            self.zigzag(i64::from(id));
        }
    }

    /// Opens a struct (the top-level one, or the value of a struct field or list element).
    pub(super) fn begin(&mut self) {
        self.last_field.push(0);
    }

    /// Closes the innermost struct.
    pub(super) fn end(&mut self) {
        self.out.push(0);
        self.last_field.pop();
    }

    pub(super) fn i32(&mut self, id: i16, v: i32) {
        self.field_header(id, I32);
        self.zigzag(i64::from(v));
    }

    pub(super) fn i64(&mut self, id: i16, v: i64) {
        self.field_header(id, I64);
        self.zigzag(v);
    }

    pub(super) fn byte(&mut self, id: i16, v: i8) {
        self.field_header(id, BYTE);
        self.out.push(v as u8);
    }

    pub(super) fn bool(&mut self, id: i16, v: bool) {
        self.field_header(id, if v { BOOL_TRUE } else { BOOL_FALSE });
    }

    pub(super) fn binary(&mut self, id: i16, v: &[u8]) {
        self.field_header(id, BINARY);
        self.varint(v.len() as u64);
        self.out.extend_from_slice(v);
    }

    /// A struct-valued field: call [`Writer::end`] after its fields.
    pub(super) fn struct_field(&mut self, id: i16) {
        self.field_header(id, STRUCT);
        self.begin();
    }

    /// A list-valued field of `len` elements of type `kind`; the elements follow.
    pub(super) fn list_field(&mut self, id: i16, kind: u8, len: usize) {
        self.field_header(id, LIST);
        if len < 15 {
            self.out.push(((len as u8) << 4) | kind);
        } else {
            self.out.push(0xF0 | kind);
            self.varint(len as u64);
        }
    }

    /// An i32 list element.
    pub(super) fn elem_i32(&mut self, v: i32) {
        self.zigzag(i64::from(v));
    }

    /// A binary list element.
    pub(super) fn elem_binary(&mut self, v: &[u8]) {
        self.varint(v.len() as u64);
        self.out.extend_from_slice(v);
    }
}

/// A decoded compact-protocol value. Integers of every width are widened to `i64`.
#[derive(Clone, Debug, PartialEq)]
pub(super) enum Value {
    Bool(bool),
    Int(i64),
    Double(f64),
    Binary(Vec<u8>),
    List(Vec<Value>),
    /// (field id, value) in the order read.
    Struct(Vec<(i16, Value)>),
}

impl Value {
    /// The field `id` of a struct.
    pub(super) fn field(&self, id: i16) -> Option<&Value> {
        match self {
            Value::Struct(fields) => fields.iter().find(|(f, _)| *f == id).map(|(_, v)| v),
            _ => None,
        }
    }

    pub(super) fn int(&self, id: i16) -> Option<i64> {
        match self.field(id) {
            Some(Value::Int(v)) => Some(*v),
            _ => None,
        }
    }

    pub(super) fn binary(&self, id: i16) -> Option<&[u8]> {
        match self.field(id) {
            Some(Value::Binary(v)) => Some(v),
            _ => None,
        }
    }

    pub(super) fn list(&self, id: i16) -> Option<&[Value]> {
        match self.field(id) {
            Some(Value::List(v)) => Some(v),
            _ => None,
        }
    }
}

/// Reads one struct from `bytes[*pos..]`, advancing `pos`. Every length is checked against the
/// bytes left before anything is allocated, and nesting is bounded, so hostile input costs at
/// most linear time and memory.
pub(super) fn read_struct(bytes: &[u8], pos: &mut usize) -> Result<Value, String> {
    Reader { bytes, pos: *pos }.read_struct(0).map(|(v, end)| {
        *pos = end;
        v
    })
}

struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl Reader<'_> {
    fn byte(&mut self) -> Result<u8, String> {
        let b = *self
            .bytes
            .get(self.pos)
            .ok_or_else(|| format!("thrift: truncated at byte {}", self.pos))?;
        self.pos += 1;
        Ok(b)
    }

    fn varint(&mut self) -> Result<u64, String> {
        let start = self.pos;
        let mut v = 0u64;
        for shift in (0..70).step_by(7) {
            let b = self.byte()?;
            if shift == 63 && b > 1 {
                break;
            }
            v |= u64::from(b & 0x7F) << shift;
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(format!(
            "thrift: varint at byte {start} longer than 64 bits"
        ))
    }

    fn zigzag(&mut self) -> Result<i64, String> {
        let v = self.varint()?;
        Ok((v >> 1) as i64 ^ -((v & 1) as i64))
    }

    fn len(&mut self, min_bytes_each: usize) -> Result<usize, String> {
        let at = self.pos;
        let n = self.varint()?;
        let left = self.bytes.len() - self.pos;
        usize::try_from(n)
            .ok()
            .filter(|&n| n.saturating_mul(min_bytes_each) <= left)
            .ok_or_else(|| format!("thrift: length {n} at byte {at} exceeds the {left} bytes left"))
    }

    fn value(&mut self, kind: u8, depth: usize) -> Result<Value, String> {
        Ok(match kind {
            BOOL_TRUE => Value::Bool(true),
            BOOL_FALSE => Value::Bool(false),
            BYTE => Value::Int(i64::from(self.byte()? as i8)),
            I16 | I32 | I64 => Value::Int(self.zigzag()?),
            DOUBLE => {
                let end = self.pos + 8;
                let raw = self
                    .bytes
                    .get(self.pos..end)
                    .ok_or_else(|| format!("thrift: truncated double at byte {}", self.pos))?;
                self.pos = end;
                // Invariant: the slice is 8 bytes long.
                Value::Double(f64::from_le_bytes(raw.try_into().expect("8 bytes")))
            }
            BINARY => {
                let n = self.len(1)?;
                let v = self.bytes[self.pos..self.pos + n].to_vec();
                self.pos += n;
                Value::Binary(v)
            }
            LIST | SET => self.list(depth)?,
            STRUCT => {
                let (v, end) = Reader {
                    bytes: self.bytes,
                    pos: self.pos,
                }
                .read_struct(depth + 1)?;
                self.pos = end;
                v
            }
            MAP => {
                return Err(format!(
                    "thrift: map at byte {} (Parquet metadata has none)",
                    self.pos
                ))
            }
            other => return Err(format!("thrift: unknown type {other} at byte {}", self.pos)),
        })
    }

    fn list(&mut self, depth: usize) -> Result<Value, String> {
        if depth >= MAX_DEPTH {
            return Err(format!("thrift: nested deeper than {MAX_DEPTH}"));
        }
        let header = self.byte()?;
        let kind = header & 0x0F;
        let n = if header >> 4 == 15 {
            self.len(1)?
        } else {
            usize::from(header >> 4)
        };
        // Every element takes at least one byte (a bool in a list is a whole byte).
        if n > self.bytes.len() - self.pos {
            return Err(format!("thrift: list of {n} exceeds the bytes left"));
        }
        let mut items = Vec::with_capacity(n);
        for _ in 0..n {
            items.push(match kind {
                // In a list a bool is a whole byte: 1 true, anything else false.
                BOOL_TRUE | BOOL_FALSE => Value::Bool(self.byte()? == 1),
                k => self.value(k, depth + 1)?,
            });
        }
        Ok(Value::List(items))
    }

    fn read_struct(mut self, depth: usize) -> Result<(Value, usize), String> {
        if depth >= MAX_DEPTH {
            return Err(format!("thrift: nested deeper than {MAX_DEPTH}"));
        }
        let mut fields = Vec::new();
        let mut last: i16 = 0;
        loop {
            let header = self.byte()?;
            if header == 0 {
                return Ok((Value::Struct(fields), self.pos));
            }
            let kind = header & 0x0F;
            let delta = header >> 4;
            let id = if delta == 0 {
                i16::try_from(self.zigzag()?)
                    .map_err(|_| "thrift: field id beyond i16".to_string())?
            } else {
                last.checked_add(i16::from(delta))
                    .ok_or_else(|| "thrift: field id beyond i16".to_string())?
            };
            last = id;
            let value = self.value(kind, depth)?;
            fields.push((id, value));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_bounds() {
        let mut w = Writer::default();
        w.begin();
        w.i32(1, -3);
        w.i64(2, 1 << 40);
        w.list_field(3, STRUCT, 1);
        w.begin();
        w.binary(4, b"abc");
        w.end();
        w.bool(20, true);
        w.byte(21, 8);
        w.end();
        let mut pos = 0;
        let v = read_struct(&w.out, &mut pos).unwrap();
        assert_eq!(pos, w.out.len());
        assert_eq!(v.int(1), Some(-3));
        assert_eq!(v.int(2), Some(1 << 40));
        assert_eq!(v.list(3).unwrap()[0].binary(4), Some(&b"abc"[..]));
        assert_eq!(v.field(20), Some(&Value::Bool(true)));
        assert_eq!(v.int(21), Some(8));
        for cut in 0..w.out.len() {
            assert!(read_struct(&w.out[..cut], &mut 0).is_err(), "cut {cut}");
        }
        // A list claiming 2^60 elements is refused before allocating.
        let hostile = [
            0x19, 0xF5, 0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x10, 0,
        ];
        assert!(read_struct(&hostile, &mut 0).is_err());
        // Deep nesting is refused, not a stack overflow.
        let deep = vec![0x1C; 10_000];
        assert!(read_struct(&deep, &mut 0).is_err());
    }
}
