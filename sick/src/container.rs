//! File level: which container a capture comes in, and the scanner's byte stream inside it.
//!
//! A capture file is one of (detected from its bytes, never from its name):
//! - a **raw stream**: the bytes of the scanner's TCP port, CoLa-A (`STX .. ETX`) and/or
//!   CoLa-B (`02 02 02 02`, length, payload, XOR) frames back to back. Whitespace between
//!   frames (a terminal logger's or `nc`'s line breaks in a CoLa-A log) is a separator, not
//!   garbage;
//! - a **sick_scan_xd `.pcapng.json`**: a JSON array, one CoLa frame per entry (its
//!   `tcp.payload` in `hh:hh:..` hex);
//! - a **pcap** or **pcapng** file (Wireshark, tcpdump): the scanner-to-host TCP streams are
//!   reassembled by sequence number per connection ([`crate::pcap`]).
//!
//! The result, a [`Stream`], is what frame decoding ([`crate::capture`]) reads: the bytes in
//! order, split into independent runs (a new TCP connection or a hole in one starts a new
//! run, so no frame is glued together across it), and a map from stream offsets back to where
//! the bytes were in the file (JSON entry, pcap packet, text line) for error messages.

use std::borrow::Cow;
use std::fmt;

use serde::{Deserialize, Serialize};

use crate::error::CaptureError;
use crate::frame::STX;

/// The container a capture came in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Container {
    /// The scanner's byte stream as received (also a CoLa-A text log).
    Raw,
    /// sick_scan_xd's `.pcapng.json` wrapper.
    PcapngJson,
    /// libpcap capture file.
    Pcap,
    /// pcapng capture file.
    Pcapng,
}

impl Container {
    pub fn name(self) -> &'static str {
        match self {
            Container::Raw => "raw CoLa byte stream",
            Container::PcapngJson => "sick_scan_xd .pcapng.json",
            Container::Pcap => "pcap",
            Container::Pcapng => "pcapng",
        }
    }
}

/// The formats [`unwrap`] understands, for the error that names them.
pub const UNDERSTOOD: &str = "a raw CoLa-A or CoLa-B byte stream as the scanner sends it \
(STX ... ETX, or 02 02 02 02 + length + payload + XOR), a CoLa-A text log (frames separated by \
whitespace or line breaks), sick_scan_xd's .pcapng.json, or a pcap / pcapng capture of the \
scanner's TCP connection (Ethernet, Linux cooked, loopback or raw IP link types)";

/// Where a stretch of the stream was in the capture file.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "in", rename_all = "snake_case")]
pub enum Origin {
    /// Entry `index` (0-based) of a `.pcapng.json` array.
    JsonEntry { index: u64 },
    /// Packet `number` (1-based, as Wireshark counts) of a pcap/pcapng file, in TCP
    /// connection `connection` (index into [`Stream::connections`]).
    Packet { number: u64, connection: usize },
}

/// One contiguous stretch of the stream from one place of the file.
#[derive(Clone, Debug, PartialEq)]
pub struct Chunk {
    /// Offset of the stretch's first byte in the stream.
    pub start: u64,
    pub origin: Origin,
    /// Capture (host) time of the stretch, seconds: relative to the capture's start for
    /// `.pcapng.json`, the packet's time stamp (seconds since 1970) for pcap/pcapng.
    pub host_time_s: Option<f64>,
}

/// A TCP connection of a pcap/pcapng capture: the scanner-to-host direction and what was
/// done to reassemble it.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Connection {
    /// `address:port` of the scanner (the sender of the stream) and of the host.
    pub scanner: String,
    pub host: String,
    /// Packets of this direction carrying payload, and their payload bytes.
    pub packets: u64,
    pub payload_bytes: u64,
    /// Bytes of the reassembled stream.
    pub stream_bytes: u64,
    /// Bytes received again (TCP retransmissions, keep-alives), dropped in reassembly.
    pub retransmitted_bytes: u64,
    /// Of those, bytes whose content differed from the first copy (the first copy is kept).
    pub conflicting_bytes: u64,
    /// Segments that arrived before a segment that precedes them in sequence order.
    pub out_of_order_segments: u64,
    /// Gaps in the sequence space (bytes never captured) and the bytes missing in them.
    pub holes: u64,
    pub missing_bytes: u64,
    /// Whether the connection's SYN was captured (else sequence numbers are relative to
    /// the lowest one seen).
    pub syn_seen: bool,
}

