//! A whole recording, frame level: the scanner's byte stream (from any container, see
//! [`crate::container`]) split into frames, decoded in parallel, then walked in order to
//! drop retransmitted duplicates, count other telegrams and counter gaps, keep what the
//! start-up answers say about the device, and unwrap the u32 stamps and u16 counters
//! (frames.md "Time line").

use std::collections::BTreeMap;
use std::path::Path;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::container::{self, Connection, Container, Ignored, Places, Stream};
use crate::device::DeviceAnswers;

use crate::error::{CaptureError, DecodeError, FrameError};
use crate::frame::{answer_strings, decode_framed, split_stream, Piece, Telegram};
use crate::telegram::{Dialect, ScanData};

/// What to do with a bad telegram.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OnError {
    /// Stop at the first bad telegram.
    #[default]
    Fail,
    /// Drop it, count it, go on; fail past `max_drop_fraction`.
    Skip,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DecodeOptions {
    pub on_error: OnError,
    /// With `Skip`: the largest share of bad pieces (frames and garbage runs) tolerated.
    pub max_drop_fraction: f64,
}

impl Default for DecodeOptions {
    fn default() -> Self {
        DecodeOptions {
            on_error: OnError::Fail,
            max_drop_fraction: 0.01,
        }
    }
}

/// One scan telegram kept after duplicate removal, with its place in the stream and its
/// unwrapped time line and counters.
#[derive(Clone, Debug, PartialEq)]
pub struct ScanRecord {
    pub scan: ScanData,
    pub dialect: Dialect,
    /// 0-based index of the frame in the stream (all frames count, not only scans).
    pub telegram_index: u64,
    /// Offset of the frame's first byte in the stream.
    pub byte_offset: u64,
    /// Capture (host) time of the frame, seconds, when the wrapper records one.
    pub host_time_s: Option<f64>,
    /// `time_since_startup_us` unwrapped: the first scan keeps its raw value, each later
    /// scan adds the signed 32-bit difference to the previous one.
    pub time_us: i64,
    /// `time_of_transmission_us`, unwrapped the same way.
    pub transmission_time_us: i64,
    /// Unwrapped u16 counters (first value kept, signed 16-bit steps).
    pub telegram_counter: i64,
    pub scan_counter: i64,
    /// Encoder 0 position unwrapped like the stamps; `None` without an encoder block.
    pub encoder_ticks: Option<i64>,
}

/// Counts of what the stream held.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct DecodeStats {
    pub bytes: u64,
    /// Well-framed frames (any telegram).
    pub frames: u64,
    /// Every well-framed telegram by name (`sSN LMDscandata`, `sSN LIDoutputstate`, `sFA`..).
    pub telegrams_by_name: BTreeMap<String, u64>,
    /// Scan telegrams decoded, duplicates included.
    pub scan_telegrams: u64,
    /// Scan telegrams kept.
    pub scans: u64,
    /// Retransmitted duplicates dropped (byte-identical to a recent scan telegram).
    pub duplicates: u64,
    /// Bad pieces dropped (bad frames and garbage runs).
    pub dropped: u64,
    /// Bytes in bad pieces.
    pub bytes_dropped: u64,
    /// White space between frames (a CoLa-A text log's line breaks): not an error.
    pub separator_bytes: u64,
    /// Line breaks among them.
    pub separator_line_breaks: u64,
    /// Places where the scan counter jumped by more than 1, and scans missing in them.
    pub scan_counter_gaps: u64,
    pub scans_missing: u64,
    /// Places where the telegram counter jumped by more than 1.
    pub telegram_counter_gaps: u64,
    /// Scans whose scan counter did not advance (reordered or repeated with other bytes).
    pub counter_backsteps: u64,
    /// u32 wraps of the time stamp.
    pub time_wraps: u64,
}

/// A decoded recording.
#[derive(Clone, Debug)]
pub struct Capture {
    pub scans: Vec<ScanRecord>,
    pub stats: DecodeStats,
    /// Bad pieces that were skipped (`on_error: skip`), in stream order.
    pub errors: Vec<DecodeError>,
    /// The container the stream came in.
    pub container: Container,
    /// A raw stream whose frames are separated by line breaks (a CoLa-A text log).
    pub text_log: bool,
    /// pcap/pcapng: the reassembled scanner-to-host TCP connections, in stream order.
    pub connections: Vec<Connection>,
    /// pcap/pcapng: what was not the scanner's stream.
    pub ignored: Ignored,
    /// What the start-up answers in the stream say about the device.
    pub device: DeviceAnswers,
}

