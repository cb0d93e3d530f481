//! The text arguments of protocol 0 (ints, floats, quoted strings, raw-unicode-escape) and
//! Python's arbitrary-size ints.

/// Python refuses to convert ints of more decimal digits than this to str (its
/// `sys.int_info.default_max_str_digits`); so do we, both ways.
pub(crate) const MAX_INT_DIGITS: usize = 4300;

/// A Python int: small, or in decimal.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum Int {
    Small(i64),
    Big(String),
}

/// Why a text argument could not be parsed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum TextError {
    Invalid(String),
    TooManyDigits(usize),
}

/// The argument of INT or LONG: an optional sign and decimal digits, surrounding whitespace
/// allowed as Python's `int()` does; LONG's trailing `L` is stripped by the caller.
pub(crate) fn parse_int(text: &[u8]) -> Result<Int, TextError> {
    let invalid = || TextError::Invalid(format!("{:?} is not an integer", lossy(text)));
    let t = text.trim_ascii();
    let (negative, digits) = match t.split_first() {
        Some((b'-', rest)) => (true, rest),
        Some((b'+', rest)) => (false, rest),
        _ => (false, t),
    };
    if digits.is_empty() || !digits.iter().all(u8::is_ascii_digit) {
        return Err(invalid());
    }
    let first_nonzero = digits.iter().position(|&d| d != b'0');
    let digits = match first_nonzero {
        Some(i) => digits.get(i..).unwrap_or_default(),
        None => return Ok(Int::Small(0)),
    };
    if digits.len() > MAX_INT_DIGITS {
        return Err(TextError::TooManyDigits(digits.len()));
    }
    // ASCII digits: valid UTF-8.
    let s: String = digits.iter().map(|&d| d as char).collect();
    let signed = if negative { format!("-{s}") } else { s };
    Ok(match signed.parse::<i64>() {
        Ok(i) => Int::Small(i),
        Err(_) => Int::Big(signed),
    })
}

/// The argument of FLOAT, as Python's `float()` reads it.
pub(crate) fn parse_float(text: &[u8]) -> Result<f64, TextError> {
    let t = std::str::from_utf8(text.trim_ascii())
        .map_err(|_| TextError::Invalid(format!("{:?} is not a float", lossy(text))))?;
    t.parse::<f64>()
        .map_err(|_| TextError::Invalid(format!("{:?} is not a float", lossy(t.as_bytes()))))
}

/// The argument of LONG1 and LONG4: a little-endian two's complement int.
pub(crate) fn long_from_bytes(b: &[u8]) -> Result<Int, TextError> {
    if b.len() <= 8 {
        let mut buf = [0u8; 8];
        let negative = b.last().is_some_and(|&x| x & 0x80 != 0);
        if negative {
            buf = [0xff; 8];
        }
        for (dst, src) in buf.iter_mut().zip(b) {
            *dst = *src;
        }
        return Ok(Int::Small(i64::from_le_bytes(buf)));
    }
    // ~ log10(256) = 2.41 digits per byte: refuse what Python would not print either.
    if b.len().saturating_mul(241) / 100 > MAX_INT_DIGITS + 3 {
        return Err(TextError::TooManyDigits(b.len().saturating_mul(241) / 100));
    }
    let negative = b.last().is_some_and(|&x| x & 0x80 != 0);
    let mut mag = b.to_vec();
    if negative {
        // Two's complement negation: invert, add one.
        let mut carry = true;
        for x in mag.iter_mut() {
            let (v, c) = (!*x).overflowing_add(u8::from(carry));
            *x = v;
            carry = c;
        }
    }
    // Drop high zero bytes; what is left may still fit in i64 (e.g. 2**63 - 1 written in 9
    // bytes).
    while mag.last() == Some(&0) {
        mag.pop();
    }
    if mag.len() <= 8 {
        let mut buf = [0u8; 8];
        for (dst, src) in buf.iter_mut().zip(&mag) {
            *dst = *src;
        }
        let m = u64::from_le_bytes(buf);
        if !negative {
            if let Ok(i) = i64::try_from(m) {
                return Ok(Int::Small(i));
            }
        } else if m <= 1u64 << 63 {
            return Ok(Int::Small((m as i64).wrapping_neg()));
        }
    }
    let mut s = magnitude_to_decimal(&mag);
    if negative {
        s.insert(0, '-');
    }
    Ok(Int::Big(s))
}

