//! Framing (spec §2, §3) and single-telegram encode / decode.
//!
//! CoLa-A: `02` text `03`. CoLa-B: `02 02 02 02`, u32 big-endian payload length L, L payload
//! bytes, XOR of the payload. A payload starts with the 3-character command type; for
//! `LMDscandata` a space, the name and a space follow, then the fields of §5.

use crate::colaa::{TextReader, TextWriter};
use crate::colab::{BinReader, BinWriter};
use crate::error::{EncodeError, ErrorKind, FrameError};
use crate::fields::{check_scan, read_scan_fields, write_scan_fields};
use crate::telegram::{Dialect, ScanData};

pub const STX: u8 = 0x02;
pub const ETX: u8 = 0x03;
pub const COLA_B_MAGIC: [u8; 4] = [STX; 4];
/// Largest CoLa-B payload accepted. An LMDscandata with five 16-bit and five 8-bit channels
/// of 65535 values would need ~1 MB; anything above is a corrupted length field.
pub const MAX_PAYLOAD: u64 = 1 << 20;

const SCAN_NAME: &[u8] = b"LMDscandata";

/// A decoded telegram.
// Most telegrams in a stream are scans, so boxing the large variant would only add an
// allocation per telegram.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug, PartialEq)]
pub enum Telegram {
    /// `sSN LMDscandata` or `sRA LMDscandata` with its fields.
    Scan(ScanData),
    /// Any other telegram, by name (`sSN LIDoutputstate`, `sEA LMDscandata`, `sFA`...).
    Other { name: String },
}

/// XOR of the bytes (CoLa-B checksum).
pub fn xor_checksum(bytes: &[u8]) -> u8 {
    // Folding 8 bytes at a time is several times faster than byte by byte.
    let mut chunks = bytes.chunks_exact(8);
    let mut acc = 0u64;
    for c in &mut chunks {
        acc ^= u64::from_ne_bytes(c.try_into().expect("8 bytes"));
    }
    let mut x = acc.to_ne_bytes().iter().fold(0u8, |a, b| a ^ b);
    for b in chunks.remainder() {
        x ^= b;
    }
    x
}

/// Wraps a payload into a frame of the dialect (for CoLa-A the payload is the text).
pub fn frame_payload(payload: &[u8], dialect: Dialect) -> Vec<u8> {
    let mut out = Vec::with_capacity(payload.len() + 9);
    match dialect {
        Dialect::ColaA => {
            out.push(STX);
            out.extend_from_slice(payload);
            out.push(ETX);
        }
        Dialect::ColaB => {
            out.extend_from_slice(&COLA_B_MAGIC);
            out.extend_from_slice(&(payload.len() as u32).to_be_bytes());
            out.extend_from_slice(payload);
            out.push(xor_checksum(payload));
        }
    }
    out
}

/// Encodes a scan as one complete frame, the bytes a scanner writes.
pub fn encode_scan(scan: &ScanData, dialect: Dialect) -> Result<Vec<u8>, EncodeError> {
    let mut out = Vec::new();
    encode_scan_into(scan, dialect, &mut out)?;
    Ok(out)
}

/// Appends one complete frame to `out` (a stream is frames back to back). On error nothing
/// is appended.
pub fn encode_scan_into(
    scan: &ScanData,
    dialect: Dialect,
    out: &mut Vec<u8>,
) -> Result<(), EncodeError> {
    check_scan(scan)?;
    let values: usize = scan
        .channels_16bit
        .iter()
        .chain(&scan.channels_8bit)
        .map(|c| c.data.len())
        .sum();
    let start = out.len();
    match dialect {
        Dialect::ColaA => {
            out.reserve(values * 5 + 256);
            out.push(STX);
            out.extend_from_slice(scan.command_type.as_bytes());
            out.push(b' ');
            out.extend_from_slice(SCAN_NAME);
            write_scan_fields(&mut TextWriter(out), scan);
            out.push(ETX);
        }
        Dialect::ColaB => {
            out.reserve(values * 2 + 256);
            out.extend_from_slice(&COLA_B_MAGIC);
            out.extend_from_slice(&[0; 4]);
            out.extend_from_slice(scan.command_type.as_bytes());
            out.push(b' ');
            out.extend_from_slice(SCAN_NAME);
            out.push(b' ');
            write_scan_fields(&mut BinWriter(out), scan);
            let len = out.len() - start - 8;
            out[start + 4..start + 8].copy_from_slice(&(len as u32).to_be_bytes());
            let x = xor_checksum(&out[start + 8..]);
            out.push(x);
        }
    }
    Ok(())
}

fn printable_name(b: &[u8]) -> String {
    b.iter()
        .take(40)
        .map(|&c| {
            if (0x21..0x7f).contains(&c) {
                c as char
            } else {
                '?'
            }
        })
        .collect()
}