impl Capture {
    /// The dialect of the scan telegrams, `None` if there are none or both occur.
    pub fn dialect(&self) -> Option<Dialect> {
        let d = self.scans.first()?.dialect;
        self.scans.iter().all(|s| s.dialect == d).then_some(d)
    }
}

/// Unwraps a counter of `BITS` bits: the first value is kept, each later value adds the
/// signed difference to the previous raw value.
#[derive(Clone, Copy, Debug, Default)]
struct Unwrap<const BITS: u32> {
    last: Option<(u32, i64)>,
}

impl<const BITS: u32> Unwrap<BITS> {
    fn push(&mut self, raw: u32) -> (i64, bool) {
        let (value, wrapped) = match self.last {
            None => (raw as i64, false),
            Some((prev, v)) => {
                let shift = 64 - BITS;
                // Signed difference in BITS-bit arithmetic.
                let d = ((raw as i64 - prev as i64) << shift) >> shift;
                (v + d, d > 0 && raw < prev)
            }
        };
        self.last = Some((raw, value));
        (value, wrapped)
    }
}

/// Decodes a raw stream with the default options (`on_error: fail`).
pub fn decode_stream(bytes: &[u8]) -> Result<Capture, CaptureError> {
    decode_stream_with(bytes, &DecodeOptions::default())
}

/// Decodes a raw stream (CoLa-A and/or CoLa-B frames back to back, white space between
/// frames allowed) as it is, without looking for a container.
pub fn decode_stream_with(bytes: &[u8], opts: &DecodeOptions) -> Result<Capture, CaptureError> {
    decode_impl(&Stream::raw(bytes), opts)
}

/// Reads a capture file of any understood container (detected from its bytes, see
/// [`crate::container`]).
pub fn read_capture(path: &Path) -> Result<Capture, CaptureError> {
    read_capture_with(path, &DecodeOptions::default())
}

pub fn read_capture_with(path: &Path, opts: &DecodeOptions) -> Result<Capture, CaptureError> {
    let bytes = std::fs::read(path).map_err(|e| CaptureError::Io {
        path: path.display().to_string(),
        message: format!("cannot read capture: {e}"),
    })?;
    container::check_capture(&bytes).map_err(|e| e.with_path(path))?;
    decode_bytes(&bytes, opts).map_err(|e| e.with_path(path))
}

/// How a capture file holds the scanner's bytes (the container).
pub type Layout = Container;

/// Decodes a file's bytes: the container is detected, then the stream inside it decoded.
pub fn decode_bytes(bytes: &[u8], opts: &DecodeOptions) -> Result<Capture, CaptureError> {
    decode_impl(&container::unwrap(bytes)?, opts)
}

/// The scanner's byte stream inside a capture of any container (a raw stream: the bytes
/// themselves), e.g. for an emulator to replay.
pub fn scanner_stream(bytes: &[u8]) -> Result<Vec<u8>, CaptureError> {
    container::unwrap(bytes).map(|s| s.bytes.into_owned())
}

/// The raw byte stream inside a `.pcapng.json` wrapper (or any other container; see
/// [`scanner_stream`]).
pub fn pcapng_json_stream(bytes: &[u8]) -> Result<Vec<u8>, CaptureError> {
    scanner_stream(bytes)
}

/// Line and column of the next byte of a raw stream of text frames (a CoLa-A log), kept as
/// the walk goes, so a file and the same bytes streamed name the same place. Numbering stops
/// at the first CoLa-B frame (binary: its bytes are not lines).
#[derive(Clone, Copy, Debug)]
struct Lines {
    on: bool,
    /// 1-based line of the next byte, and the stream offset where that line starts.
    line: u64,
    line_start: u64,
}

impl Lines {
    fn new(on: bool) -> Self {
        Lines {
            on,
            line: 1,
            line_start: 0,
        }
    }

