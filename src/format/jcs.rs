//! Canonical JSON per RFC 8785 (JCS), the manifest's encoding (SPEC.md §5.1): members sorted by
//! their keys' UTF-16 code units, no whitespace, minimal string escapes, and numbers as
//! ECMAScript prints them (shortest round-trip digits), with integers limited to ±(2^53 − 1) so
//! every number is exactly an IEEE double.

use serde_json::{Number, Value};

/// The largest integer magnitude a canonical number may have (JCS / I-JSON).
pub const MAX_SAFE_INTEGER: u64 = (1 << 53) - 1;

/// The canonical bytes of `value`; fails on a number JCS cannot represent (an integer beyond
/// ±(2^53 − 1); serde_json values hold no NaN or infinity).
pub fn to_canonical(value: &Value) -> Result<Vec<u8>, String> {
    let mut out = Vec::new();
    write_value(value, &mut out, &mut String::new())?;
    Ok(out)
}

/// Whether `bytes` are exactly the canonical form of the JSON they hold, checked in one pass
/// over the bytes without building a value; `Err` says where the first violation is (or why
/// they are not JSON).
pub use super::jcs_check::check_canonical;

/// Writes `value`, found at member `path` (for errors: `shards[0].rows`).
fn write_value(value: &Value, out: &mut Vec<u8>, path: &mut String) -> Result<(), String> {
    let len = path.len();
    match value {
        Value::Null => out.extend_from_slice(b"null"),
        Value::Bool(b) => out.extend_from_slice(if *b { b"true" } else { b"false" }),
        Value::Number(n) => write_number(n, out).map_err(|e| format!("member `{path}`: {e}"))?,
        Value::String(s) => write_string(s, out),
        Value::Array(items) => {
            out.push(b'[');
            for (i, v) in items.iter().enumerate() {
                if i > 0 {
                    out.push(b',');
                }
                path.push_str(&format!("[{i}]"));
                write_value(v, out, path)?;
                path.truncate(len);
            }
            out.push(b']');
        }
        Value::Object(map) => {
            let mut members: Vec<(&String, &Value)> = map.iter().collect();
            members.sort_by(|a, b| a.0.encode_utf16().cmp(b.0.encode_utf16()));
            out.push(b'{');
            for (i, (k, v)) in members.into_iter().enumerate() {
                if i > 0 {
                    out.push(b',');
                }
                write_string(k, out);
                out.push(b':');
                if !path.is_empty() {
                    path.push('.');
                }
                path.push_str(k);
                write_value(v, out, path)?;
                path.truncate(len);
            }
            out.push(b'}');
        }
    }
    Ok(())
}

fn write_string(s: &str, out: &mut Vec<u8>) {
    out.push(b'"');
    for c in s.chars() {
        match c {
            '"' => out.extend_from_slice(b"\\\""),
            '\\' => out.extend_from_slice(b"\\\\"),
            '\u{8}' => out.extend_from_slice(b"\\b"),
            '\u{9}' => out.extend_from_slice(b"\\t"),
            '\u{a}' => out.extend_from_slice(b"\\n"),
            '\u{c}' => out.extend_from_slice(b"\\f"),
            '\u{d}' => out.extend_from_slice(b"\\r"),
            c if (c as u32) < 0x20 => {
                out.extend_from_slice(format!("\\u{:04x}", c as u32).as_bytes())
            }
            c => {
                let mut buf = [0u8; 4];
                out.extend_from_slice(c.encode_utf8(&mut buf).as_bytes());
            }
        }
    }
    out.push(b'"');
}