/// Splits `payload` (CoLa-B payload or CoLa-A text) into command type and name; the name is
/// empty for `sFA`, whose error code follows the type directly.
fn command(payload: &[u8]) -> Option<(&[u8], &[u8])> {
    if payload.len() < 3 {
        return None;
    }
    let ty = &payload[..3];
    if payload.len() == 3 || payload[3] != b' ' {
        return Some((ty, &[]));
    }
    let rest = &payload[4..];
    let n = rest.iter().position(|&c| c == b' ').unwrap_or(rest.len());
    Some((ty, &rest[..n]))
}

/// The name under which a telegram is counted: `sSN LMDscandata`, `sFA`...
fn telegram_name(ty: &[u8], name: &[u8]) -> String {
    if name.is_empty() {
        printable_name(ty)
    } else {
        format!("{} {}", printable_name(ty), printable_name(name))
    }
}

fn is_scan(ty: &[u8], name: &[u8]) -> bool {
    name == SCAN_NAME && (ty == b"sSN" || ty == b"sRA")
}

/// Decodes the payload `frame[payload_start..payload_end]` of a frame whose framing was
/// already checked.
pub(crate) fn decode_framed(
    frame: &[u8],
    dialect: Dialect,
    payload_start: usize,
    payload_end: usize,
) -> Result<Telegram, FrameError> {
    let payload = &frame[payload_start..payload_end];
    let (ty, name) = command(payload).ok_or_else(|| {
        FrameError::new(
            payload_start,
            ErrorKind::NotCola {
                detail: format!("payload of {} bytes has no command type", payload.len()),
            },
        )
    })?;
    if !is_scan(ty, name) {
        return Ok(Telegram::Other {
            name: telegram_name(ty, name),
        });
    }
    let command_type = String::from_utf8_lossy(ty).into_owned();
    // Fields start right after "sSN LMDscandata".
    let after_name = payload_start + 4 + SCAN_NAME.len();
    match dialect {
        Dialect::ColaB => {
            if after_name >= payload_end || frame[after_name] != b' ' {
                return Err(FrameError::end(after_name, "version number"));
            }
            let mut r = BinReader {
                frame,
                pos: after_name + 1,
                end: payload_end,
            };
            read_scan_fields(&mut r, command_type).map(Telegram::Scan)
        }
        Dialect::ColaA => {
            let mut r = TextReader {
                frame,
                pos: after_name,
                end: payload_end,
            };
            read_scan_fields(&mut r, command_type).map(Telegram::Scan)
        }
    }
}

/// The string values of an answer such as `sRA DeviceIdent` (`name`, `version`) or
/// `sRA FirmwareVersion`: length-prefixed strings back to back after the name (CoLa-B: u16
/// length; CoLa-A: hex length, a space, the characters). `None` when the payload is not that.
pub fn answer_strings(frame: &[u8], dialect: Dialect) -> Option<Vec<String>> {
    use crate::fields::FieldReader;
    let (d, start, end) = check_frame(frame).ok()?;
    if d != dialect {
        return None;
    }
    let (_, name) = command(&frame[start..end])?;
    let after_name = start + 4 + name.len();
    let mut out = Vec::new();
    match dialect {
        Dialect::ColaB => {
            if after_name >= end || frame[after_name] != b' ' {
                return None;
            }
            let mut r = BinReader {
                frame,
                pos: after_name + 1,
                end,
            };
            while r.offset() < end {
                out.push(r.string("answer string").ok()?);
            }
        }
        Dialect::ColaA => {
            let mut r = TextReader {
                frame,
                pos: after_name,
                end,
            };
            while r.offset() < end {
                out.push(r.string("answer string").ok()?);
            }
        }
    }
    Some(out)
}

