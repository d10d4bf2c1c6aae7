//! The canonical-form check of RFC 8785 JSON over the bytes themselves (SPEC.md §5.1): one pass,
//! no value tree, memory bounded by the nesting depth. It accepts exactly the bytes that
//! [`super::jcs::to_canonical`] writes for the value they parse to (a property the tests check
//! against the tree-based definition).

use std::cmp::Ordering;

use super::jcs::{ecmascript_number, MAX_SAFE_INTEGER};

/// Nesting the check accepts (serde_json's own recursion limit).
const MAX_DEPTH: usize = 128;

/// Checks that `bytes` are one JSON value in the canonical form of RFC 8785; `Err` names the
/// first byte that breaks it and why.
pub fn check_canonical(bytes: &[u8]) -> Result<(), String> {
    let mut c = Checker {
        bytes,
        pos: 0,
        path: Vec::new(),
    };
    c.value(0)?;
    if c.pos != bytes.len() {
        return Err(c.bad("bytes after the value"));
    }
    Ok(())
}

struct Checker<'a> {
    bytes: &'a [u8],
    pos: usize,
    /// Where the value being checked sits (keys and array indices), for the error message;
    /// as long as the nesting, at most [`MAX_DEPTH`].
    path: Vec<Step<'a>>,
}

enum Step<'a> {
    Key(&'a [u8]),
    Index(usize),
}

impl<'a> Checker<'a> {
    fn bad(&self, what: &str) -> String {
        let at = self.pos.min(self.bytes.len());
        let context = String::from_utf8_lossy(
            &self.bytes[at.saturating_sub(20)..(at + 20).min(self.bytes.len())],
        )
        .into_owned();
        let mut path = String::new();
        for step in &self.path {
            match step {
                Step::Key(k) => {
                    if !path.is_empty() {
                        path.push('.');
                    }
                    path.push_str(&String::from_utf8_lossy(k));
                }
                Step::Index(i) => path.push_str(&format!("[{i}]")),
            }
        }
        let at_path = if path.is_empty() {
            String::new()
        } else {
            format!(" in {path}")
        };
        format!(
            "not canonical JSON (RFC 8785, SPEC.md §5.1): {what}{at_path} at byte {at}, near {context:?}"
        )
    }

    fn peek(&self) -> Option<u8> {
        self.bytes.get(self.pos).copied()
    }

    fn expect(&mut self, b: u8) -> Result<(), String> {
        if self.peek() == Some(b) {
            self.pos += 1;
            Ok(())
        } else {
            Err(self.bad(&format!("expected {:?}", b as char)))
        }
    }

    fn value(&mut self, depth: usize) -> Result<(), String> {
        if depth > MAX_DEPTH {
            return Err(self.bad(&format!("nesting deeper than {MAX_DEPTH}")));
        }
        match self.peek() {
            Some(b'{') => self.object(depth),
            Some(b'[') => self.array(depth),
            Some(b'"') => self.string().map(drop),
            Some(b't') => self.literal(b"true"),
            Some(b'f') => self.literal(b"false"),
            Some(b'n') => self.literal(b"null"),
            Some(b'-' | b'0'..=b'9') => self.number(),
            Some(_) => Err(self.bad("not the start of a JSON value (no whitespace is allowed)")),
            None => Err(self.bad("the input ends where a value belongs")),
        }
    }

    fn literal(&mut self, word: &[u8]) -> Result<(), String> {
        if self.bytes[self.pos..].starts_with(word) {
            self.pos += word.len();
            Ok(())
        } else {
            Err(self.bad("not a JSON literal"))
        }
    }

    fn object(&mut self, depth: usize) -> Result<(), String> {
        self.expect(b'{')?;
        if self.peek() == Some(b'}') {
            self.pos += 1;
            return Ok(());
        }
        let mut previous: Option<&'a [u8]> = None;
        loop {
            let start = self.pos;
            let key = self.string()?;
            if let Some(p) = previous {
                if utf16_order(p, key) != Ordering::Less {
                    self.pos = start;
                    return Err(self.bad(
                        "a member whose key does not sort after the previous one (keys are sorted by UTF-16 code units and unique)",
                    ));
                }
            }
            previous = Some(key);
            self.expect(b':')?;
            self.path.push(Step::Key(key));
            self.value(depth + 1)?;
            self.path.pop();
            match self.peek() {
                Some(b',') => self.pos += 1,
                Some(b'}') => {
                    self.pos += 1;
                    return Ok(());
                }
                _ => return Err(self.bad("expected ',' or '}'")),
            }
        }
    }

    fn array(&mut self, depth: usize) -> Result<(), String> {
        self.expect(b'[')?;
        if self.peek() == Some(b']') {
            self.pos += 1;
            return Ok(());
        }
        let mut index = 0;
        loop {
            self.path.push(Step::Index(index));
            index += 1;
            self.value(depth + 1)?;
            self.path.pop();
            match self.peek() {
                Some(b',') => self.pos += 1,
                Some(b']') => {
                    self.pos += 1;
                    return Ok(());
                }
                _ => return Err(self.bad("expected ',' or ']'")),
            }
        }
    }

