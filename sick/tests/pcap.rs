//! Raw pcap / pcapng captures, generated here from the bundled LMS111 and MRS1104 recordings
//! (real telegrams of both directions): the TCP conversation is written packet by packet,
//! segmented at seeded random places, with retransmissions, reordered segments, keep-alives,
//! pure ACKs, an unrelated TCP stream and UDP traffic, sequence numbers that wrap, and a
//! second connection. The decoder must find exactly the scans of the recording.

use std::path::PathBuf;
use std::time::Duration;

use bedscan_sick::*;
use etherparse::PacketBuilder;
use pcap_file::pcap::{PcapPacket, PcapWriter};
use pcap_file::pcapng::blocks::enhanced_packet::EnhancedPacketBlock;
use pcap_file::pcapng::blocks::interface_description::InterfaceDescriptionBlock;
use pcap_file::pcapng::PcapNgWriter;
use pcap_file::DataLink;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn recording(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../data/sick")
        .join(name)
}

/// The frames of a `.pcapng.json` recording, in order, each with whether the scanner sent it
/// (from its command type: the wrapper has no direction).
fn frames_of(name: &str) -> Vec<(bool, Vec<u8>)> {
    let stream = pcapng_json_stream(&std::fs::read(recording(name)).unwrap()).unwrap();
    let mut out = vec![];
    let mut p = 0;
    while p < stream.len() {
        assert_eq!(&stream[p..p + 4], &[2, 2, 2, 2], "CoLa-B recordings");
        let len = u32::from_be_bytes(stream[p + 4..p + 8].try_into().unwrap()) as usize;
        let frame = stream[p..p + len + 9].to_vec();
        let ty = &frame[8..11];
        let from_scanner = !matches!(ty, b"sRN" | b"sWN" | b"sMN" | b"sEN");
        out.push((from_scanner, frame));
        p += len + 9;
    }
    out
}

const SCANNER: ([u8; 4], u16) = ([192, 168, 0, 1], 2112);
const HOST: ([u8; 4], u16) = ([192, 168, 0, 100], 51234);

/// One captured packet: time, Ethernet frame.
type Packet = (Duration, Vec<u8>);

/// Writes the packets of TCP connections the way a capture sees them.
struct Conversation {
    rng: ChaCha8Rng,
    packets: Vec<Packet>,
    time: Duration,
    /// Next sequence number of (host -> scanner, scanner -> host).
    seq: [u32; 2],
    host_port: u16,
    /// Segments sent by the scanner, for retransmissions: (seq, payload).
    sent: Vec<(u32, Vec<u8>)>,
    /// What was injected, to check the reassembly's counts.
    retransmitted: u64,
    keep_alives: u64,
}

impl Conversation {
    fn new(seed: u64) -> Self {
        Conversation {
            rng: ChaCha8Rng::seed_from_u64(seed),
            packets: vec![],
            time: Duration::from_secs(1_700_000_000),
            seq: [0, 0],
            host_port: HOST.1,
            sent: vec![],
            retransmitted: 0,
            keep_alives: 0,
        }
    }

    fn packet(&mut self, from_scanner: bool, seq: u32, flags: &str, payload: &[u8]) {
        let (src, dst) = if from_scanner {
            (SCANNER, (HOST.0, self.host_port))
        } else {
            ((HOST.0, self.host_port), SCANNER)
        };
        let b = PacketBuilder::ethernet2([2, 0, 0, 0, 0, 1], [2, 0, 0, 0, 0, 2])
            .ipv4(src.0, dst.0, 64)
            .tcp(src.1, dst.1, seq, 65535);
        let b = if flags.contains('S') { b.syn() } else { b };
        let b = b.ack(0x1234);
        let mut out = Vec::with_capacity(b.size(payload.len()));
        b.write(&mut out, payload).unwrap();
        self.time += Duration::from_micros(self.rng.random_range(5..400));
        self.packets.push((self.time, out));
    }

    /// Opens a connection: SYN, SYN-ACK (with `syn` false the capture starts after them).
    fn open(&mut self, host_port: u16, isn: [u32; 2], syn: bool) {
        self.host_port = host_port;
        if syn {
            self.packet(false, isn[0], "S", &[]);
            self.packet(true, isn[1], "S", &[]);
            self.seq = [isn[0].wrapping_add(1), isn[1].wrapping_add(1)];
        } else {
            self.seq = isn;
        }
        self.sent.clear();
    }

