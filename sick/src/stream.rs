//! Decoding a capture while it is recorded: bytes in any chunking (as TCP delivers them),
//! scans out as soon as no later byte can change them.
//!
//! The result is exactly [`decode_bytes`](crate::decode_bytes) on the concatenated bytes:
//! the same scans, statistics and errors (same telegram index and byte offset), because both
//! split the stream with the same splitter (which holds back a piece until it is decided) and
//! walk the pieces with the same [`Walker`]. Only the raw stream of a scanner is decoded as
//! it comes; a wrapper (`.pcapng.json`) is kept and decoded at [`StreamDecoder::finish`].

use crate::capture::{decode_bytes, decode_pieces, CopyWindow, Layout, Walker};
use crate::container::{Connection, Container, Ignored, Places};
use crate::device::DeviceAnswers;
use crate::error::CaptureError;
use crate::frame::split_pieces;
use crate::{DecodeError, DecodeOptions, DecodeStats, ScanRecord};

/// Decodes a stream pushed in pieces of any size.
pub struct StreamDecoder {
    opts: DecodeOptions,
    /// `None` until the first bytes tell the layout.
    layout: Option<Layout>,
    /// Raw: the bytes from `pending_offset` on that do not make a decided piece yet (at most
    /// one frame, or garbage without a frame start after it). A wrapper: everything so far.
    pending: Vec<u8>,
    pending_offset: u64,
    /// Pending holds no decided piece until it is this long (a CoLa-B frame's length).
    wait_for: usize,
    walker: Walker,
    window: CopyWindow,
    /// Set by a decode error (its text): the decoder takes nothing more.
    failed: Option<String>,
}

/// What is left at the end of a stream.
#[derive(Debug)]
pub struct StreamEnd {
    /// Scans that [`StreamDecoder::push`] had not returned (for a wrapper: all of them).
    pub scans: Vec<ScanRecord>,
    pub stats: DecodeStats,
    /// Bad pieces skipped (`on_error: skip`), in stream order.
    pub errors: Vec<DecodeError>,
    /// The stream was a container (`.pcapng.json`, pcap, pcapng), decoded only now.
    pub wrapper: bool,
    /// What the start-up answers in the stream say about the device.
    pub device: DeviceAnswers,
    /// The container, as [`Capture::container`](crate::Capture::container) says it.
    pub container: Container,
    /// A raw stream whose frames are separated by line breaks (a CoLa-A text log).
    pub text_log: bool,
    /// pcap/pcapng: the reassembled scanner-to-host TCP connections.
    pub connections: Vec<Connection>,
    /// pcap/pcapng: what was not the scanner's stream.
    pub ignored: Ignored,
}

impl StreamDecoder {
    pub fn new(opts: &DecodeOptions) -> Self {
        StreamDecoder {
            opts: *opts,
            layout: None,
            pending: Vec::new(),
            pending_offset: 0,
            wait_for: 0,
            walker: Walker::new(opts, true),
            window: CopyWindow::default(),
            failed: None,
        }
    }

    /// Bytes received so far.
    pub fn bytes(&self) -> u64 {
        self.pending_offset + self.pending.len() as u64
    }

    /// Takes the next bytes; returns the scans they complete, in stream order. With
    /// `on_error: fail` the first bad piece is the error (the one `decode_bytes` gives), and
    /// the decoder is then spent.
    pub fn push(&mut self, bytes: &[u8]) -> Result<Vec<ScanRecord>, CaptureError> {
        if let Some(first) = &self.failed {
            return Err(spent(first));
        }
        self.pending.extend_from_slice(bytes);
        if self.layout.is_none() {
            self.layout = Layout::detect(&self.pending, false);
        }
        if self.layout != Some(Layout::Raw) || self.pending.len() < self.wait_for {
            return Ok(Vec::new());
        }
        self.split(false)
    }