    /// Line and column of stream offset `at` in `piece` (which starts at stream offset
    /// `start`), not yet counted.
    fn at(&self, piece: &[u8], start: u64, at: u64) -> Option<(u64, u64)> {
        if !self.on {
            return None;
        }
        let upto = &piece[..((at - start) as usize).min(piece.len())];
        match upto.iter().rposition(|&c| c == b'\n') {
            None => Some((self.line, at - self.line_start + 1)),
            Some(i) => Some((
                self.line + upto.iter().filter(|&&c| c == b'\n').count() as u64,
                at - (start + i as u64 + 1) + 1,
            )),
        }
    }

    /// Counts the line breaks of `piece`, which starts at stream offset `start`.
    fn pass(&mut self, piece: &[u8], start: u64) {
        if !self.on {
            return;
        }
        if let Some(i) = piece.iter().rposition(|&c| c == b'\n') {
            self.line += piece.iter().filter(|&&c| c == b'\n').count() as u64;
            self.line_start = start + i as u64 + 1;
        }
    }
}

fn locate(
    places: &Places,
    line_column: Option<(u64, u64)>,
    telegram_index: u64,
    at: u64,
    kind: crate::error::ErrorKind,
) -> DecodeError {
    DecodeError {
        telegram_index,
        byte_offset: at,
        location: places.locate(at),
        line_column,
        kind,
    }
}

/// How many recent scan frames a retransmission is compared against.
const DUPLICATE_WINDOW: usize = 8;

/// The last [`DUPLICATE_WINDOW`] scan frames kept, to drop retransmissions (byte-identical
/// frames). A whole recording in memory keeps where they are; a stream keeps copies.
pub(crate) trait FrameWindow {
    /// Is `frame` byte-identical to one of the window's frames?
    fn holds(&self, frame: &[u8]) -> bool;
    /// Adds the frame at `start` (absolute offset), dropping the oldest past the window.
    fn remember(&mut self, start: u64, frame: &[u8]);
}

/// The window over a recording held in memory: frame ranges into it.
struct RangeWindow<'a> {
    bytes: &'a [u8],
    ranges: std::collections::VecDeque<(usize, usize)>,
}

impl FrameWindow for RangeWindow<'_> {
    fn holds(&self, frame: &[u8]) -> bool {
        self.ranges.iter().any(|&(s, e)| &self.bytes[s..e] == frame)
    }
    fn remember(&mut self, start: u64, frame: &[u8]) {
        if self.ranges.len() == DUPLICATE_WINDOW {
            self.ranges.pop_front();
        }
        self.ranges
            .push_back((start as usize, start as usize + frame.len()));
    }
}

/// The window of a stream whose bytes are not kept: copies of the frames.
#[derive(Default)]
pub(crate) struct CopyWindow {
    frames: std::collections::VecDeque<Vec<u8>>,
}

impl FrameWindow for CopyWindow {
    fn holds(&self, frame: &[u8]) -> bool {
        self.frames.iter().any(|f| f.as_slice() == frame)
    }
    fn remember(&mut self, _start: u64, frame: &[u8]) {
        let mut copy = if self.frames.len() == DUPLICATE_WINDOW {
            self.frames.pop_front().expect("a full window")
        } else {
            Vec::new()
        };
        copy.clear();
        copy.extend_from_slice(frame);
        self.frames.push_back(copy);
    }
}

/// The pieces' frames decoded, in parallel (the expensive part: field parsing).
pub(crate) fn decode_pieces(
    bytes: &[u8],
    pieces: &[Piece],
) -> Vec<Option<Result<Telegram, FrameError>>> {
    let decode = |p: &Piece| match p {
        Piece::Frame {
            start,
            end,
            dialect,
            payload,
        } => Some(decode_framed(
            &bytes[*start..*end],
            *dialect,
            payload.0 - start,
            payload.1 - start,
        )),
        Piece::Bad { .. } | Piece::Whitespace { .. } => None,
    };
    if pieces.len() < 4 {
        pieces.iter().map(decode).collect() // one telegram of a live stream: no fork
    } else {
        pieces.par_iter().map(decode).collect()
    }
}

