//! pcap and pcapng captures (Wireshark, tcpdump, dumpcap): the packets are read with the
//! `pcap-file` crate, their headers with `etherparse`, and each TCP direction is reassembled
//! by sequence number here.
//!
//! Reassembly, per direction of each connection (a new SYN on the same addresses and ports
//! starts a new connection):
//! - the stream starts at the SYN's sequence number + 1, or, without a captured SYN, at the
//!   lowest sequence number seen (sequence numbers are compared modulo 2^32 relative to the
//!   first one, so a wrap inside the capture is no problem);
//! - segments are placed by sequence number, whatever order they arrived in; bytes received
//!   twice (retransmissions, keep-alives) are kept once, the first copy winning, and counted;
//! - a gap in the sequence space (a packet the capture missed) ends the run: the bytes after
//!   it start a new independent run, so no frame is glued together across it.
//!
//! A direction is the scanner's when its bytes hold scanner telegrams (`sSN`, `sRA`, `sAN`,
//! `sEA`, `sWA`, `sMA`, `sFA` after a frame start); the host's when they hold requests
//! (`sRN`, `sWN`, `sMN`, `sEN`); anything else is other traffic and ignored.

use std::borrow::Cow;
use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};

use etherparse::{NetSlice, SlicedPacket, TransportSlice};
use pcap_file::pcap::PcapReader;
use pcap_file::pcapng::{Block, PcapNgReader};
use pcap_file::DataLink;

use crate::container::{Chunk, Connection, Container, Ignored, Origin, Stream};
use crate::error::CaptureError;
use crate::frame::{COLA_B_MAGIC, STX};

/// One TCP segment with payload, as captured.
struct Segment {
    /// Sequence number of the first payload byte.
    seq: u32,
    payload: Vec<u8>,
    /// 1-based packet number in the file.
    packet: u64,
    time_s: f64,
}

/// One direction of one TCP connection.
#[derive(Default)]
struct Direction {
    source: Option<SocketAddr>,
    destination: Option<SocketAddr>,
    /// Sequence number of the SYN + 1, when the SYN was captured.
    start: Option<u32>,
    segments: Vec<Segment>,
    /// Packet number and time of the first packet (for ordering connections).
    first_packet: u64,
}

/// A reassembled direction: contiguous runs of bytes, each with its chunks.
struct Reassembled {
    bytes: Vec<u8>,
    /// (offset in `bytes`, packet, time) where each packet's new bytes start.
    chunks: Vec<(u64, u64, f64)>,
    /// Offsets in `bytes` where a run starts after a hole.
    breaks: Vec<u64>,
    stats: Connection,
}

/// What one packet is, for reassembly.
enum Parsed<'a> {
    Tcp {
        source: SocketAddr,
        destination: SocketAddr,
        seq: u32,
        syn: bool,
        payload: &'a [u8],
    },
    NotTcp,
    Unreadable,
}

/// Link types whose packets this reader can take apart.
fn parse_packet(link: DataLink, data: &[u8]) -> Result<Parsed<'_>, String> {
    let sliced = match link {
        DataLink::ETHERNET => SlicedPacket::from_ethernet(data),
        DataLink::LINUX_SLL => SlicedPacket::from_linux_sll(data),
        DataLink::RAW | DataLink::IPV4 | DataLink::IPV6 => SlicedPacket::from_ip(data),
        // BSD loopback: a 4-byte address family in host byte order, then IP.
        DataLink::NULL | DataLink::LOOP => match data.get(4..) {
            Some(ip) => SlicedPacket::from_ip(ip),
            None => return Ok(Parsed::Unreadable),
        },
        // Linux cooked v2: a 20-byte header whose first two bytes are the protocol.
        DataLink::LINUX_SLL2 => match data.get(20..) {
            Some(ip) if matches!(data[..2], [0x08, 0x00] | [0x86, 0xdd]) => {
                SlicedPacket::from_ip(ip)
            }
            Some(_) => return Ok(Parsed::NotTcp),
            None => return Ok(Parsed::Unreadable),
        },
        other => {
            return Err(format!(
                "link type {other:?} ({}) is not supported (Ethernet, Linux cooked v1/v2, loopback and raw IP are)",
                u32::from(other)
            ))
        }
    };
    let Ok(p) = sliced else {
        return Ok(Parsed::Unreadable);
    };
    let (src, dst) = match &p.net {
        Some(NetSlice::Ipv4(ip)) => {
            if ip.is_payload_fragmented() {
                return Ok(Parsed::NotTcp);
            }
            let h = ip.header();
            (
                IpAddr::V4(h.source_addr()),
                IpAddr::V4(h.destination_addr()),
            )
        }
        Some(NetSlice::Ipv6(ip)) => {
            if ip.is_payload_fragmented() {
                return Ok(Parsed::NotTcp);
            }
            let h = ip.header();
            (
                IpAddr::V6(h.source_addr()),
                IpAddr::V6(h.destination_addr()),
            )
        }
        _ => return Ok(Parsed::NotTcp),
    };
    match &p.transport {
        Some(TransportSlice::Tcp(tcp)) => Ok(Parsed::Tcp {
            source: SocketAddr::new(src, tcp.source_port()),
            destination: SocketAddr::new(dst, tcp.destination_port()),
            seq: tcp.sequence_number(),
            syn: tcp.syn(),
            payload: tcp.payload(),
        }),
        _ => Ok(Parsed::NotTcp),
    }
}

