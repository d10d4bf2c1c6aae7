//! The subset of Thrift's compact protocol that Parquet metadata uses (SPEC.md §4.0): a writer
//! that emits fields in the order it is called, and a bounded reader into a small value tree.

/// Compact-protocol type nibbles.
pub(super) const BOOL_TRUE: u8 = 1;
pub(super) const BOOL_FALSE: u8 = 2;
pub(super) const BYTE: u8 = 3;
pub(super) const I16: u8 = 4;
pub(super) const I32: u8 = 5;
pub(super) const I64: u8 = 6;
pub(super) const BINARY: u8 = 8;
pub(super) const LIST: u8 = 9;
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

/// A pull reader of compact-protocol bytes: it hands out one field header, integer, binary or
/// list header at a time and builds no value tree, so reading hostile metadata allocates
/// nothing (the caller keeps only the typed fields it expects). Every length is checked against
/// the bytes left and nesting is bounded.
pub(super) struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
    /// Field ids of the open structs, innermost last.
    last_field: Vec<i16>,
}

impl<'a> Reader<'a> {
    /// A reader of `bytes[pos..]`.
    pub(super) fn new(bytes: &'a [u8], pos: usize) -> Self {
        Reader {
            bytes,
            pos,
            last_field: Vec::new(),
        }
    }

    /// The offset of the next unread byte.
    pub(super) fn pos(&self) -> usize {
        self.pos
    }

    /// Bytes not yet read.
    pub(super) fn remaining(&self) -> usize {
        self.bytes.len() - self.pos
    }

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

    /// Opens a struct: the top-level one, or the value of a struct field or list element.
    pub(super) fn begin(&mut self) -> Result<(), String> {
        if self.last_field.len() >= MAX_DEPTH {
            return Err(format!("thrift: nested deeper than {MAX_DEPTH}"));
        }
        self.last_field.push(0);
        Ok(())
    }

    /// The next field header of the innermost open struct: `(id, type)`, or `None` at its stop
    /// byte (which closes the struct).
    pub(super) fn field(&mut self) -> Result<Option<(i16, u8)>, String> {
        let header = self.byte()?;
        if header == 0 {
            self.last_field.pop();
            return Ok(None);
        }
        // Invariant: fields are read only inside a struct opened with `begin`.
        let last = *self
            .last_field
            .last()
            .expect("thrift field outside a struct");
        let delta = header >> 4;
        let id = if delta == 0 {
            i16::try_from(self.zigzag()?).map_err(|_| "thrift: field id beyond i16".to_string())?
        } else {
            last.checked_add(i16::from(delta))
                .ok_or_else(|| "thrift: field id beyond i16".to_string())?
        };
        if id <= last {
            return Err(format!(
                "thrift: field {id} after field {last} (fields are written in increasing order)"
            ));
        }
        // Invariant: checked above that a struct is open.
        *self.last_field.last_mut().expect("open struct") = id;
        Ok(Some((id, header & 0x0F)))
    }

    /// An integer value of a field or list element of compact type `kind`.
    pub(super) fn int(&mut self, kind: u8) -> Result<i64, String> {
        match kind {
            BYTE => Ok(i64::from(self.byte()? as i8)),
            I16 | I32 | I64 => self.zigzag(),
            other => Err(format!(
                "thrift: type {other} at byte {} where an integer belongs",
                self.pos
            )),
        }
    }

    /// A binary value (borrowed from the input) of compact type `kind`.
    pub(super) fn binary(&mut self, kind: u8) -> Result<&'a [u8], String> {
        if kind != BINARY {
            return Err(format!(
                "thrift: type {kind} at byte {} where a binary belongs",
                self.pos
            ));
        }
        let at = self.pos;
        let n = self.varint()?;
        let left = self.bytes.len() - self.pos;
        let n = usize::try_from(n)
            .ok()
            .filter(|&n| n <= left)
            .ok_or_else(|| {
                format!("thrift: length {n} at byte {at} exceeds the {left} bytes left")
            })?;
        let v = &self.bytes[self.pos..self.pos + n];
        self.pos += n;
        Ok(v)
    }

    /// A list header of a field of compact type `kind`: `(element type, length)`. Every element
    /// takes at least one byte, so the length is bounded by the bytes left.
    pub(super) fn list(&mut self, kind: u8) -> Result<(u8, usize), String> {
        if kind != LIST {
            return Err(format!(
                "thrift: type {kind} at byte {} where a list belongs",
                self.pos
            ));
        }
        let header = self.byte()?;
        let n = if header >> 4 == 15 {
            self.varint()?
        } else {
            u64::from(header >> 4)
        };
        let left = self.bytes.len() - self.pos;
        let n = usize::try_from(n)
            .ok()
            .filter(|&n| n <= left)
            .ok_or_else(|| format!("thrift: list of {n} exceeds the {left} bytes left"))?;
        Ok((header & 0x0F, n))
    }

    /// Checks a field has compact type `kind` (for fields whose value is a struct).
    pub(super) fn expect(&self, kind: u8, want: u8, what: &str) -> Result<(), String> {
        if kind == want {
            Ok(())
        } else {
            Err(format!(
                "thrift: {what} has type {kind} at byte {}, expected {want}",
                self.pos
            ))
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
        w.byte(21, 8);
        w.end();
        let read = |bytes: &[u8]| -> Result<(i64, i64, Vec<u8>, i64), String> {
            let mut r = Reader::new(bytes, 0);
            r.begin()?;
            let (_, k) = r.field()?.ok_or("no field 1")?;
            let a = r.int(k)?;
            let (_, k) = r.field()?.ok_or("no field 2")?;
            let b = r.int(k)?;
            let (_, k) = r.field()?.ok_or("no field 3")?;
            let (_, n) = r.list(k)?;
            assert_eq!(n, 1);
            r.begin()?;
            let (_, k) = r.field()?.ok_or("no field 4")?;
            let c = r.binary(k)?.to_vec();
            assert!(r.field()?.is_none());
            let (id, k) = r.field()?.ok_or("no field 21")?;
            assert_eq!(id, 21);
            let d = r.int(k)?;
            if r.field()?.is_some() {
                return Err("a field after 21".into());
            }
            Ok((a, b, c, d))
        };
        assert_eq!(read(&w.out).unwrap(), (-3, 1 << 40, b"abc".to_vec(), 8));
        for cut in 0..w.out.len() {
            assert!(read(&w.out[..cut]).is_err(), "cut {cut}");
        }
        // A list claiming 2^60 elements is refused before anything is allocated.
        let hostile = [
            0x19, 0xF5, 0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x10, 0,
        ];
        let mut r = Reader::new(&hostile, 0);
        r.begin().unwrap();
        let (_, k) = r.field().unwrap().unwrap();
        assert!(r.list(k).is_err());
        // Deep nesting is refused, not a stack overflow.
        let mut r = Reader::new(&[], 0);
        assert!((0..10_000).try_for_each(|_| r.begin()).is_err());
        // Fields out of order are refused.
        let mut r = Reader::new(&[0x25, 0x02, 0x05, 0x02], 0);
        r.begin().unwrap();
        let (_, k) = r.field().unwrap().unwrap();
        r.int(k).unwrap();
        assert!(r.field().is_err());
    }
}