    /// A string with minimal escapes; returns its raw bytes between the quotes (canonical
    /// escapes only, so they decode unambiguously for key comparison).
    fn string(&mut self) -> Result<&'a [u8], String> {
        self.expect(b'"')?;
        let start = self.pos;
        loop {
            let Some(b) = self.peek() else {
                return Err(self.bad("an unterminated string"));
            };
            match b {
                b'"' => break,
                b'\\' => self.escape()?,
                0x00..=0x1F => return Err(self.bad("a control character that is not escaped")),
                _ => self.pos += 1,
            }
        }
        let raw = &self.bytes[start..self.pos];
        // Escapes are ASCII, so the raw bytes are UTF-8 exactly when the string is.
        if std::str::from_utf8(raw).is_err() {
            self.pos = start;
            return Err(self.bad("a string that is not UTF-8"));
        }
        self.pos += 1;
        Ok(raw)
    }

    /// One escape: `\"`, `\\`, the five short forms, or `\u00xx` (lowercase) for a control
    /// character without a short form. Anything else is valid JSON but not canonical.
    fn escape(&mut self) -> Result<(), String> {
        let Some(&e) = self.bytes.get(self.pos + 1) else {
            return Err(self.bad("an unterminated escape"));
        };
        match e {
            b'"' | b'\\' | b'b' | b'f' | b'n' | b'r' | b't' => self.pos += 2,
            b'u' => {
                let hex = self
                    .bytes
                    .get(self.pos + 2..self.pos + 6)
                    .ok_or_else(|| self.bad("an unterminated \\u escape"))?;
                let lower = hex
                    .iter()
                    .all(|c| c.is_ascii_digit() || (b'a'..=b'f').contains(c));
                let code = std::str::from_utf8(hex)
                    .ok()
                    .and_then(|h| u32::from_str_radix(h, 16).ok());
                match code {
                    Some(c) if lower && c < 0x20 && !matches!(c, 0x08 | 0x09 | 0x0A | 0x0C | 0x0D) => {
                        self.pos += 6
                    }
                    _ => {
                        return Err(self.bad(
                            "an escape the canonical form does not use (\\u00xx, lowercase, only for control characters without a short escape)",
                        ))
                    }
                }
            }
            _ => return Err(self.bad("an escape the canonical form does not use")),
        }
        Ok(())
    }

    /// A number as ECMAScript prints the double it denotes; integers written as plain digits
    /// at most 2^53 − 1 in magnitude.
    fn number(&mut self) -> Result<(), String> {
        let start = self.pos;
        while matches!(
            self.peek(),
            Some(b'-' | b'+' | b'.' | b'e' | b'E' | b'0'..=b'9')
        ) {
            self.pos += 1;
        }
        // Invariant: the token is ASCII.
        let token = std::str::from_utf8(&self.bytes[start..self.pos]).expect("ASCII");
        let digits = token.strip_prefix('-').unwrap_or(token);
        let ok = if digits.bytes().all(|b| b.is_ascii_digit()) {
            // An integer: no leading zero, no -0, within the exact range.
            !digits.is_empty()
                && (digits == "0" || !digits.starts_with('0'))
                && token != "-0"
                && digits.len() <= 16
                && digits.parse::<u64>().is_ok_and(|v| v <= MAX_SAFE_INTEGER)
        } else {
            token
                .parse::<f64>()
                .is_ok_and(|f| f.is_finite() && f != 0.0 && ecmascript_number(f) == token)
        };
        if ok {
            Ok(())
        } else {
            self.pos = start;
            Err(self.bad(&format!(
                "number {token:?} is not in the ECMAScript form of RFC 8785 (or is an integer beyond 2^53 - 1)"
            )))
        }
    }
}

/// Orders two canonical raw strings by the UTF-16 code units of their decoded text.
fn utf16_order(a: &[u8], b: &[u8]) -> Ordering {
    decoded(a)
        .flat_map(utf16_units)
        .cmp(decoded(b).flat_map(utf16_units))
}

fn utf16_units(c: char) -> impl Iterator<Item = u16> {
    let mut buf = [0u16; 2];
    let n = c.encode_utf16(&mut buf).len();
    buf.into_iter().take(n)
}

/// The characters of a canonical raw string (checked by [`Checker::string`]).
fn decoded(raw: &[u8]) -> impl Iterator<Item = char> + '_ {
    // Invariant: the checker verified the raw bytes are UTF-8 and every escape canonical.
    let text = std::str::from_utf8(raw).expect("checked UTF-8");
    let mut chars = text.chars();
    std::iter::from_fn(move || {
        let c = chars.next()?;
        if c != '\\' {
            return Some(c);
        }
        Some(match chars.next()? {
            'b' => '\u{8}',
            'f' => '\u{c}',
            'n' => '\n',
            'r' => '\r',
            't' => '\t',
            'u' => {
                let hex: String = chars.by_ref().take(4).collect();
                // Invariant: checked to be 4 lowercase hex digits below 0x20.
                char::from_u32(u32::from_str_radix(&hex, 16).expect("hex")).expect("below 0x20")
            }
            other => other, // `\"` and `\\`
        })
    })
}
