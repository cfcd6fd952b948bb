//! CoLa-A (ASCII) fields (spec §2): one token per scalar, separated by exactly one space.
//! The device writes upper-case hex without leading zeros, signed values as two's complement
//! of the field's width, reals as the 8 hex digits of their IEEE-754 bits. A host may also
//! write `+123` / `-123` decimals and leading zeros; the reader accepts those too.
//! Strings are a hex length, one space, then exactly that many raw characters (which may
//! contain spaces), so the reader tokenises lazily instead of splitting on spaces.

use crate::error::FrameError;
use crate::fields::{FieldReader, FieldWriter};

/// Reads tokens from `frame[pos..end]` (`end` is the ETX); every token after the command
/// name is preceded by exactly one space.
pub(crate) struct TextReader<'a> {
    pub frame: &'a [u8],
    pub pos: usize,
    pub end: usize,
}

#[inline]
fn hex_digit(c: u8) -> Option<u64> {
    match c {
        b'0'..=b'9' => Some((c - b'0') as u64),
        b'A'..=b'F' => Some((c - b'A' + 10) as u64),
        b'a'..=b'f' => Some((c - b'a' + 10) as u64),
        _ => None,
    }
}

/// Parses hex digits; `None` on a non-digit or a value above `max`.
#[inline]
fn parse_hex(tok: &[u8], max: u64) -> Result<u64, &'static str> {
    let mut v: u64 = 0;
    for &c in tok {
        let d = hex_digit(c).ok_or("not a hex digit")?;
        v = (v << 4) | d;
        if v > max {
            return Err("value too large for the field");
        }
    }
    Ok(v)
}

fn parse_dec(tok: &[u8], max: u64) -> Result<u64, &'static str> {
    if tok.is_empty() {
        return Err("sign without digits");
    }
    let mut v: u64 = 0;
    for &c in tok {
        if !c.is_ascii_digit() {
            return Err("not a decimal digit");
        }
        v = v * 10 + (c - b'0') as u64;
        if v > max {
            return Err("value too large for the field");
        }
    }
    Ok(v)
}

impl<'a> TextReader<'a> {
    /// The next token: one separating space, then bytes up to the next space or ETX.
    #[inline]
    fn token(&mut self, field: &'static str) -> Result<(usize, &'a [u8]), FrameError> {
        if self.pos >= self.end {
            return Err(FrameError::end(self.pos, field));
        }
        if self.frame[self.pos] != b' ' {
            return Err(FrameError::token(
                self.pos,
                field,
                &self.frame[self.pos..self.end.min(self.pos + 8)],
                "expected one space before the token",
            ));
        }
        let start = self.pos + 1;
        let mut i = start;
        while i < self.end && self.frame[i] != b' ' {
            i += 1;
        }
        if i == start {
            return Err(if start >= self.end {
                FrameError::end(start, field)
            } else {
                FrameError::token(start, field, b"", "empty token (two spaces)")
            });
        }
        self.pos = i;
        Ok((start, &self.frame[start..i]))
    }

    fn unsigned(&mut self, max: u64, field: &'static str) -> Result<u64, FrameError> {
        let (at, tok) = self.token(field)?;
        let r = match tok[0] {
            b'+' => parse_dec(&tok[1..], max),
            b'-' => Err("negative value for an unsigned field"),
            _ => parse_hex(tok, max),
        };
        r.map_err(|why| FrameError::token(at, field, tok, why))
    }
}