/// The sequential walk over a stream's pieces, in order: counts telegrams, drops
/// duplicates, unwraps stamps and counters, and applies [`DecodeOptions::on_error`]. A
/// recording and a live stream are walked the same way, piece by piece, so they decode alike.
pub(crate) struct Walker {
    opts: DecodeOptions,
    stats: DecodeStats,
    errors: Vec<DecodeError>,
    t_scan: Unwrap<32>,
    t_tx: Unwrap<32>,
    tel: Unwrap<16>,
    cnt: Unwrap<16>,
    enc: Unwrap<32>,
    /// (scan counter, telegram counter) of the last scan kept.
    last: Option<(i64, i64)>,
    telegram_index: u64,
    lines: Lines,
    device: DeviceAnswers,
}

/// What a walk found, at its end.
pub(crate) struct Walked {
    pub stats: DecodeStats,
    pub errors: Vec<DecodeError>,
    pub device: DeviceAnswers,
}

impl Walker {
    /// `text_lines`: the stream may be a text log whose places are named by line:column (a
    /// raw stream; not a container's).
    pub(crate) fn new(opts: &DecodeOptions, text_lines: bool) -> Self {
        Walker {
            lines: Lines::new(text_lines),
            device: DeviceAnswers::default(),
            opts: *opts,
            stats: DecodeStats::default(),
            errors: Vec::new(),
            t_scan: Unwrap::default(),
            t_tx: Unwrap::default(),
            tel: Unwrap::default(),
            cnt: Unwrap::default(),
            enc: Unwrap::default(),
            last: None,
            telegram_index: 0,
        }
    }

    /// Walks one piece; `bytes` holds it at the piece's offsets, which are `base` bytes into
    /// the stream. Returns the scan it keeps, if any; with `on_error: fail` a bad piece is the
    /// error.
    pub(crate) fn step(
        &mut self,
        piece: &Piece,
        decoded: Option<Result<Telegram, FrameError>>,
        bytes: &[u8],
        base: u64,
        places: &Places,
        window: &mut impl FrameWindow,
    ) -> Result<Option<ScanRecord>, CaptureError> {
        let (start, end) = piece.range();
        let piece_bytes = &bytes[start..end];
        let binary = matches!(
            piece,
            Piece::Frame {
                dialect: Dialect::ColaB,
                ..
            }
        );
        let lines = if binary {
            Lines::new(false)
        } else {
            self.lines
        };
        let line_column = |at: u64| lines.at(piece_bytes, base + start as u64, at);
        if binary {
            self.lines.on = false;
        } else {
            self.lines.pass(piece_bytes, base + start as u64);
        }
        let stats = &mut self.stats;
        let error = match (piece, decoded) {
            (Piece::Whitespace { start, end }, _) => {
                stats.separator_bytes += (end - start) as u64;
                stats.separator_line_breaks +=
                    bytes[*start..*end].iter().filter(|&&c| c == b'\n').count() as u64;
                return Ok(None);
            }
            (
                Piece::Bad {
                    start,
                    resume,
                    at,
                    kind,
                },
                _,
            ) => {
                stats.bytes_dropped += (resume - start) as u64;
                // Garbage is not a telegram; a bad frame is one.
                let at = base + *at as u64;
                let e = locate(
                    places,
                    line_column(at),
                    self.telegram_index,
                    at,
                    kind.clone(),
                );
                if !matches!(kind, crate::error::ErrorKind::Garbage { .. }) {
                    self.telegram_index += 1;
                }
                e
            }
            (
                Piece::Frame {
                    start,
                    end,
                    dialect,
                    ..
                },
                Some(result),
            ) => {
                let index = self.telegram_index;
                self.telegram_index += 1;
                match result {
                    Err(e) => {
                        stats.bytes_dropped += (end - start) as u64;
                        let at = base + (start + e.offset) as u64;
                        locate(places, line_column(at), index, at, e.kind)
                    }
                    Ok(Telegram::Other { name }) => {
                        stats.frames += 1;
                        if DeviceAnswers::wants(&name) {
                            if let Some(strings) = answer_strings(&bytes[*start..*end], *dialect) {
                                self.device.take(&name, strings);
                            }
                        }
                        *stats.telegrams_by_name.entry(name).or_default() += 1;
                        return Ok(None);
                    }
                    Ok(Telegram::Scan(scan)) => {
                        stats.frames += 1;
                        stats.scan_telegrams += 1;
                        *stats
                            .telegrams_by_name
                            .entry(format!("{} LMDscandata", scan.command_type))
                            .or_default() += 1;
                        let frame = &bytes[*start..*end];
                        let start = base + *start as u64;
                        if window.holds(frame) {
                            stats.duplicates += 1;
                            return Ok(None);
                        }
                        window.remember(start, frame);
                        let (time_us, wrapped) = self.t_scan.push(scan.time_since_startup_us);
                        stats.time_wraps += wrapped as u64;
                        let (transmission_time_us, _) =
                            self.t_tx.push(scan.time_of_transmission_us);
                        let (telegram_counter, _) = self.tel.push(scan.telegram_counter as u32);
                        let (scan_counter, _) = self.cnt.push(scan.scan_counter as u32);
                        if let Some((prev_scan, prev_telegram)) = self.last {
                            let step = scan_counter - prev_scan;
                            if step > 1 {
                                stats.scan_counter_gaps += 1;
                                stats.scans_missing += (step - 1) as u64;
                            } else if step < 1 {
                                stats.counter_backsteps += 1;
                            }
                            if telegram_counter - prev_telegram > 1 {
                                stats.telegram_counter_gaps += 1;
                            }
                        }
                        self.last = Some((scan_counter, telegram_counter));
                        stats.scans += 1;
                        let encoder_ticks =
                            scan.encoders.first().map(|e| self.enc.push(e.position).0);
                        return Ok(Some(ScanRecord {
                            dialect: *dialect,
                            telegram_index: index,
                            byte_offset: start,
                            host_time_s: places.host_time_s(start),
                            time_us,
                            transmission_time_us,
                            telegram_counter,
                            scan_counter,
                            encoder_ticks,
                            scan,
                        }));
                    }
                }
            }
            (Piece::Frame { .. }, None) => unreachable!("every frame was decoded"),
        };
        if self.opts.on_error == OnError::Fail {
            return Err(CaptureError::Telegram(Box::new(error)));
        }
        stats.dropped += 1;
        self.errors.push(error);
        Ok(None)
    }