    /// Sends `bytes` in one direction in segments of random size, the scanner's sometimes
    /// out of order, with retransmissions, keep-alives and ACKs of the other side.
    fn send(&mut self, from_scanner: bool, bytes: &[u8]) {
        let d = from_scanner as usize;
        let mut segments = vec![];
        let mut at = 0;
        while at < bytes.len() {
            let n = self.rng.random_range(1..=1460).min(bytes.len() - at);
            segments.push((self.seq[d], bytes[at..at + n].to_vec()));
            self.seq[d] = self.seq[d].wrapping_add(n as u32);
            at += n;
        }
        if from_scanner && segments.len() > 1 && self.rng.random_bool(0.3) {
            let i = self.rng.random_range(0..segments.len() - 1);
            segments.swap(i, i + 1); // reordered in the network
        }
        for (seq, payload) in segments {
            self.packet(from_scanner, seq, "", &payload);
            if from_scanner {
                self.sent.push((seq, payload));
                if self.rng.random_bool(0.1) {
                    // A retransmission of a recent segment, whole or its tail.
                    let k = self.sent.len() - 1 - self.rng.random_range(0..self.sent.len().min(4));
                    let (s, p) = self.sent[k].clone();
                    let skip = self.rng.random_range(0..p.len());
                    self.retransmitted += (p.len() - skip) as u64;
                    self.packet(true, s.wrapping_add(skip as u32), "", &p[skip..]);
                }
                if self.rng.random_bool(0.05) {
                    // A keep-alive: one garbage byte just before the next sequence number.
                    self.keep_alives += 1;
                    self.retransmitted += 1;
                    self.packet(true, self.seq[1].wrapping_sub(1), "", &[0]);
                }
            }
            // The other side acknowledges.
            self.packet(!from_scanner, self.seq[1 - d], "", &[]);
        }
    }

    /// Traffic of other kinds in the same capture: a UDP datagram and an unrelated TCP stream.
    fn other_traffic(&mut self) {
        let b = PacketBuilder::ethernet2([2, 0, 0, 0, 0, 3], [2, 0, 0, 0, 0, 2])
            .ipv4([192, 168, 0, 7], [192, 168, 0, 100], 64)
            .udp(2115, 40000);
        let mut out = vec![];
        b.write(&mut out, b"\x02\x02\x02\x02 not TCP").unwrap();
        self.packets.push((self.time, out));
        let b = PacketBuilder::ethernet2([2, 0, 0, 0, 0, 3], [2, 0, 0, 0, 0, 2])
            .ipv4([192, 168, 0, 7], [192, 168, 0, 100], 64)
            .tcp(80, 40001, 77, 1000);
        let mut out = vec![];
        b.write(&mut out, b"HTTP/1.1 200 OK\r\n\r\nhello").unwrap();
        self.packets.push((self.time, out));
    }

    fn pcap(&self) -> Vec<u8> {
        let mut w = PcapWriter::new(Vec::new()).unwrap();
        for (t, data) in &self.packets {
            w.write_packet(&PcapPacket::new(*t, data.len() as u32, &data[..]).unwrap())
                .unwrap();
        }
        w.into_inner()
    }

    fn pcapng(&self) -> Vec<u8> {
        let mut w = PcapNgWriter::new(Vec::new()).unwrap();
        w.write_pcapng_block(InterfaceDescriptionBlock::new(DataLink::ETHERNET, 65535))
            .unwrap();
        for (t, data) in &self.packets {
            w.write_pcapng_block(EnhancedPacketBlock {
                interface_id: 0,
                timestamp: *t,
                original_len: data.len() as u32,
                data: data[..].into(),
                options: vec![],
            })
            .unwrap();
        }
        w.into_inner()
    }
}

/// A capture of a recording's whole conversation: the start-up and the first half of the
/// frames on one connection (SYN captured, sequence numbers about to wrap), the rest on a
/// second connection from another host port whose SYN the capture missed.
fn conversation(name: &str, seed: u64) -> (Conversation, Vec<(bool, Vec<u8>)>) {
    let frames = frames_of(name);
    let mut c = Conversation::new(seed);
    c.other_traffic();
    c.open(HOST.1, [0xffff_f000, 0xffff_ff00], true);
    let half = frames.len() / 2;
    for (from_scanner, f) in &frames[..half] {
        c.send(*from_scanner, f);
    }
    c.open(HOST.1 + 1, [1000, 0x8000_0000], false);
    for (from_scanner, f) in &frames[half..] {
        c.send(*from_scanner, f);
    }
    (c, frames)
}

fn scans_of(cap: &Capture) -> Vec<&ScanData> {
    cap.scans.iter().map(|r| &r.scan).collect()
}