/// A little-endian unsigned magnitude in decimal.
fn magnitude_to_decimal(le: &[u8]) -> String {
    // Base-2^32 limbs, most significant first; divide by 10^9 repeatedly.
    let mut limbs: Vec<u32> = le
        .chunks(4)
        .map(|c| {
            let mut buf = [0u8; 4];
            for (d, s) in buf.iter_mut().zip(c) {
                *d = *s;
            }
            u32::from_le_bytes(buf)
        })
        .rev()
        .collect();
    let mut groups: Vec<u32> = Vec::new();
    while limbs.iter().any(|&l| l != 0) {
        let mut rem: u64 = 0;
        for l in limbs.iter_mut() {
            let cur = (rem << 32) | u64::from(*l);
            *l = (cur / 1_000_000_000) as u32;
            rem = cur % 1_000_000_000;
        }
        groups.push(rem as u32);
        while limbs.first() == Some(&0) {
            limbs.remove(0);
        }
    }
    let mut out = String::new();
    for (i, g) in groups.iter().rev().enumerate() {
        if i == 0 {
            out.push_str(&g.to_string());
        } else {
            out.push_str(&format!("{g:09}"));
        }
    }
    if out.is_empty() {
        out.push('0');
    }
    out
}

/// The argument of STRING: a quoted Python 2 `str` literal, decoded as
/// `codecs.escape_decode` does.
pub(crate) fn unquote_string(text: &[u8]) -> Result<Vec<u8>, TextError> {
    let inner = match (text.first(), text.last()) {
        (Some(&q), Some(&e)) if text.len() >= 2 && q == e && (q == b'\'' || q == b'"') => {
            text.get(1..text.len() - 1).unwrap_or_default()
        }
        _ => {
            return Err(TextError::Invalid(
                "the STRING opcode argument must be quoted".into(),
            ))
        }
    };
    let mut out = Vec::with_capacity(inner.len());
    let mut i = 0;
    while let Some(&c) = inner.get(i) {
        i += 1;
        if c != b'\\' {
            out.push(c);
            continue;
        }
        let Some(&e) = inner.get(i) else {
            return Err(TextError::Invalid("\\ at end of string".into()));
        };
        i += 1;
        match e {
            b'\n' => {}
            b'\\' => out.push(b'\\'),
            b'\'' => out.push(b'\''),
            b'"' => out.push(b'"'),
            b'a' => out.push(0x07),
            b'b' => out.push(0x08),
            b'f' => out.push(0x0c),
            b'n' => out.push(b'\n'),
            b'r' => out.push(b'\r'),
            b't' => out.push(b'\t'),
            b'v' => out.push(0x0b),
            b'0'..=b'7' => {
                let mut v = u32::from(e - b'0');
                for _ in 0..2 {
                    match inner.get(i) {
                        Some(&d @ b'0'..=b'7') => {
                            v = v * 8 + u32::from(d - b'0');
                            i += 1;
                        }
                        _ => break,
                    }
                }
                out.push((v & 0xff) as u8);
            }
            b'x' => {
                let hex = inner
                    .get(i..i + 2)
                    .and_then(|h| std::str::from_utf8(h).ok())
                    .and_then(|h| u8::from_str_radix(h, 16).ok())
                    .ok_or_else(|| TextError::Invalid("invalid \\x escape".into()))?;
                i += 2;
                out.push(hex);
            }
            other => {
                out.push(b'\\');
                out.push(other);
            }
        }
    }
    Ok(out)
}

/// The argument of UNICODE: `raw-unicode-escape`: every byte is a Latin-1 character except
/// `\uXXXX` and `\UXXXXXXXX` after an odd number of backslashes.
pub(crate) fn raw_unicode_escape(text: &[u8]) -> Result<String, TextError> {
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    while let Some(&c) = text.get(i) {
        if c != b'\\' {
            out.push(char::from(c));
            i += 1;
            continue;
        }
        let run_start = i;
        while text.get(i) == Some(&b'\\') {
            out.push('\\');
            i += 1;
        }
        let odd = (i - run_start) % 2 == 1;
        let width = match text.get(i) {
            Some(b'u') if odd => 4,
            Some(b'U') if odd => 8,
            _ => continue,
        };
        out.pop();
        i += 1;
        let code = text
            .get(i..i + width)
            .and_then(|h| std::str::from_utf8(h).ok())
            .filter(|h| h.bytes().all(|b| b.is_ascii_hexdigit()))
            .and_then(|h| u32::from_str_radix(h, 16).ok())
            .ok_or_else(|| TextError::Invalid("truncated \\uXXXX escape".into()))?;
        let ch = char::from_u32(code).ok_or_else(|| {
            TextError::Invalid(format!(
                "\\u escape U+{code:04X} is not a character (lone surrogates are not supported)"
            ))
        })?;
        out.push(ch);
        i += width;
    }
    Ok(out)
}