/// What the container held besides the scanner's stream (pcap/pcapng only).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Ignored {
    /// Host-to-scanner bytes (commands), reassembled but not decoded.
    pub host_to_scanner_bytes: u64,
    /// TCP directions that carry no CoLa telegram (other traffic in the same capture).
    pub other_tcp_streams: u64,
    /// Packets that are not TCP (UDP, ARP, ...), or IP fragments.
    pub non_tcp_packets: u64,
    /// Packets cut short by the capture's snap length, or whose headers do not parse.
    pub unreadable_packets: u64,
}

/// Where the stretches of a stream came from in its file: sorted by `start`, empty for a raw
/// stream (whose offsets are file offsets).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Places {
    pub chunks: Vec<Chunk>,
}

impl Places {
    fn chunk(&self, offset: u64) -> Option<&Chunk> {
        let i = self
            .chunks
            .partition_point(|c| c.start <= offset)
            .checked_sub(1)?;
        Some(&self.chunks[i])
    }

    /// The chunk holding stream offset `offset`, and the offset inside it.
    pub fn locate(&self, offset: u64) -> Option<Location> {
        self.chunk(offset).map(|c| Location {
            origin: c.origin.clone(),
            offset: offset - c.start,
        })
    }

    /// Host time of the chunk holding `offset`.
    pub fn host_time_s(&self, offset: u64) -> Option<f64> {
        self.chunk(offset).and_then(|c| c.host_time_s)
    }
}

/// The scanner's byte stream of a capture, with its map back into the file.
#[derive(Clone, Debug)]
pub struct Stream<'a> {
    pub container: Container,
    pub bytes: Cow<'a, [u8]>,
    pub places: Places,
    /// Offsets where an independent run of bytes starts (a new TCP connection, the far side
    /// of a hole): frames are never joined across them. Sorted, without 0.
    pub breaks: Vec<u64>,
    /// pcap/pcapng: the scanner-to-host connections, in the order their bytes appear.
    pub connections: Vec<Connection>,
    pub ignored: Ignored,
}

/// A place in the capture file, for error messages.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Location {
    pub origin: Origin,
    /// Byte offset inside the entry's payload or the packet's TCP payload.
    pub offset: u64,
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.origin {
            Origin::JsonEntry { index } => {
                write!(f, "JSON entry {index}, payload byte {}", self.offset)
            }
            Origin::Packet { number, connection } => write!(
                f,
                "packet {number} (TCP connection {connection}), payload byte {}",
                self.offset
            ),
        }
    }
}

impl Stream<'_> {
    /// A raw stream: the file's bytes themselves.
    pub fn raw(bytes: &[u8]) -> Stream<'_> {
        Stream {
            container: Container::Raw,
            bytes: Cow::Borrowed(bytes),
            places: Places::default(),
            breaks: vec![],
            connections: vec![],
            ignored: Ignored::default(),
        }
    }

    /// The independent runs of the stream: `[start, end)` ranges between breaks.
    pub fn runs(&self) -> Vec<(usize, usize)> {
        let mut out = Vec::with_capacity(self.breaks.len() + 1);
        let mut start = 0usize;
        for &b in &self.breaks {
            let b = b as usize;
            if b > start {
                out.push((start, b));
            }
            start = b;
        }
        if self.bytes.len() > start || out.is_empty() {
            out.push((start, self.bytes.len()));
        }
        out
    }
}

/// How far into a raw file the first frame start may be before the file is taken for
/// something else than a capture (a recording that starts inside a frame has one soon).
const FIRST_FRAME_WITHIN: usize = 1 << 16;

/// pcap magic numbers (microsecond and nanosecond, both byte orders) and pcapng's section
/// header block type.
const PCAP_MAGICS: [[u8; 4]; 4] = [
    [0xd4, 0xc3, 0xb2, 0xa1],
    [0xa1, 0xb2, 0xc3, 0xd4],
    [0x4d, 0x3c, 0xb2, 0xa1],
    [0xa1, 0xb2, 0x3c, 0x4d],
];
const PCAPNG_MAGIC: [u8; 4] = [0x0a, 0x0d, 0x0d, 0x0a];

impl Container {
    /// The container of a capture from its first bytes; `None` while they do not tell yet
    /// (fewer than 4 bytes that could begin a pcap magic, or only white space so far), unless
    /// `at_end`. Every reader of captures decides with this, so a file and the same bytes
    /// streamed are read alike. A raw stream is not checked here for being a capture at all
    /// (see [`check_capture`]).
    pub fn detect(prefix: &[u8], at_end: bool) -> Option<Container> {
        let magic = |m: &[u8; 4]| prefix.len() >= 4 && prefix[..4] == *m;
        if PCAP_MAGICS.iter().any(magic) {
            return Some(Container::Pcap);
        }
        if magic(&PCAPNG_MAGIC) {
            return Some(Container::Pcapng);
        }
        let could_be_magic = prefix.len() < 4
            && PCAP_MAGICS
                .iter()
                .chain([&PCAPNG_MAGIC])
                .any(|m| m.starts_with(prefix));
        if could_be_magic && !at_end && !prefix.is_empty() {
            return None;
        }
        match prefix.iter().find(|c| !c.is_ascii_whitespace()) {
            Some(b'[') => Some(Container::PcapngJson),
            Some(_) => Some(Container::Raw),
            None => at_end.then_some(Container::Raw),
        }
    }
}