fn write_number(n: &Number, out: &mut Vec<u8>) -> Result<(), String> {
    if let Some(u) = n.as_u64() {
        if u > MAX_SAFE_INTEGER {
            return Err(format!(
                "integer {u} exceeds 2^53 - 1, the largest exact JSON number (RFC 8785)"
            ));
        }
        out.extend_from_slice(u.to_string().as_bytes());
    } else if let Some(i) = n.as_i64() {
        if i.unsigned_abs() > MAX_SAFE_INTEGER {
            return Err(format!(
                "integer {i} exceeds ±(2^53 - 1), the largest exact JSON number (RFC 8785)"
            ));
        }
        out.extend_from_slice(i.to_string().as_bytes());
    } else {
        // Invariant: a serde_json number is u64, i64 or a finite f64.
        let f = n.as_f64().expect("a JSON number is u64, i64 or f64");
        let text = ecmascript_number(f);
        // A double of magnitude 2^53 to 1e21 prints as plain digits: an integer beyond the
        // exact range, which the canonical form has no way to write (SPEC.md §5.1).
        if f.abs() > MAX_SAFE_INTEGER as f64 && !text.contains(['.', 'e']) {
            return Err(format!(
                "number {text} is an integer beyond 2^53 - 1, the largest exact JSON number (RFC 8785)"
            ));
        }
        out.extend_from_slice(text.as_bytes());
    }
    Ok(())
}