/// Who sends a direction's bytes, from the command types after its frame starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Sender {
    Scanner,
    Host,
    Neither,
}

fn sender(bytes: &[u8]) -> Sender {
    const SCANNER: [&[u8; 3]; 7] = [b"sSN", b"sRA", b"sAN", b"sEA", b"sWA", b"sMA", b"sFA"];
    const HOST: [&[u8; 3]; 4] = [b"sRN", b"sWN", b"sMN", b"sEN"];
    let mut host = false;
    for (i, _) in bytes.iter().enumerate().filter(|(_, &c)| c == STX) {
        let ty = if bytes[i..].starts_with(&COLA_B_MAGIC) {
            bytes.get(i + 8..i + 11)
        } else {
            bytes.get(i + 1..i + 4)
        };
        let Some(ty) = ty else { continue };
        if SCANNER.iter().any(|t| &t[..] == ty) {
            return Sender::Scanner;
        }
        host |= HOST.iter().any(|t| &t[..] == ty);
    }
    if host {
        Sender::Host
    } else {
        Sender::Neither
    }
}

impl Direction {
    /// Places the segments by sequence number; see the module doc.
    fn reassemble(mut self) -> Reassembled {
        let mut stats = Connection {
            scanner: self.source.map_or_else(String::new, |a| a.to_string()),
            host: self.destination.map_or_else(String::new, |a| a.to_string()),
            packets: self.segments.len() as u64,
            payload_bytes: self.segments.iter().map(|s| s.payload.len() as u64).sum(),
            syn_seen: self.start.is_some(),
            ..Default::default()
        };
        // Offsets relative to the first segment's sequence number, signed, so that a
        // segment from before it (reordered) or a wrap of the 32-bit space is placed right.
        let reference = self.start.unwrap_or(self.segments[0].seq);
        let relative = |seq: u32| seq.wrapping_sub(reference) as i32 as i64;
        let mut last_end = i64::MIN;
        for s in &self.segments {
            let at = relative(s.seq);
            if at < last_end {
                stats.out_of_order_segments += 1;
            }
            last_end = last_end.max(at + s.payload.len() as i64);
        }
        let base = match self.start {
            Some(_) => 0,
            None => self
                .segments
                .iter()
                .map(|s| relative(s.seq))
                .min()
                .unwrap_or(0),
        };
        // Stable: of two segments at the same place, the one captured first comes first.
        self.segments.sort_by_key(|s| relative(s.seq));
        let mut out = Reassembled {
            bytes: Vec::with_capacity(stats.payload_bytes as usize),
            chunks: vec![],
            breaks: vec![],
            stats,
        };
        // `end`: sequence offset (from `base`) of the next byte the stream needs.
        let mut end = 0i64;
        for s in &self.segments {
            let start = relative(s.seq) - base;
            let stop = start + s.payload.len() as i64;
            if start < 0 {
                // Before the SYN: not part of this connection's stream.
                continue;
            }
            if start > end {
                out.stats.holes += 1;
                out.stats.missing_bytes += (start - end) as u64;
                out.breaks.push(out.bytes.len() as u64);
                end = start;
            }
            if stop <= end {
                let old = &out.bytes[out.bytes.len() - (end - start) as usize..];
                let old = &old[..s.payload.len()];
                out.stats.retransmitted_bytes += s.payload.len() as u64;
                out.stats.conflicting_bytes +=
                    old.iter().zip(&s.payload).filter(|(a, b)| a != b).count() as u64;
                continue;
            }
            let overlap = (end - start) as usize;
            if overlap > 0 {
                let old = &out.bytes[out.bytes.len() - overlap..];
                out.stats.retransmitted_bytes += overlap as u64;
                out.stats.conflicting_bytes +=
                    old.iter().zip(&s.payload).filter(|(a, b)| a != b).count() as u64;
            }
            out.chunks
                .push((out.bytes.len() as u64, s.packet, s.time_s));
            out.bytes.extend_from_slice(&s.payload[overlap..]);
            end = stop;
        }
        out.stats.stream_bytes = out.bytes.len() as u64;
        out
    }
}