/// Checks that a whole file is a capture bedscan understands: a container it detects, or a
/// raw stream with a CoLa frame start near its beginning. The error says what the file looks
/// like and which formats are understood.
pub fn check_capture(bytes: &[u8]) -> Result<Container, CaptureError> {
    let not = |why: String| CaptureError::Format {
        path: String::new(),
        message: format!("not a capture bedscan understands: {why}. Understood: {UNDERSTOOD}"),
    };
    match Container::detect(bytes, true).expect("decided at the end") {
        Container::Raw => {
            if bytes.iter().all(|c| c.is_ascii_whitespace()) {
                return Err(not(if bytes.is_empty() {
                    "the file is empty".into()
                } else {
                    format!("the file holds only {} bytes of white space", bytes.len())
                }));
            }
            let head = &bytes[..bytes.len().min(FIRST_FRAME_WITHIN)];
            let frame_start = head
                .windows(2)
                .any(|w| w[0] == STX && (w[1] == b's' || w[1] == STX));
            if frame_start || head.ends_with(&[STX]) {
                Ok(Container::Raw)
            } else {
                Err(not(format!("it starts with {}", describe_start(bytes))))
            }
        }
        c => Ok(c),
    }
}

/// A few words on what a file that is not a capture starts with.
fn describe_start(bytes: &[u8]) -> String {
    let known: &[(&[u8], &str)] = &[
        (b"\x1f\x8b", "gzip data (decompress it first)"),
        (b"PK\x03\x04", "a zip archive (extract it first)"),
        (b"LASF", "a LAS point cloud"),
        (b"#ROSBAG", "a ROS bag (bedscan reads raw telegrams, not LaserScan messages)"),
        (b"{", "a JSON object (a .pcapng.json is a JSON array)"),
        (b"<STX>", "the text `<STX>`: a log that spells out the frame bytes; write the bytes 0x02 / 0x03 instead"),
    ];
    let trimmed = bytes.trim_ascii_start();
    for (magic, what) in known {
        if trimmed.starts_with(magic) {
            return (*what).to_string();
        }
    }
    let hex: Vec<String> = bytes.iter().take(8).map(|b| format!("{b:02x}")).collect();
    format!(
        "bytes {} and no CoLa frame start (02 73 or 02 02 02 02) in its first {} KiB",
        hex.join(" "),
        FIRST_FRAME_WITHIN >> 10
    )
}

/// The scanner's byte stream inside a capture of any understood container (detected as
/// [`Container::detect`] does; a raw stream is taken as it is, see [`check_capture`]).
pub fn unwrap(bytes: &[u8]) -> Result<Stream<'_>, CaptureError> {
    let container = Container::detect(bytes, true).expect("decided at the end");
    match container {
        Container::Raw => Ok(Stream::raw(bytes)),
        Container::PcapngJson => unwrap_pcapng_json(bytes),
        Container::Pcap | Container::Pcapng => crate::pcap::unwrap_pcap(bytes, container),
    }
}