/// Checks the framing of one complete frame; returns the payload range.
pub(crate) fn check_frame(frame: &[u8]) -> Result<(Dialect, usize, usize), FrameError> {
    if frame.len() >= 4 && frame[..4] == COLA_B_MAGIC {
        if frame.len() < 9 {
            return Err(FrameError::new(
                frame.len(),
                ErrorKind::Truncated {
                    detail: format!("{} bytes, a CoLa-B frame has at least 9", frame.len()),
                },
            ));
        }
        let len = u32::from_be_bytes(frame[4..8].try_into().expect("4 bytes")) as u64;
        if len > MAX_PAYLOAD {
            return Err(FrameError::new(
                4,
                ErrorKind::Length {
                    length: len,
                    limit: MAX_PAYLOAD,
                },
            ));
        }
        let total = len as usize + 9;
        if frame.len() < total {
            return Err(FrameError::new(
                frame.len(),
                ErrorKind::Truncated {
                    detail: format!(
                        "length field says {total} bytes, only {} present",
                        frame.len()
                    ),
                },
            ));
        }
        if frame.len() > total {
            return Err(FrameError::new(
                total,
                ErrorKind::TrailingBytes {
                    count: (frame.len() - total) as u64,
                },
            ));
        }
        let computed = xor_checksum(&frame[8..total - 1]);
        let stored = frame[total - 1];
        if computed != stored {
            return Err(FrameError::new(
                total - 1,
                ErrorKind::Checksum { stored, computed },
            ));
        }
        Ok((Dialect::ColaB, 8, total - 1))
    } else if frame.first() == Some(&STX) {
        match frame[1..].iter().position(|&c| c == ETX || c == STX) {
            Some(i) if frame[1 + i] == ETX => {
                let etx = 1 + i;
                if etx + 1 != frame.len() {
                    return Err(FrameError::new(
                        etx + 1,
                        ErrorKind::TrailingBytes {
                            count: (frame.len() - etx - 1) as u64,
                        },
                    ));
                }
                Ok((Dialect::ColaA, 1, etx))
            }
            Some(i) => Err(FrameError::new(
                1 + i,
                ErrorKind::Truncated {
                    detail: "STX before the ETX of the frame".into(),
                },
            )),
            None => Err(FrameError::new(
                frame.len(),
                ErrorKind::Truncated {
                    detail: "no ETX".into(),
                },
            )),
        }
    } else {
        Err(FrameError::new(
            0,
            ErrorKind::NotCola {
                detail: "does not start with STX or 02 02 02 02".into(),
            },
        ))
    }
}

/// Decodes exactly one complete frame (either dialect).
pub fn decode_frame(frame: &[u8]) -> Result<(Dialect, Telegram), FrameError> {
    let (dialect, start, end) = check_frame(frame)?;
    decode_framed(frame, dialect, start, end).map(|t| (dialect, t))
}

/// One piece of a byte stream: a well-framed frame, or a stretch that is not one.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum Piece {
    /// `bytes[start..end]` is a frame with a valid framing (and checksum for CoLa-B).
    Frame {
        start: usize,
        end: usize,
        dialect: Dialect,
        payload: (usize, usize),
    },
    /// Bad bytes from `start` to `resume`; `at` is the absolute offset of the problem.
    Bad {
        start: usize,
        resume: usize,
        at: usize,
        kind: ErrorKind,
    },
    /// White space between frames (the line breaks of a text log), followed by a frame
    /// start or the end of the stream.
    Whitespace { start: usize, end: usize },
}

impl Piece {
    /// The bytes the piece covers.
    pub(crate) fn range(&self) -> (usize, usize) {
        match *self {
            Piece::Frame { start, end, .. } | Piece::Whitespace { start, end } => (start, end),
            Piece::Bad { start, resume, .. } => (start, resume),
        }
    }
}

/// Could a frame start at `p`? `02 02 02 02` (CoLa-B) or `02 s` (CoLa-A: every command
/// type starts with `s`); a trailing lone `02` counts so that it is reported as truncated.
/// `None` when that depends on bytes that have not arrived yet (only when not `at_end`).
fn frame_start(b: &[u8], p: usize, at_end: bool) -> Option<bool> {
    if b[p] != STX {
        return Some(false);
    }
    match b.get(p + 1) {
        None => at_end.then_some(true),
        Some(b's') => Some(true),
        Some(&STX) => {
            let next = &b[p + 1..b.len().min(p + 4)];
            if !next.iter().all(|&c| c == STX) {
                Some(false)
            } else if next.len() == 3 || at_end {
                Some(true)
            } else {
                None
            }
        }
        _ => Some(false),
    }
}

/// The first plausible frame start at or after `from` (`b.len()` when there is none), or
/// `None` when more bytes are needed to tell (only when not `at_end`).
fn next_start(b: &[u8], from: usize, at_end: bool) -> Option<usize> {
    let mut p = from;
    while p < b.len() {
        match b[p..].iter().position(|&c| c == STX) {
            None => break,
            Some(i) => {
                p += i;
                if frame_start(b, p, at_end)? {
                    return Some(p);
                }
                p += 1;
            }
        }
    }
    at_end.then_some(b.len())
}

/// Splits a stream into frames and bad stretches, in order. Resynchronises after every
/// problem on the next plausible frame start, so one bad frame loses nothing else.
pub(crate) fn split_stream(b: &[u8]) -> Vec<Piece> {
    split_pieces(b, true).0
}