/// Text for messages, cut short.
pub(crate) fn lossy(b: &[u8]) -> String {
    let s = String::from_utf8_lossy(b.get(..80).unwrap_or(b));
    if b.len() > 80 {
        format!("{s}...")
    } else {
        s.into_owned()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ints_parse_like_python() {
        assert_eq!(parse_int(b"42"), Ok(Int::Small(42)));
        assert_eq!(parse_int(b" -7 "), Ok(Int::Small(-7)));
        assert_eq!(parse_int(b"+0007"), Ok(Int::Small(7)));
        assert_eq!(parse_int(b"-9223372036854775808"), Ok(Int::Small(i64::MIN)));
        assert_eq!(
            parse_int(b"9223372036854775808"),
            Ok(Int::Big("9223372036854775808".into()))
        );
        assert_eq!(parse_int(b"-000"), Ok(Int::Small(0)));
        assert!(parse_int(b"").is_err());
        assert!(parse_int(b"1x").is_err());
        assert!(parse_int(b"-").is_err());
        let huge = vec![b'9'; MAX_INT_DIGITS + 1];
        assert_eq!(
            parse_int(&huge),
            Err(TextError::TooManyDigits(MAX_INT_DIGITS + 1))
        );
    }

    #[test]
    fn longs_from_twos_complement() {
        assert_eq!(long_from_bytes(b""), Ok(Int::Small(0)));
        assert_eq!(long_from_bytes(&[0xff]), Ok(Int::Small(-1)));
        assert_eq!(long_from_bytes(&[0x80, 0x00]), Ok(Int::Small(128)));
        assert_eq!(long_from_bytes(&[0x00, 0x80]), Ok(Int::Small(-32768)));
        // 2**63 (9 bytes), -2**63 - 1, 2**70, -2**70: as Python's int.to_bytes writes them.
        let mut b = vec![0u8; 8];
        b.push(0);
        b[7] = 0x80;
        assert_eq!(
            long_from_bytes(&b),
            Ok(Int::Big("9223372036854775808".into()))
        );
        let b = (-(1i128 << 63) - 1).to_le_bytes();
        assert_eq!(
            long_from_bytes(&b[..9]),
            Ok(Int::Big("-9223372036854775809".into()))
        );
        let b = (1i128 << 70).to_le_bytes();
        assert_eq!(
            long_from_bytes(&b[..9]),
            Ok(Int::Big("1180591620717411303424".into()))
        );
        let b = (-(1i128 << 70)).to_le_bytes();
        assert_eq!(
            long_from_bytes(&b[..9]),
            Ok(Int::Big("-1180591620717411303424".into()))
        );
        // i64::MIN in 9 bytes stays small.
        let b = i128::from(i64::MIN).to_le_bytes();
        assert_eq!(long_from_bytes(&b[..9]), Ok(Int::Small(i64::MIN)));
        let b = i128::MAX.to_le_bytes();
        assert_eq!(long_from_bytes(&b), Ok(Int::Big(i128::MAX.to_string())));
        assert!(matches!(
            long_from_bytes(&vec![1u8; 5000]),
            Err(TextError::TooManyDigits(_))
        ));
    }

    #[test]
    fn quoted_strings() {
        assert_eq!(unquote_string(b"'abc'"), Ok(b"abc".to_vec()));
        assert_eq!(
            unquote_string(br#""a\x00\n\\\'\101""#),
            Ok(b"a\x00\n\\'A".to_vec())
        );
        assert_eq!(unquote_string(b"'\\q'"), Ok(b"\\q".to_vec()));
        assert!(unquote_string(b"abc").is_err());
        assert!(unquote_string(b"'").is_err());
        assert!(unquote_string(b"'\\x4'").is_err());
        assert!(unquote_string(b"'\\'").is_err());
    }

    #[test]
    fn raw_unicode_escapes() {
        assert_eq!(raw_unicode_escape(b"ab\xe9"), Ok("ab\u{e9}".into()));
        assert_eq!(
            raw_unicode_escape(b"\\u6f22\\U0001F600"),
            Ok("\u{6f22}\u{1F600}".into())
        );
        assert_eq!(raw_unicode_escape(b"\\\\u0041"), Ok("\\\\u0041".into()));
        assert_eq!(raw_unicode_escape(b"\\x"), Ok("\\x".into()));
        assert!(raw_unicode_escape(b"\\u12").is_err());
        assert!(raw_unicode_escape(b"\\ud800").is_err());
    }

    #[test]
    fn floats() {
        assert_eq!(parse_float(b"1.5"), Ok(1.5));
        assert_eq!(parse_float(b"-inf"), Ok(f64::NEG_INFINITY));
        assert!(parse_float(b"nan").is_ok_and(f64::is_nan));
        assert!(parse_float(b"1.5.2").is_err());
    }
}
