//! CoLa-B (binary) fields: big-endian, packed, no padding (spec §3).
//!
//! The width of the string length inside `LMDscandata` (name and comment blocks) is
//! unconfirmed in CoLa-B (spec §5.5: uint8 per one SICK manual, 2 bytes per snark). We use
//! uint16, the width of every other CoLa-B string and the one that reads snark's two bytes;
//! no real binary capture with a name block exists to settle it.

use crate::error::FrameError;
use crate::fields::{FieldReader, FieldWriter};

/// Reads fields from `frame[pos..end]`; offsets in errors are relative to the frame start.
pub(crate) struct BinReader<'a> {
    pub frame: &'a [u8],
    pub pos: usize,
    pub end: usize,
}

impl BinReader<'_> {
    #[inline]
    fn take<const N: usize>(&mut self, field: &'static str) -> Result<[u8; N], FrameError> {
        if self.end - self.pos < N {
            return Err(FrameError::end(self.pos, field));
        }
        let mut b = [0u8; N];
        b.copy_from_slice(&self.frame[self.pos..self.pos + N]);
        self.pos += N;
        Ok(b)
    }

    fn bytes(&mut self, n: usize, field: &'static str) -> Result<&[u8], FrameError> {
        if self.end - self.pos < n {
            return Err(FrameError::end(self.pos, field));
        }
        let s = &self.frame[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn ascii(&mut self, n: usize, field: &'static str) -> Result<String, FrameError> {
        let at = self.pos;
        let b = self.bytes(n, field)?;
        match std::str::from_utf8(b) {
            Ok(s) if b.iter().all(|c| (0x20..0x7f).contains(c)) => Ok(s.to_string()),
            _ => Err(FrameError::token(at, field, b, "not printable ASCII")),
        }
    }
}

impl FieldReader for BinReader<'_> {
    fn u8(&mut self, field: &'static str) -> Result<u8, FrameError> {
        Ok(self.take::<1>(field)?[0])
    }
    fn u16(&mut self, field: &'static str) -> Result<u16, FrameError> {
        Ok(u16::from_be_bytes(self.take(field)?))
    }
    fn u32(&mut self, field: &'static str) -> Result<u32, FrameError> {
        Ok(u32::from_be_bytes(self.take(field)?))
    }
    fn i32(&mut self, field: &'static str) -> Result<i32, FrameError> {
        Ok(i32::from_be_bytes(self.take(field)?))
    }
    fn f32(&mut self, field: &'static str) -> Result<f32, FrameError> {
        Ok(f32::from_be_bytes(self.take(field)?))
    }
    fn fixed_str(&mut self, len: usize, field: &'static str) -> Result<String, FrameError> {
        self.ascii(len, field)
    }
    fn string(&mut self, field: &'static str) -> Result<String, FrameError> {
        let n = self.u16(field)? as usize;
        self.ascii(n, field)
    }
    fn values(
        &mut self,
        n: usize,
        wide: bool,
        field: &'static str,
    ) -> Result<Vec<u16>, FrameError> {
        let b = self.bytes(if wide { 2 * n } else { n }, field)?;
        Ok(if wide {
            b.chunks_exact(2)
                .map(|c| u16::from_be_bytes([c[0], c[1]]))
                .collect()
        } else {
            b.iter().map(|&v| v as u16).collect()
        })
    }
    fn offset(&self) -> usize {
        self.pos
    }
    fn end(&self) -> usize {
        self.end
    }
}

/// Appends big-endian fields to a buffer.
pub(crate) struct BinWriter<'a>(pub &'a mut Vec<u8>);

impl FieldWriter for BinWriter<'_> {
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn u16(&mut self, v: u16) {
        self.0.extend_from_slice(&v.to_be_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_be_bytes());
    }
    fn i32(&mut self, v: i32) {
        self.0.extend_from_slice(&v.to_be_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.0.extend_from_slice(&v.to_be_bytes());
    }
    fn fixed_str(&mut self, s: &str) {
        self.0.extend_from_slice(s.as_bytes());
    }
    fn string(&mut self, s: &str) {
        self.u16(s.len() as u16);
        self.0.extend_from_slice(s.as_bytes());
    }
    fn values(&mut self, v: &[u16], wide: bool) {
        if wide {
            self.0.reserve(2 * v.len());
            v.iter()
                .for_each(|x| self.0.extend_from_slice(&x.to_be_bytes()));
        } else {
            self.0.extend(v.iter().map(|&x| x as u8));
        }
    }
}