/// ECMAScript's `Number.prototype.toString` for a finite double (ECMA-262 §6.1.6.1.20), the
/// number form of RFC 8785: the shortest digits that round-trip, placed by their exponent.
pub fn ecmascript_number(f: f64) -> String {
    if f == 0.0 {
        return "0".into();
    }
    let sign = if f < 0.0 { "-" } else { "" };
    // Rust's `{:e}` prints the shortest round-trip digits: "d.ddde[-]x".
    let sci = format!("{:e}", f.abs());
    // Invariant: `{:e}` of a finite nonzero double always has a mantissa, an `e` and an exponent.
    let (mantissa, exp) = sci.split_once('e').expect("scientific notation");
    let exp: i32 = exp.parse().expect("decimal exponent");
    let digits: String = mantissa.chars().filter(|c| *c != '.').collect();
    let k = digits.len() as i32;
    let n = exp + 1;
    let body = if k <= n && n <= 21 {
        format!("{digits}{}", "0".repeat((n - k) as usize))
    } else if 0 < n && n <= 21 {
        format!("{}.{}", &digits[..n as usize], &digits[n as usize..])
    } else if -6 < n && n <= 0 {
        format!("0.{}{digits}", "0".repeat((-n) as usize))
    } else {
        let e = n - 1;
        let e_sign = if e < 0 { "-" } else { "+" };
        let mantissa = if k == 1 {
            digits.clone()
        } else {
            format!("{}.{}", &digits[..1], &digits[1..])
        };
        format!("{mantissa}e{e_sign}{}", e.abs())
    };
    format!("{sign}{body}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_match_ecmascript() {
        // RFC 8785 Appendix B and ECMAScript examples.
        let cases = [
            (0.0, "0"),
            (-0.0, "0"),
            (1.0, "1"),
            (5.0, "5"),
            (-1.5, "-1.5"),
            (0.1, "0.1"),
            (1e21, "1e+21"),
            (1e20, "100000000000000000000"),
            (123456789012345680000.0, "123456789012345680000"),
            (1e-6, "0.000001"),
            (1e-7, "1e-7"),
            (1.5e-7, "1.5e-7"),
            (4.35, "4.35"),
            (0.002, "0.002"),
            (9007199254740992.0, "9007199254740992"),
            (5e-324, "5e-324"),
            (1.7976931348623157e308, "1.7976931348623157e+308"),
            (333333333.3333333, "333333333.3333333"),
            (-1e-7, "-1e-7"),
        ];
        for (f, want) in cases {
            assert_eq!(ecmascript_number(f), want, "{f:?}");
        }
    }

    fn next(seed: &mut u64) -> usize {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (*seed >> 33) as usize
    }

    /// A small JSON value from `seed`: every kind, nested, with keys that need UTF-16 order.
    fn value(seed: &mut u64, depth: u32) -> Value {
        let keys = ["a", "b", "é", "😀", "\u{ffff}", "\n", "\"", "A", ""];
        let strings = ["", "x", "\u{1f}", "\u{7f}", "/", "\\", "€", "\t"];
        match next(seed) % if depth == 0 { 6 } else { 8 } {
            0 => Value::Null,
            1 => Value::Bool(next(seed).is_multiple_of(2)),
            2 => Value::from(next(seed) as i64 - (1 << 30)),
            3 => Value::from([0.1, 1e21, 1e-7, -2.5, 5e-324, 123.25][next(seed) % 6]),
            4 => Value::from(strings[next(seed) % strings.len()]),
            5 => Value::from(MAX_SAFE_INTEGER),
            6 => {
                let n = next(seed) % 4;
                Value::Array((0..n).map(|_| value(seed, depth - 1)).collect())
            }
            _ => {
                let n = next(seed) % 4;
                let mut map = serde_json::Map::new();
                for _ in 0..n {
                    let k = keys[next(seed) % keys.len()].to_string();
                    map.insert(k, value(seed, depth - 1));
                }
                Value::Object(map)
            }
        }
    }

    #[test]
    fn the_byte_check_agrees_with_the_definition() {
        // Canonical means: equal to the canonical form of the value it parses to.
        let defined = |b: &[u8]| {
            serde_json::from_slice::<Value>(b)
                .ok()
                .and_then(|v| to_canonical(&v).ok())
                .is_some_and(|c| c == b)
        };
        let mut seed = 7u64;
        let mut accepted = 0;
        for _ in 0..3000 {
            let v = value(&mut seed, 3);
            let good = to_canonical(&v).unwrap();
            assert!(
                check_canonical(&good).is_ok(),
                "{}",
                String::from_utf8_lossy(&good)
            );
            // One edit: a flip, an inserted byte or a removed byte.
            let mut b = good.clone();
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
            let at = (seed >> 33) as usize % (b.len() + 1);
            match (seed >> 20) % 3 {
                0 if at < b.len() => b[at] ^= 1 << ((seed >> 10) % 8),
                1 => b.insert(at, b" 0,:\"-.e"[(seed >> 12) as usize % 8]),
                _ if at < b.len() => drop(b.remove(at)),
                _ => {}
            }
            assert_eq!(
                check_canonical(&b).is_ok(),
                defined(&b),
                "{}",
                String::from_utf8_lossy(&b)
            );
            accepted += usize::from(b != good && defined(&b));
        }
        assert!(accepted > 0, "some edits give another canonical value");
    }

    #[test]
    fn canonical_form_and_its_check() {
        let v: Value = serde_json::from_str(
            r#"{"b":[1,2.5,"\u001f\n\u00e9\/"],"a":{"\u00e9":1,"z":null},"€":true,"😀":false}"#,
        )
        .unwrap();
        let c = to_canonical(&v).unwrap();
        assert_eq!(
            String::from_utf8(c.clone()).unwrap(),
            "{\"a\":{\"z\":null,\"é\":1},\"b\":[1,2.5,\"\\u001f\\né/\"],\"€\":true,\"😀\":false}"
        );
        assert!(check_canonical(&c).is_ok());
        for bad in [
            &b"{\"a\": 1}"[..],
            b"{\"a\":1.0}",
            b"{\"a\":\"\\/\"}",
            b"{\"b\":1,\"a\":2}",
            b"{\"a\":1,\"a\":1}",
            b"{\"a\":-0}",
            b"{\"a\":1e2}",
            b"{\"a\":9007199254740993}",
            b"{\"a\":9007199254740992}",
            b"{\"a\":100000000000000000000}",
            b"{\"a\":18446744073709551616}",
            b"{\"a\":-100000000000000000000}",
            b"{\"a\":\"\\u00e9\"}",
            b"{\"a\":1}\n",
        ] {
            assert!(
                check_canonical(bad).is_err(),
                "{}",
                String::from_utf8_lossy(bad)
            );
        }
        // Beyond the exact integers only the exponent form (1e+21 and up) can be written.
        assert!(check_canonical(b"{\"a\":1e+21}").is_ok());
        // A key outside the BMP sorts by its surrogates, above U+E000..U+FFFF (JCS, not code points).
        let v: Value = serde_json::from_str(r#"{"😀":1,"\uffff":2}"#).unwrap();
        assert_eq!(
            String::from_utf8(to_canonical(&v).unwrap()).unwrap(),
            "{\"😀\":1,\"\u{ffff}\":2}"
        );
    }
}