    /// The stream has ended: decides the last pieces and the share of bad ones.
    pub fn finish(mut self) -> Result<StreamEnd, CaptureError> {
        if let Some(first) = &self.failed {
            return Err(spent(first));
        }
        match Layout::detect(&self.pending, true) {
            Some(layout) if layout != Layout::Raw && self.layout != Some(Layout::Raw) => {
                let cap = decode_bytes(&self.pending, &self.opts)?;
                Ok(StreamEnd {
                    scans: cap.scans,
                    stats: cap.stats,
                    errors: cap.errors,
                    wrapper: true,
                    device: cap.device,
                    container: cap.container,
                    text_log: cap.text_log,
                    connections: cap.connections,
                    ignored: cap.ignored,
                })
            }
            _ => {
                self.layout = Some(Layout::Raw);
                let scans = self.split(true)?;
                let bytes = self.bytes();
                let walked = self.walker.finish(bytes)?;
                let text_log = walked.stats.separator_line_breaks > 0;
                Ok(StreamEnd {
                    scans,
                    stats: walked.stats,
                    errors: walked.errors,
                    wrapper: false,
                    text_log,
                    device: walked.device,
                    container: Container::Raw,
                    connections: Vec::new(),
                    ignored: Ignored::default(),
                })
            }
        }
    }

    fn split(&mut self, at_end: bool) -> Result<Vec<ScanRecord>, CaptureError> {
        let (pieces, consumed) = split_pieces(&self.pending, at_end);
        let decoded = decode_pieces(&self.pending, &pieces);
        let mut scans = Vec::new();
        for (piece, result) in pieces.iter().zip(decoded) {
            let step = self.walker.step(
                piece,
                result,
                &self.pending,
                self.pending_offset,
                &Places::default(),
                &mut self.window,
            );
            match step {
                Ok(Some(scan)) => scans.push(scan),
                Ok(None) => {}
                Err(e) => {
                    self.failed = Some(e.to_string());
                    return Err(e);
                }
            }
        }
        self.pending.drain(..consumed);
        self.pending_offset += consumed as u64;
        self.wait_for = cola_b_length(&self.pending);
        Ok(scans)
    }
}

/// The length of the CoLa-B frame `pending` starts with, once its header is there (no piece
/// can be decided before it is complete); 0 otherwise.
fn cola_b_length(pending: &[u8]) -> usize {
    if pending.len() < 8 || pending[..4] != crate::frame::COLA_B_MAGIC {
        return 0;
    }
    let len = u32::from_be_bytes(pending[4..8].try_into().expect("4 bytes")) as u64;
    if len > crate::frame::MAX_PAYLOAD {
        return 0; // decided at once (a resync)
    }
    len as usize + 9
}