/// Reads every packet of a pcap or pcapng file: (1-based number, link type, time, data).
fn for_each_packet(
    bytes: &[u8],
    container: Container,
    mut f: impl FnMut(u64, DataLink, f64, &[u8]) -> Result<(), String>,
) -> Result<(), String> {
    let mut number = 0u64;
    match container {
        Container::Pcap => {
            let mut reader = PcapReader::new(bytes).map_err(|e| format!("pcap header: {e}"))?;
            let link = reader.header().datalink;
            while let Some(packet) = reader.next_packet() {
                number += 1;
                let packet = packet.map_err(|e| format!("packet {number}: {e}"))?;
                f(
                    number,
                    link,
                    packet.timestamp().as_secs_f64(),
                    packet.data(),
                )?;
            }
        }
        Container::Pcapng => {
            let mut reader =
                PcapNgReader::new(bytes).map_err(|e| format!("pcapng section header: {e}"))?;
            while let Some(block) = reader.next_block() {
                let (block, state) =
                    block.map_err(|e| format!("block after packet {number}: {e}"))?;
                let (interface, time, data) = match &block {
                    Block::EnhancedPacket(p) => (
                        p.interface_id as usize,
                        p.timestamp.as_secs_f64(),
                        &p.data[..],
                    ),
                    Block::SimplePacket(p) => (0, f64::NAN, &p.data[..]),
                    Block::Packet(p) => (
                        p.interface_id as usize,
                        p.timestamp.as_secs_f64(),
                        &p.data[..],
                    ),
                    _ => continue,
                };
                number += 1;
                let link = state
                    .interfaces()
                    .get(interface)
                    .map(|i| i.linktype)
                    .ok_or_else(|| {
                        format!("packet {number}: interface {interface} is not described")
                    })?;
                f(number, link, time, data)?;
            }
        }
        _ => unreachable!("only pcap and pcapng come here"),
    }
    Ok(())
}

/// The scanner's byte stream of a pcap/pcapng capture.
pub(crate) fn unwrap_pcap(
    bytes: &[u8],
    container: Container,
) -> Result<Stream<'static>, CaptureError> {
    let fail = |message: String| CaptureError::Format {
        path: String::new(),
        message: format!("{}: {message}", container.name()),
    };
    let mut ignored = Ignored::default();
    // Directions by (source, destination); a SYN on a direction that already has data
    // starts a new connection, so the old one moves to `done`.
    let mut open: HashMap<(SocketAddr, SocketAddr), Direction> = HashMap::new();
    let mut done: Vec<Direction> = vec![];
    for_each_packet(bytes, container, |number, link, time_s, data| {
        match parse_packet(link, data)? {
            Parsed::NotTcp => ignored.non_tcp_packets += 1,
            Parsed::Unreadable => ignored.unreadable_packets += 1,
            Parsed::Tcp {
                source,
                destination,
                seq,
                syn,
                payload,
            } => {
                let key = (source, destination);
                if syn && open.get(&key).is_some_and(|d| !d.segments.is_empty()) {
                    done.extend(open.remove(&key));
                }
                let d = open.entry(key).or_insert_with(|| Direction {
                    source: Some(source),
                    destination: Some(destination),
                    first_packet: number,
                    ..Default::default()
                });
                if syn {
                    d.start = Some(seq.wrapping_add(1));
                }
                if !payload.is_empty() {
                    d.segments.push(Segment {
                        seq,
                        payload: payload.to_vec(),
                        packet: number,
                        time_s,
                    });
                }
            }
        }
        Ok(())
    })
    .map_err(fail)?;
    done.extend(open.into_values());
    done.retain(|d| !d.segments.is_empty());
    done.sort_by_key(|d| d.first_packet);

    let mut stream = Stream::raw(&[]);
    stream.container = container;
    let mut out = Vec::new();
    for d in done {
        let r = d.reassemble();
        match sender(&r.bytes) {
            Sender::Host => {
                ignored.host_to_scanner_bytes += r.bytes.len() as u64;
                continue;
            }
            Sender::Neither => {
                ignored.other_tcp_streams += 1;
                continue;
            }
            Sender::Scanner => {}
        }
        let connection = stream.connections.len();
        let base = out.len() as u64;
        if base > 0 {
            stream.breaks.push(base);
        }
        stream.breaks.extend(r.breaks.iter().map(|b| base + b));
        stream
            .places
            .chunks
            .extend(r.chunks.iter().map(|&(at, packet, time)| Chunk {
                start: base + at,
                origin: Origin::Packet {
                    number: packet,
                    connection,
                },
                host_time_s: time.is_finite().then_some(time),
            }));
        out.extend_from_slice(&r.bytes);
        stream.connections.push(r.stats);
    }
    if stream.connections.is_empty() {
        return Err(fail(format!(
            "no TCP stream in it carries SICK scanner telegrams (it has {} other TCP stream(s), {} bytes of host commands, {} packet(s) that are not TCP, {} unreadable packet(s)). bedscan reads the scanner's CoLa telegrams over TCP (ports 2111/2112); UDP outputs (compact or MSGPACK formats) are not supported",
            ignored.other_tcp_streams,
            ignored.host_to_scanner_bytes,
            ignored.non_tcp_packets,
            ignored.unreadable_packets
        )));
    }
    stream.breaks.dedup();
    stream.bytes = Cow::Owned(out);
    stream.ignored = ignored;
    Ok(stream)
}