#[test]
fn pcap_and_pcapng_give_the_scans_of_the_recording() {
    for (name, seed) in [
        ("20210302_lms111.pcapng.json", 1),
        ("20210722_143600_ros2_mrs1104_sick_scan_xd.pcapng.json", 2),
    ] {
        let reference = read_capture(&recording(name)).unwrap();
        let (conv, frames) = conversation(name, seed);
        let host_bytes: usize = frames.iter().filter(|f| !f.0).map(|f| f.1.len()).sum();
        for (container, bytes) in [
            (Container::Pcap, conv.pcap()),
            (Container::Pcapng, conv.pcapng()),
        ] {
            let cap = decode_bytes(&bytes, &DecodeOptions::default())
                .unwrap_or_else(|e| panic!("{name} {container:?}: {e}"));
            assert_eq!(cap.container, container);
            assert_eq!(scans_of(&cap), scans_of(&reference), "{name} {container:?}");
            let (s, r) = (&cap.stats, &reference.stats);
            assert_eq!(
                (s.scan_telegrams, s.duplicates, s.dropped),
                (r.scan_telegrams, r.duplicates, 0)
            );
            // The scanner's telegrams only: the host's requests are counted apart.
            for (telegram, n) in &r.telegrams_by_name {
                let scanner = !["sRN", "sWN", "sMN", "sEN"].contains(&&telegram[..3]);
                assert_eq!(
                    s.telegrams_by_name.get(telegram).copied(),
                    scanner.then_some(*n)
                );
            }
            assert_eq!(cap.ignored.host_to_scanner_bytes, host_bytes as u64);
            assert_eq!(cap.ignored.other_tcp_streams, 1);
            assert_eq!(cap.ignored.non_tcp_packets, 1);
            assert_eq!(cap.connections.len(), 2);
            let retransmitted: u64 = cap.connections.iter().map(|c| c.retransmitted_bytes).sum();
            assert_eq!(retransmitted, conv.retransmitted);
            let conflicting: u64 = cap.connections.iter().map(|c| c.conflicting_bytes).sum();
            assert!(conflicting <= conv.keep_alives);
            assert!(cap.connections.iter().all(|c| c.holes == 0));
            assert!(cap.connections.iter().any(|c| c.out_of_order_segments > 0));
            assert!(cap.connections[0].syn_seen && !cap.connections[1].syn_seen);
            assert_eq!(cap.connections[0].scanner, "192.168.0.1:2112");
            assert_eq!(cap.connections[1].host, "192.168.0.100:51235");
            // The start-up answers are the scanner's: the device is known.
            assert_eq!(cap.device, reference.device);
            // Host time: the capture time of the packet holding the frame's first byte.
            let t0 = cap.scans[0].host_time_s.unwrap();
            assert!((1.7e9..1.8e9).contains(&t0), "{t0}");
            assert!(cap
                .scans
                .windows(2)
                .all(|w| w[1].host_time_s >= w[0].host_time_s));
        }
    }
}

#[test]
fn a_packet_the_capture_missed_costs_its_frame_and_is_named() {
    let name = "20210302_lms111.pcapng.json";
    let (mut conv, _) = conversation(name, 3);
    // Drop a scanner segment in the middle of the first connection's scans.
    let victim = conv
        .packets
        .iter()
        .enumerate()
        .skip(conv.packets.len() / 4)
        .find(|(_, (_, p))| p.len() > 200 && p[26..30] == SCANNER.0)
        .map(|(i, _)| i)
        .unwrap();
    conv.packets.remove(victim);
    let bytes = conv.pcap();
    let e = decode_bytes(&bytes, &DecodeOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("packet") && e.contains("TCP connection 0"),
        "{e}"
    );
    let skip = DecodeOptions {
        on_error: OnError::Skip,
        max_drop_fraction: 0.05,
    };
    let cap = decode_bytes(&bytes, &skip).unwrap();
    let reference = read_capture(&recording(name)).unwrap();
    assert_eq!(cap.connections[0].holes, 1);
    assert!(cap.connections[0].missing_bytes > 200);
    // Only the frames the hole touches are lost (a segment of at most 1460 bytes touches at
    // most three 1191-byte frames).
    let lost = reference.scans.len() - cap.scans.len();
    assert!((1..=3).contains(&lost), "{lost}");
    assert!(cap.stats.dropped >= 1);
    for s in &cap.scans {
        assert!(reference.scans.iter().any(|r| r.scan == s.scan));
    }
}

#[test]
fn a_capture_without_the_scanner_names_what_it_holds() {
    let mut c = Conversation::new(4);
    c.other_traffic();
    c.open(HOST.1, [10, 20], true);
    c.send(false, b"\x02sRN DeviceIdent\x03");
    let e = decode_bytes(&c.pcap(), &DecodeOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("no TCP stream")
            && e.contains("1 other TCP stream")
            && e.contains("17 bytes of host commands")
            && e.contains("UDP"),
        "{e}"
    );
}