fn spent(first: &str) -> CaptureError {
    CaptureError::Io {
        path: "stream".into(),
        message: format!("already failed ({first}); start a new stream"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{decode_bytes, encode_scan_into, Channel, Dialect, OnError, ScanData};
    use proptest::prelude::*;

    fn scan(k: u16, values: usize) -> ScanData {
        let mut s = ScanData::lms1xx_template();
        s.scan_counter = 40 + k;
        s.telegram_counter = 40 + k;
        s.time_since_startup_us = 4_294_900_000u32.wrapping_add(20_000 * k as u32);
        s.channels_16bit = vec![Channel::new(
            "DIST1",
            -450000,
            5000,
            (0..values as u16).map(|i| 1000 + i * 7 + k).collect(),
        )];
        s
    }

    /// What a stream may hold: scans of either dialect, retransmissions, other telegrams,
    /// garbage, corrupted and cut frames, white space between frames (a text log).
    #[derive(Clone, Debug)]
    enum Part {
        Scan(u16, Dialect),
        Repeat,
        Other(Dialect),
        Garbage(Vec<u8>),
        /// A scan frame with one byte changed (at a place given as a share of its length).
        Corrupt(u16, Dialect, u16, u8),
        /// A scan frame cut short.
        Cut(u16, Dialect, u16),
        /// White space between frames, as a text log has it (line breaks, CR LF, blanks).
        Space(Vec<u8>),
    }

    fn frame(k: u16, d: Dialect) -> Vec<u8> {
        let mut out = Vec::new();
        encode_scan_into(&scan(k, 12 + k as usize % 5), d, &mut out).unwrap();
        out
    }

    fn stream(parts: &[Part]) -> Vec<u8> {
        let mut out = Vec::new();
        let mut last = Vec::new();
        for p in parts {
            match p {
                Part::Scan(k, d) => {
                    last = frame(*k, *d);
                    out.extend_from_slice(&last);
                }
                Part::Repeat => out.extend_from_slice(&last),
                Part::Other(d) => out.extend(crate::frame_payload(b"sEA LMDscandata 1", *d)),
                Part::Garbage(g) => out.extend_from_slice(g),
                Part::Corrupt(k, d, at, x) => {
                    let mut f = frame(*k, *d);
                    let i = *at as usize % f.len();
                    f[i] ^= x.max(&1);
                    out.extend(f);
                }
                Part::Cut(k, d, at) => {
                    let f = frame(*k, *d);
                    out.extend_from_slice(&f[..*at as usize % f.len()]);
                }
                Part::Space(w) => out.extend_from_slice(w),
            }
        }
        out
    }

    fn dialect() -> impl Strategy<Value = Dialect> {
        prop_oneof![Just(Dialect::ColaA), Just(Dialect::ColaB)]
    }

    fn part() -> impl Strategy<Value = Part> {
        prop_oneof![
            8 => (0u16..200, dialect()).prop_map(|(k, d)| Part::Scan(k, d)),
            1 => Just(Part::Repeat),
            1 => dialect().prop_map(Part::Other),
            1 => prop::collection::vec(prop_oneof![Just(2u8), Just(3u8), Just(b's'), any::<u8>()], 0..12)
                .prop_map(Part::Garbage),
            1 => (0u16..200, dialect(), any::<u16>(), any::<u8>()).prop_map(|(k, d, a, x)| Part::Corrupt(k, d, a, x)),
            1 => (0u16..200, dialect(), any::<u16>()).prop_map(|(k, d, a)| Part::Cut(k, d, a)),
            2 => prop::collection::vec(prop_oneof![Just(b'\n'), Just(b'\r'), Just(b' '), Just(b'\t')], 1..4)
                .prop_map(Part::Space),
        ]
    }

    /// Pushes `bytes` in chunks of the given sizes (cycled), then finishes.
    fn streamed(
        bytes: &[u8],
        sizes: &[usize],
        opts: &DecodeOptions,
    ) -> Result<(Vec<ScanRecord>, DecodeStats, Vec<DecodeError>), CaptureError> {
        let mut d = StreamDecoder::new(opts);
        let mut scans = Vec::new();
        let mut at = 0;
        for &n in sizes.iter().cycle() {
            if at >= bytes.len() {
                break;
            }
            let end = (at + n.max(1)).min(bytes.len());
            scans.extend(d.push(&bytes[at..end])?);
            at = end;
        }
        assert_eq!(d.bytes(), bytes.len() as u64);
        let end = d.finish()?;
        scans.extend(end.scans);
        Ok((scans, end.stats, end.errors))
    }

    fn same_as_batch(bytes: &[u8], sizes: &[usize], opts: &DecodeOptions) {
        let batch = decode_bytes(bytes, opts);
        let stream = streamed(bytes, sizes, opts);
        match (batch, stream) {
            (Ok(cap), Ok((scans, stats, errors))) => {
                assert_eq!(cap.scans, scans);
                assert_eq!(cap.stats, stats);
                assert_eq!(cap.errors, errors);
            }
            (Err(a), Err(b)) => assert_eq!(a.to_string(), b.to_string()),
            (a, b) => panic!(
                "batch {:?} vs stream {:?}",
                a.map(|c| c.stats),
                b.map(|s| s.1)
            ),
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 300, rng_seed: proptest::test_runner::RngSeed::Fixed(16), ..ProptestConfig::default() })]

        /// Any stream in any chunking decodes as the whole stream does, both error modes.
        #[test]
        fn any_chunking_decodes_as_the_whole(
            parts in prop::collection::vec(part(), 0..14),
            sizes in prop::collection::vec(1usize..400, 1..8),
            skip in any::<bool>(),
        ) {
            let bytes = stream(&parts);
            let opts = DecodeOptions {
                on_error: if skip { OnError::Skip } else { OnError::Fail },
                max_drop_fraction: 0.5,
            };
            same_as_batch(&bytes, &sizes, &opts);
        }
    }

    #[test]
    fn byte_by_byte_and_all_at_once_agree() {
        let parts: Vec<Part> = (0..6)
            .map(|k| {
                Part::Scan(
                    k,
                    if k % 2 == 0 {
                        Dialect::ColaA
                    } else {
                        Dialect::ColaB
                    },
                )
            })
            .chain([
                Part::Repeat,
                Part::Garbage(vec![2, 2, 2]),
                Part::Cut(9, Dialect::ColaB, 30),
            ])
            .collect();
        let bytes = stream(&parts);
        let skip = DecodeOptions {
            on_error: OnError::Skip,
            max_drop_fraction: 1.0,
        };
        for sizes in [vec![1], vec![bytes.len()], vec![3, 1, 7]] {
            same_as_batch(&bytes, &sizes, &skip);
            same_as_batch(&bytes, &sizes, &DecodeOptions::default());
        }
        // The scans come out while the stream goes on, not only at its end.
        let mut d = StreamDecoder::new(&skip);
        let first = frame(0, Dialect::ColaB);
        assert!(d.push(&first[..first.len() - 1]).unwrap().is_empty());
        assert_eq!(d.push(&first[first.len() - 1..]).unwrap().len(), 1);
    }

    #[test]
    fn a_bad_frame_fails_at_its_telegram_and_offset_and_spends_the_decoder() {
        let mut bytes = stream(&[
            Part::Scan(0, Dialect::ColaB),
            Part::Scan(1, Dialect::ColaB),
            Part::Scan(2, Dialect::ColaB),
        ]);
        let second = frame(0, Dialect::ColaB).len();
        bytes[second + 20] ^= 0x55; // inside the second frame's payload: a checksum error
        let mut d = StreamDecoder::new(&DecodeOptions::default());
        let mut err = None;
        for chunk in bytes.chunks(10) {
            if let Err(e) = d.push(chunk) {
                err = Some(e);
                break;
            }
        }
        let err = err.expect("the stream fails before it ends").to_string();
        let batch = decode_bytes(&bytes, &DecodeOptions::default())
            .unwrap_err()
            .to_string();
        assert_eq!(err, batch);
        assert!(err.contains("telegram 1 at byte offset"), "{err}");
        assert!(d.push(b"more").is_err());
        // The last frame bad: only the end of the stream decides it (a frame could follow).
        let mut d2 = StreamDecoder::new(&DecodeOptions::default());
        let mut last = bytes[second + frame(1, Dialect::ColaB).len()..].to_vec();
        last[30] ^= 1;
        assert!(d2.push(&last).unwrap().is_empty());
        let err = d2.finish().unwrap_err().to_string();
        assert_eq!(
            err,
            decode_bytes(&last, &DecodeOptions::default())
                .unwrap_err()
                .to_string()
        );
        assert!(err.contains("checksum"), "{err}");
    }

    #[test]
    fn a_wrapper_is_decoded_at_the_end() {
        let raw = stream(&[Part::Scan(0, Dialect::ColaA), Part::Scan(1, Dialect::ColaA)]);
        let hex: Vec<String> = raw.iter().map(|b| format!("{b:02x}")).collect();
        let json = format!(
            "  [{{\"_source\": {{\"layers\": {{\"tcp\": {{\"tcp.payload\": \"{}\"}}}}}}}}]",
            hex.join(":")
        );
        let mut d = StreamDecoder::new(&DecodeOptions::default());
        for chunk in json.as_bytes().chunks(7) {
            assert!(d.push(chunk).unwrap().is_empty());
        }
        let end = d.finish().unwrap();
        assert!(end.wrapper);
        let batch = decode_bytes(json.as_bytes(), &DecodeOptions::default()).unwrap();
        assert_eq!(end.scans, batch.scans);
        assert_eq!(end.scans.len(), 2);
    }
}