/// The frames of a `.pcapng.json` wrapper: one frame per entry in `tcp.payload`
/// (`02:02:02:02:...`), concatenated.
fn unwrap_pcapng_json(bytes: &[u8]) -> Result<Stream<'static>, CaptureError> {
    #[derive(Deserialize)]
    struct Entry {
        #[serde(rename = "_source")]
        source: Source,
    }
    #[derive(Deserialize)]
    struct Source {
        layers: Layers,
    }
    #[derive(Deserialize)]
    struct Layers {
        tcp: Tcp,
    }
    #[derive(Deserialize)]
    struct Tcp {
        #[serde(rename = "tcp.payload")]
        payload: String,
        #[serde(rename = "Timestamps", default)]
        timestamps: Option<Timestamps>,
    }
    #[derive(Deserialize)]
    struct Timestamps {
        #[serde(rename = "tcp.time_relative")]
        time_relative: Option<String>,
    }
    let wrap = |message: String| CaptureError::Wrapper {
        path: String::new(),
        message,
    };
    let list: Vec<Entry> = serde_json::from_slice(bytes).map_err(|e| {
        wrap(format!(
            "{e} (a sick_scan_xd .pcapng.json is an array of {{\"_source\": {{\"layers\": {{\"tcp\": {{\"tcp.payload\": \"02:02:..\"}}}}}}}})"
        ))
    })?;
    let mut stream = Vec::with_capacity(bytes.len() / 3);
    let mut chunks = Vec::with_capacity(list.len());
    for (i, e) in list.iter().enumerate() {
        let t = e
            .source
            .layers
            .tcp
            .timestamps
            .as_ref()
            .and_then(|t| t.time_relative.as_deref())
            .and_then(|s| s.parse().ok());
        chunks.push(Chunk {
            start: stream.len() as u64,
            origin: Origin::JsonEntry { index: i as u64 },
            host_time_s: t,
        });
        let hex = e.source.layers.tcp.payload.as_bytes();
        if hex.is_empty() {
            continue;
        }
        // "aa:bb:cc": two digits, then a colon before every further byte.
        if (hex.len() + 1) % 3 != 0 {
            return Err(wrap(format!(
                "entry {i}: tcp.payload has {} characters, not `hh:hh:..`",
                hex.len()
            )));
        }
        for (k, pair) in hex.chunks(3).enumerate() {
            let digit = |c: u8| (c as char).to_digit(16);
            match (digit(pair[0]), digit(pair[1]), pair.get(2)) {
                (Some(h), Some(l), None | Some(b':')) => stream.push((h * 16 + l) as u8),
                _ => {
                    return Err(wrap(format!(
                        "entry {i}: tcp.payload byte {k} is not `hh:`"
                    )))
                }
            }
        }
    }
    Ok(Stream {
        container: Container::PcapngJson,
        bytes: Cow::Owned(stream),
        places: Places { chunks },
        breaks: vec![],
        connections: vec![],
        ignored: Ignored::default(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn containers_are_detected_from_the_bytes() {
        let detect = |b: &[u8]| check_capture(b).map_err(|e| e.to_string());
        assert_eq!(detect(b"\x02sSN LMDscandata 1\x03"), Ok(Container::Raw));
        assert_eq!(detect(b"\n\r\n\x02sSN x\x03"), Ok(Container::Raw));
        assert_eq!(detect(b"\x02\x02\x02\x02\x00\x00"), Ok(Container::Raw));
        // A recording that starts inside a frame is still a raw stream.
        assert_eq!(detect(b"00 1 2 3\x03\x02sSN x\x03"), Ok(Container::Raw));
        assert_eq!(detect(b"  [{}]"), Ok(Container::PcapngJson));
        assert_eq!(detect(&[0xd4, 0xc3, 0xb2, 0xa1, 2, 0]), Ok(Container::Pcap));
        assert_eq!(
            detect(&[0x0a, 0x0d, 0x0d, 0x0a, 0, 0]),
            Ok(Container::Pcapng)
        );
        for (bytes, says) in [
            (&b""[..], "empty"),
            (b"\n \n", "white space"),
            (b"\x1f\x8b\x08\x00", "gzip"),
            (b"<STX>sSN LMDscandata<ETX>", "<STX>"),
            (b"hello world", "68 65 6c 6c 6f 20 77 6f"),
        ] {
            let e = detect(bytes).unwrap_err();
            assert!(
                e.contains(says) && e.contains("pcapng") && e.contains("text log"),
                "{e}"
            );
        }
    }

    #[test]
    fn streamed_prefixes_decide_like_the_whole() {
        for whole in [
            &b"\xd4\xc3\xb2\xa1rest"[..],
            b"\x0a\x0d\x0d\x0a....",
            b"  [ {} ]",
            b"\x02sSN x\x03",
            b"\n\n\x02\x02\x02\x02",
        ] {
            let decided = Container::detect(whole, true).unwrap();
            for n in 0..whole.len() {
                if let Some(c) = Container::detect(&whole[..n], false) {
                    assert_eq!(c, decided, "{whole:?} at {n}");
                }
            }
        }
        assert_eq!(Container::detect(b"\xd4\xc3", false), None);
        assert_eq!(Container::detect(b"\xd4\xc3", true), Some(Container::Raw));
        assert_eq!(Container::detect(b"  ", false), None);
    }

    #[test]
    fn runs_split_at_breaks() {
        let mut s = Stream::raw(b"0123456789");
        assert_eq!(s.runs(), vec![(0, 10)]);
        s.breaks = vec![4, 7];
        assert_eq!(s.runs(), vec![(0, 4), (4, 7), (7, 10)]);
        let e = Stream::raw(b"");
        assert_eq!(e.runs(), vec![(0, 0)]);
    }
}