impl FieldReader for TextReader<'_> {
    fn u8(&mut self, field: &'static str) -> Result<u8, FrameError> {
        Ok(self.unsigned(u8::MAX as u64, field)? as u8)
    }
    fn u16(&mut self, field: &'static str) -> Result<u16, FrameError> {
        Ok(self.unsigned(u16::MAX as u64, field)? as u16)
    }
    fn u32(&mut self, field: &'static str) -> Result<u32, FrameError> {
        Ok(self.unsigned(u32::MAX as u64, field)? as u32)
    }
    fn i32(&mut self, field: &'static str) -> Result<i32, FrameError> {
        let (at, tok) = self.token(field)?;
        let r = match tok[0] {
            b'+' => parse_dec(&tok[1..], i32::MAX as u64).map(|v| v as i32),
            b'-' => parse_dec(&tok[1..], 1 << 31).map(|v| (-(v as i64)) as i32),
            // Two's complement of the 32-bit field.
            _ => parse_hex(tok, u32::MAX as u64).map(|v| v as u32 as i32),
        };
        r.map_err(|why| FrameError::token(at, field, tok, why))
    }
    fn f32(&mut self, field: &'static str) -> Result<f32, FrameError> {
        let (at, tok) = self.token(field)?;
        let r = match tok[0] {
            b'+' | b'-' => std::str::from_utf8(tok)
                .ok()
                .and_then(|s| s.parse::<f32>().ok())
                .ok_or("not a decimal real"),
            _ => parse_hex(tok, u32::MAX as u64).map(|v| f32::from_bits(v as u32)),
        };
        r.map_err(|why| FrameError::token(at, field, tok, why))
    }
    fn fixed_str(&mut self, len: usize, field: &'static str) -> Result<String, FrameError> {
        let (at, tok) = self.token(field)?;
        if tok.len() != len {
            return Err(FrameError::token(
                at,
                field,
                tok,
                format!("expected {len} characters"),
            ));
        }
        Ok(String::from_utf8_lossy(tok).into_owned())
    }
    fn string(&mut self, field: &'static str) -> Result<String, FrameError> {
        let n = self.u16(field)? as usize;
        // One space, then exactly n raw characters.
        if self.pos >= self.end || self.frame[self.pos] != b' ' {
            return Err(FrameError::end(self.pos, field));
        }
        let start = self.pos + 1;
        if self.end - start < n {
            return Err(FrameError::end(self.end, field));
        }
        let s = &self.frame[start..start + n];
        if let Some(i) = s.iter().position(|c| !(0x20..0x7f).contains(c)) {
            return Err(FrameError::token(
                start + i,
                field,
                s,
                "not printable ASCII",
            ));
        }
        self.pos = start + n;
        Ok(String::from_utf8_lossy(s).into_owned())
    }
    fn values(
        &mut self,
        n: usize,
        wide: bool,
        field: &'static str,
    ) -> Result<Vec<u16>, FrameError> {
        let max = if wide {
            u16::MAX as u64
        } else {
            u8::MAX as u64
        };
        let mut out = Vec::with_capacity(n.min((self.end - self.pos) / 2 + 1));
        for _ in 0..n {
            out.push(self.unsigned(max, field)? as u16);
        }
        Ok(out)
    }
    fn offset(&self) -> usize {
        self.pos
    }
    fn end(&self) -> usize {
        self.end
    }
}

/// Appends ` TOKEN` for each field.
pub(crate) struct TextWriter<'a>(pub &'a mut Vec<u8>);

const HEX: &[u8; 16] = b"0123456789ABCDEF";

impl TextWriter<'_> {
    /// Upper-case hex without leading zeros (`0` for zero), after one space.
    #[inline]
    fn hex(&mut self, v: u32) {
        self.0.push(b' ');
        let digits = if v == 0 {
            1
        } else {
            (32 - v.leading_zeros()).div_ceil(4)
        };
        for k in (0..digits).rev() {
            self.0.push(HEX[((v >> (4 * k)) & 0xF) as usize]);
        }
    }
}

impl FieldWriter for TextWriter<'_> {
    fn u8(&mut self, v: u8) {
        self.hex(v as u32);
    }
    fn u16(&mut self, v: u16) {
        self.hex(v as u32);
    }
    fn u32(&mut self, v: u32) {
        self.hex(v);
    }
    fn i32(&mut self, v: i32) {
        self.hex(v as u32);
    }
    fn f32(&mut self, v: f32) {
        // Reals always have 8 digits (spec §2: `00000000` = 0.0).
        let bits = v.to_bits();
        self.0.push(b' ');
        for k in (0..8).rev() {
            self.0.push(HEX[((bits >> (4 * k)) & 0xF) as usize]);
        }
    }
    fn fixed_str(&mut self, s: &str) {
        self.0.push(b' ');
        self.0.extend_from_slice(s.as_bytes());
    }
    fn string(&mut self, s: &str) {
        self.hex(s.len() as u32);
        self.0.push(b' ');
        self.0.extend_from_slice(s.as_bytes());
    }
    fn values(&mut self, v: &[u16], _wide: bool) {
        self.0.reserve(5 * v.len());
        v.iter().for_each(|&x| self.hex(x as u32));
    }
}