    /// The end of the stream (`bytes` long): the share of bad pieces against the limit.
    pub(crate) fn finish(mut self, bytes: u64) -> Result<Walked, CaptureError> {
        let stats = &mut self.stats;
        stats.bytes = bytes;
        let total = stats.frames + stats.dropped;
        if let Some(first) = self.errors.first() {
            let share = stats.dropped as f64 / total as f64;
            if share > self.opts.max_drop_fraction {
                return Err(CaptureError::TooManyDropped {
                    dropped: stats.dropped,
                    total,
                    share: share * 100.0,
                    limit: self.opts.max_drop_fraction * 100.0,
                    first: Box::new(first.clone()),
                });
            }
        }
        Ok(Walked {
            stats: self.stats,
            errors: self.errors,
            device: self.device,
        })
    }
}

fn decode_impl(stream: &Stream, opts: &DecodeOptions) -> Result<Capture, CaptureError> {
    let bytes: &[u8] = &stream.bytes;
    let mut walker = Walker::new(opts, stream.container == Container::Raw);
    let mut window = RangeWindow {
        bytes,
        ranges: Default::default(),
    };
    let mut scans = Vec::new();
    // Each run on its own: no frame is joined across a new connection or a hole.
    for (run_start, run_end) in stream.runs() {
        let run = &bytes[run_start..run_end];
        let pieces = split_stream(run);
        let decoded = decode_pieces(run, &pieces);
        for (piece, result) in pieces.iter().zip(decoded) {
            let base = run_start as u64;
            if let Some(scan) =
                walker.step(piece, result, run, base, &stream.places, &mut window)?
            {
                scans.push(scan);
            }
        }
    }
    let walked = walker.finish(bytes.len() as u64)?;
    Ok(Capture {
        scans,
        text_log: stream.container == Container::Raw && walked.stats.separator_line_breaks > 0,
        stats: walked.stats,
        errors: walked.errors,
        device: walked.device,
        container: stream.container,
        connections: stream.connections.clone(),
        ignored: stream.ignored.clone(),
    })
}