/// Splits the start of a stream that may go on: the pieces that no later byte can change,
/// and the offset where the first undecided piece starts (the bytes to keep). With
/// `at_end` every byte is decided, exactly as [`split_stream`]; splitting any prefix first
/// and the rest (from the returned offset) later gives the same pieces as splitting the
/// whole stream at once.
pub(crate) fn split_pieces(b: &[u8], at_end: bool) -> (Vec<Piece>, usize) {
    let mut out = Vec::new();
    let mut p = 0;
    while p < b.len() {
        let Some(piece) = next_piece(b, p, at_end) else {
            break;
        };
        p = match &piece {
            Piece::Frame { end, .. } | Piece::Whitespace { end, .. } => *end,
            Piece::Bad { resume, .. } => *resume,
        };
        out.push(piece);
    }
    (out, p)
}

/// The piece that starts at `p`, or `None` when it depends on bytes not yet there.
fn next_piece(b: &[u8], p: usize, at_end: bool) -> Option<Piece> {
    if b[p].is_ascii_whitespace() {
        // White space up to a frame start (or the end) separates frames; followed by
        // anything else it is part of the garbage that follows.
        let end = b[p..]
            .iter()
            .position(|c| !c.is_ascii_whitespace())
            .map_or(b.len(), |i| p + i);
        let separates = if end == b.len() {
            at_end.then_some(true)?
        } else {
            frame_start(b, end, at_end)?
        };
        if separates {
            return Some(Piece::Whitespace { start: p, end });
        }
    }
    if !frame_start(b, p, at_end)? {
        let resume = next_start(b, p, at_end)?;
        return Some(Piece::Bad {
            start: p,
            resume,
            at: p,
            kind: ErrorKind::Garbage {
                length: (resume - p) as u64,
            },
        });
    }
    if b.len() - p >= 4 && b[p..p + 4] == COLA_B_MAGIC {
        split_cola_b(b, p, at_end)
    } else if b.len() - p >= 2 && b[p + 1] == b's' {
        split_cola_a(b, p, at_end)
    } else {
        // A decided frame start with fewer bytes than it needs: only at the end.
        Some(Piece::Bad {
            start: p,
            resume: b.len(),
            at: b.len(),
            kind: ErrorKind::Truncated {
                detail: "stream ends inside a frame start".into(),
            },
        })
    }
}

fn split_cola_b(b: &[u8], p: usize, at_end: bool) -> Option<Piece> {
    let resync = |at: usize, kind: ErrorKind| {
        Some(Piece::Bad {
            start: p,
            resume: next_start(b, p + 1, at_end)?,
            at,
            kind,
        })
    };
    if b.len() - p < 9 {
        if !at_end {
            return None;
        }
        return resync(
            b.len(),
            ErrorKind::Truncated {
                detail: "stream ends inside the CoLa-B header".into(),
            },
        );
    }
    let len = u32::from_be_bytes(b[p + 4..p + 8].try_into().expect("4 bytes")) as u64;
    if len > MAX_PAYLOAD {
        return resync(
            p + 4,
            ErrorKind::Length {
                length: len,
                limit: MAX_PAYLOAD,
            },
        );
    }
    let end = p + len as usize + 9;
    if end > b.len() {
        if !at_end {
            return None;
        }
        return resync(
            b.len(),
            ErrorKind::Truncated {
                detail: format!(
                    "length field says {} bytes, the stream has {} left",
                    len + 9,
                    b.len() - p
                ),
            },
        );
    }
    let computed = xor_checksum(&b[p + 8..end - 1]);
    let stored = b[end - 1];
    if computed != stored {
        // A corrupted length would make us skip good frames: trust it only if a frame
        // (or the end of the stream) follows.
        let trusted = if end == b.len() {
            at_end.then_some(true)?
        } else {
            frame_start(b, end, at_end)?
        };
        let resume = if trusted {
            end
        } else {
            next_start(b, p + 1, at_end)?
        };
        return Some(Piece::Bad {
            start: p,
            resume,
            at: end - 1,
            kind: ErrorKind::Checksum { stored, computed },
        });
    }
    Some(Piece::Frame {
        start: p,
        end,
        dialect: Dialect::ColaB,
        payload: (p + 8, end - 1),
    })
}

fn split_cola_a(b: &[u8], p: usize, at_end: bool) -> Option<Piece> {
    Some(
        match b[p + 1..].iter().position(|&c| c == ETX || c == STX) {
            Some(i) if b[p + 1 + i] == ETX => {
                let etx = p + 1 + i;
                Piece::Frame {
                    start: p,
                    end: etx + 1,
                    dialect: Dialect::ColaA,
                    payload: (p + 1, etx),
                }
            }
            Some(i) => {
                let at = p + 1 + i;
                Piece::Bad {
                    start: p,
                    resume: at,
                    at,
                    kind: ErrorKind::Truncated {
                        detail: "a new STX before the ETX".into(),
                    },
                }
            }
            None if !at_end => return None,
            None => Piece::Bad {
                start: p,
                resume: b.len(),
                at: b.len(),
                kind: ErrorKind::Truncated {
                    detail: "stream ends before the ETX".into(),
                },
            },
        },
    )
}
