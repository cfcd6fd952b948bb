//! `decode_sick` on every bundled real recording (data/sick/, Apache-2.0, SOURCES.md there):
//! counts, device summary, and every point checked against an independent reading of the
//! telegrams written here (fixed CoLa-B offsets of the spec's §5 table, not the decoder).

use std::path::PathBuf;

use bedscan_pipeline::{BuildContext, Input, Output, RunContext, Stage};
use bedscan_stages::decode_sick::DecodeSick;
use serde_json::{json, Value};

fn recording(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../data/sick")
        .join(name)
}

/// One channel of a scan telegram read by hand.
#[derive(Debug)]
struct RawChannel {
    name: String,
    start: i32,
    step: u16,
    data: Vec<u16>,
}

/// One scan telegram read by hand: the fields the cloud and the summary depend on.
#[derive(Debug)]
struct Raw {
    version: u16,
    serial: u32,
    telegram_counter: u16,
    scan_counter: u16,
    layer: i16,
    time_us: u32,
    scan_frequency: u32,
    measurement_frequency: u32,
    encoders: u16,
    channels_16: Vec<RawChannel>,
    channels_8: Vec<RawChannel>,
    /// DIST1 (asserted to be the first 16-bit channel), as `dist` of the old reading.
    dist: Vec<u16>,
}

impl Raw {
    fn channel(&self, name: &str) -> Option<(&RawChannel, u8)> {
        (self.channels_16.iter().map(|c| (c, 16)))
            .chain(self.channels_8.iter().map(|c| (c, 8)))
            .find(|(c, _)| c.name == name)
    }
}

fn be16(b: &[u8], o: usize) -> u16 {
    u16::from_be_bytes([b[o], b[o + 1]])
}
fn be32(b: &[u8], o: usize) -> u32 {
    u32::from_be_bytes(b[o..o + 4].try_into().unwrap())
}

/// The channels of one block (16- or 8-bit values) from byte `o`: count, then per channel
/// name (5), scale (4), offset (4), start (4), step (2), count (2), values. Returns the
/// channels and the offset after them.
fn read_channels(b: &[u8], mut o: usize, width: usize) -> (Vec<RawChannel>, usize) {
    let n = be16(b, o);
    o += 2;
    let mut out = vec![];
    for _ in 0..n {
        let name = String::from_utf8(b[o..o + 5].to_vec()).unwrap();
        // Every bundled recording: scale factor 1.0 (3F800000), offset 0.
        assert_eq!(be32(b, o + 5), 0x3F80_0000, "{name}: scale factor 1");
        assert_eq!(be32(b, o + 9), 0, "{name}: offset 0");
        let start = be32(b, o + 13) as i32;
        let step = be16(b, o + 17);
        let count = be16(b, o + 19) as usize;
        o += 21;
        let data = (0..count)
            .map(|i| match width {
                16 => be16(b, o + 2 * i),
                _ => b[o + i] as u16,
            })
            .collect();
        o += count * width / 8;
        out.push(RawChannel {
            name,
            start,
            step,
            data,
        });
    }
    (out, o)
}

/// The CoLa-B frames of a `.pcapng.json`: each entry's `tcp.payload` as bytes.
fn frames(name: &str) -> Vec<Vec<u8>> {
    if name.ends_with(".pcapng") {
        return pcapng_frames(name);
    }
    let json: Value = serde_json::from_slice(&std::fs::read(recording(name)).unwrap()).unwrap();
    json.as_array()
        .unwrap()
        .iter()
        .map(|entry| {
            let hex = entry["_source"]["layers"]["tcp"]["tcp.payload"]
                .as_str()
                .unwrap();
            hex.split(':')
                .map(|h| u8::from_str_radix(h, 16).unwrap())
                .collect()
        })
        .collect()
}

/// The CoLa-B frames the scanner (TCP port 2112) sent in a little-endian pcapng of
/// Ethernet/IPv4 packets (sick_scan_xd's `test.pcapng`): its enhanced packet blocks'
/// TCP payloads placed by sequence number (the first copy of a byte wins), then cut by
/// each frame's length field.
fn pcapng_frames(name: &str) -> Vec<Vec<u8>> {
    let d = std::fs::read(recording(name)).unwrap();
    let le32 = |o: usize| u32::from_le_bytes(d[o..o + 4].try_into().unwrap()) as usize;
    assert_eq!(le32(8), 0x1A2B_3C4D, "little-endian section");
    let mut segments = std::collections::BTreeMap::new();
    let mut o = 0;
    while o + 8 <= d.len() {
        let (kind, len) = (le32(o), le32(o + 4));
        if kind == 6 {
            let pkt = &d[o + 28..o + 28 + le32(o + 20)];
            if pkt[12..14] == [8, 0] && pkt[14 + 9] == 6 {
                let ip = &pkt[14..];
                let ihl = (ip[0] & 15) as usize * 4;
                let total = be16(ip, 2) as usize;
                let tcp = &ip[ihl..total];
                let off = (tcp[12] >> 4) as usize * 4;
                if be16(tcp, 0) == 2112 && tcp.len() > off {
                    segments
                        .entry(be32(tcp, 4))
                        .or_insert_with(|| tcp[off..].to_vec());
                }
            }
        }
        o += len;
    }
    let mut stream: Vec<u8> = vec![];
    let mut next: Option<u32> = None;
    for (seq, payload) in segments {
        let skip = next.map_or(0, |n| n.saturating_sub(seq) as usize);
        if skip < payload.len() {
            stream.extend(&payload[skip..]);
            next = Some(seq.wrapping_add(payload.len() as u32));
        }
    }
    let mut out = vec![];
    let mut i = 0;
    while let Some(k) = stream[i..].windows(4).position(|w| w == [2, 2, 2, 2]) {
        let start = i + k;
        let end = start + be32(&stream, start + 4) as usize + 9;
        if end > stream.len() {
            break;
        }
        out.push(stream[start..end].to_vec());
        i = end;
    }
    out
}

/// The scan telegrams of a `.pcapng.json` without duplicates, read in sequence with the
/// field widths of the spec's CoLa-B table (docs/sick-data.md "Telegrams"), written here
/// and not with the decoder: header at fixed offsets up to the encoder count (byte 60),
/// then the encoder block, the 16-bit and the 8-bit channel blocks. The frame's length
/// field and XOR checksum are checked.
fn independent_reading(name: &str) -> Vec<Raw> {
    let mut seen = std::collections::HashSet::new();
    let mut out = vec![];
    for b in frames(name) {
        if b.get(8..24).is_none_or(|c| c != b"sSN LMDscandata ") || !seen.insert(b.clone()) {
            continue;
        }
        assert_eq!(b[..4], [2, 2, 2, 2]);
        assert_eq!(be32(&b, 4) as usize + 9, b.len(), "length field");
        let xor = b[8..b.len() - 1].iter().fold(0u8, |x, v| x ^ v);
        assert_eq!(xor, b[b.len() - 1], "checksum");
        let encoders = be16(&b, 60);
        let (channels_16, o) = read_channels(&b, 62 + 6 * encoders as usize, 16);
        let (channels_8, _) = read_channels(&b, o, 8);
        assert_eq!(
            channels_16[0].name, "DIST1",
            "DIST1 is the first 16-bit channel"
        );
        out.push(Raw {
            version: be16(&b, 24),
            serial: be32(&b, 28),
            telegram_counter: be16(&b, 34),
            scan_counter: be16(&b, 36),
            layer: be16(&b, 50) as i16,
            time_us: be32(&b, 38),
            scan_frequency: be32(&b, 52),
            measurement_frequency: be32(&b, 56),
            encoders,
            dist: channels_16[0].data.clone(),
            channels_16,
            channels_8,
        });
    }
    out
}

fn decode(name: &str, options: Value) -> Output {
    let mut o = options;
    o["file"] = json!(recording(name));
    let stage =
        DecodeSick::new(serde_json::from_value(o).unwrap(), &BuildContext::default()).unwrap();
    stage
        .run(&Input::default(), &RunContext::default())
        .unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// Every point of the decoded cloud against the hand reading: position from the spec's
/// formula (elevation phi = -value / 100 deg for the MRS1000), beam angle, range, layer,
/// and that exactly the beams with a range of at least 50 mm made points.
fn check_points(name: &str, out: &Output, raws: &[Raw], mrs: bool) {
    let c = out.cloud.as_ref().unwrap();
    let (si, bi) = (
        c.scan_index.as_ref().unwrap(),
        c.beam_index.as_ref().unwrap(),
    );
    let expected: usize = raws
        .iter()
        .map(|r| r.dist.iter().filter(|&&d| d >= 50).count())
        .sum();
    assert_eq!(c.len(), expected, "{name}: points");
    for j in 0..c.len() {
        let raw = &raws[si[j] as usize];
        let i = bi[j] as usize;
        let r = raw.dist[i] as f64 / 1000.0;
        let d1 = &raw.channels_16[0];
        let theta_deg = (d1.start as f64 + i as f64 * d1.step as f64) / 1e4;
        let theta = theta_deg.to_radians();
        let phi = if mrs {
            (-(raw.layer as f64) / 100.0).to_radians()
        } else {
            assert_eq!(raw.layer, 0);
            0.0
        };
        let want = [
            r * phi.sin(),
            r * phi.cos() * theta.cos(),
            r * phi.cos() * theta.sin(),
        ];
        let got = [c.x[j] as f64, c.y[j] as f64, c.z[j] as f64];
        for k in 0..3 {
            assert!(
                (got[k] - want[k]).abs() < 2e-6,
                "{name}: point {j} (scan {}, beam {i}) axis {k}: {} vs {}",
                si[j],
                got[k],
                want[k]
            );
        }
        assert!((c.range_m.as_ref().unwrap()[j] as f64 - r).abs() < 1e-6);
        let angle = c.beam_angle_deg.as_ref().unwrap()[j] as f64;
        assert!(
            (angle - theta_deg).abs() < 1e-4,
            "{name}: point {j} angle {angle}"
        );
        // Remission: the raw RSSI1 value of the same beam, whatever its width.
        match (raw.channel("RSSI1"), c.intensity.as_ref()) {
            (Some((rssi, _)), Some(intensity)) => assert_eq!(intensity[j], rssi.data[i]),
            (None, intensity) => assert!(intensity.is_none(), "{name}: no RSSI, no intensity"),
            (Some(_), None) => panic!("{name}: RSSI1 sent, no intensity column"),
        }
    }
}

#[test]
fn the_device_is_named_from_the_recordings_own_answers() {
    // No option: the LMS111 recording has no DeviceIdent (unidentified, firmware known),
    // the MRS1104 one names itself.
    let lms = decode("20210302_lms111.pcapng.json", json!({}));
    let d = &lms.summary["device"];
    assert_eq!(d["family"], Value::Null);
    assert_eq!(d["firmware"], "V1.80.2  ");
    assert_eq!(d["serial_number"], 18090362);
    assert_eq!(d["location_name"], "not defined");
    let mrs = decode(
        "20210722_143600_ros2_mrs1104_sick_scan_xd.pcapng.json",
        json!({}),
    );
    let d = &mrs.summary["device"];
    assert_eq!(d["family"], "MRS1000");
    assert_eq!(d["device_ident"], "MRS1xxxx");
    assert_eq!(d["device_ident_version"], "1.0.0.0R");
    assert_eq!(d["firmware"], "V 1.0.0");
    assert_eq!(d["serial_number_answer"], "17100001");
    assert_eq!(d["serial_number"], 17100001);
    // The line `bedscan run` prints, as docs/sick-data.md "The decode summary" shows it.
    assert_eq!(
        mrs.summary["headline"],
        "MRS1000 (firmware V 1.0.0, serial 17100001), CoLa-B in a sick_scan_xd .pcapng.json; 96 scans x 1101 beams from -47.5 deg by 0.25 deg, 50 Hz; 4 layers; DIST1 16-bit; 1 echo(es) (first); no encoder; 103974 points, dropped: 1722 no echo, 0 below 0.05 m"
    );
}

#[test]
fn mrs1104_layers_are_placed_by_their_elevation_with_their_own_beam_time() {
    let name = "20210722_143600_ros2_mrs1104_sick_scan_xd.pcapng.json";
    let raws = independent_reading(name);
    assert_eq!(raws.len(), 96);
    let out = decode(name, json!({}));
    check_points(name, &out, &raws, true);
    let s = &out.summary;
    assert_eq!(s["multi_layer"], true);
    let layers = s["layers"].as_array().unwrap();
    let elevations: Vec<f64> = layers
        .iter()
        .map(|l| l["elevation_deg"].as_f64().unwrap())
        .collect();
    assert_eq!(elevations, vec![-2.5, 0.0, 2.5, 5.0]);
    for l in layers {
        assert_eq!(l["telegrams"], 24);
        // Each layer comes back every 80.4 ms (four layers of 20 ms telegrams).
        let p = l["median_period_s"].as_f64().unwrap();
        assert!((0.0800..0.0810).contains(&p), "{p}");
    }
    let c = out.cloud.as_ref().unwrap();
    let (t, si, bi, layer) = (
        c.time_s.as_ref().unwrap(),
        c.scan_index.as_ref().unwrap(),
        c.beam_index.as_ref().unwrap(),
        c.layer.as_ref().unwrap(),
    );
    for j in (0..c.len()).step_by(97) {
        let raw = &raws[si[j] as usize];
        // Beam time: the telegram's stamp plus the beam index over its 18 kHz.
        assert_eq!(raw.measurement_frequency, 180);
        let want = raw.time_us as f64 * 1e-6 + bi[j] as f64 / 18_000.0;
        assert!((t[j] - want).abs() < 1e-9, "{} vs {want}", t[j]);
        let want_layer = match raw.layer {
            250 => 0,
            0 => 1,
            -250 => 2,
            _ => 3,
        };
        assert_eq!(layer[j], want_layer);
    }
}

/// RMS and largest distance of points to their least-squares plane, and its unit normal.
fn plane_fit(points: &[[f64; 3]]) -> (f64, f64, nalgebra::Vector3<f64>) {
    let n = points.len() as f64;
    let c = points.iter().fold(nalgebra::Vector3::zeros(), |s, p| {
        s + nalgebra::Vector3::from(*p)
    }) / n;
    let cov = points.iter().fold(nalgebra::Matrix3::zeros(), |s, p| {
        let d = nalgebra::Vector3::from(*p) - c;
        s + d * d.transpose()
    });
    let eig = cov.symmetric_eigen();
    let k = eig.eigenvalues.imin();
    let normal = eig.eigenvectors.column(k).into_owned();
    let d: Vec<f64> = points
        .iter()
        .map(|p| (nalgebra::Vector3::from(*p) - c).dot(&normal))
        .collect();
    let rms = (d.iter().map(|x| x * x).sum::<f64>() / n).sqrt();
    (rms, d.iter().fold(0.0, |m, x| m.max(x.abs())), normal)
}

/// The flat wall 1.1..1.4 m in front of the MRS1104 (beams 190..230, SICK angle 0..10 deg),
/// seen by all four layers in all 96 telegrams: its points, as decoded, lie on one plane
/// within the beams' own noise, and that plane is the wall, not the scan plane (the layers
/// spread 17 cm along x0 and the normal is perpendicular to x0). The same ranges placed with
/// half or one and a half times each layer's elevation fit worse; with no elevation (the old
/// decoder) they collapse into the scan plane x0 = 0. Flipping the elevations' sign mirrors
/// the cloud across the scan plane and fits exactly as well: planarity checks that the
/// elevations are applied with the right magnitude, not their sign (docs/sick-data.md).
#[test]
fn mrs1104_one_flat_wall_seen_by_all_four_layers_fits_one_plane() {
    let out = decode(
        "20210722_143600_ros2_mrs1104_sick_scan_xd.pcapng.json",
        json!({}),
    );
    let c = out.cloud.as_ref().unwrap();
    let elevation: Vec<f64> = out.summary["layers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l["elevation_deg"].as_f64().unwrap().to_radians())
        .collect();
    let (bi, layer, range) = (
        c.beam_index.as_ref().unwrap(),
        c.layer.as_ref().unwrap(),
        c.range_m.as_ref().unwrap(),
    );
    let wall: Vec<usize> = (0..c.len())
        .filter(|&j| (190..230).contains(&bi[j]))
        .collect();
    assert_eq!(wall.len(), 3840, "every beam of the window hit the wall");
    let mut per_layer = [0usize; 4];
    wall.iter().for_each(|&j| per_layer[layer[j] as usize] += 1);
    assert_eq!(per_layer, [960; 4]);
    let decoded: Vec<[f64; 3]> = wall
        .iter()
        .map(|&j| [c.x[j] as f64, c.y[j] as f64, c.z[j] as f64])
        .collect();
    // The same range and beam angle with each layer's elevation scaled by `k`.
    let placed = |k: f64| -> Vec<[f64; 3]> {
        wall.iter()
            .map(|&j| {
                let (r, phi) = (range[j] as f64, k * elevation[layer[j] as usize]);
                let theta = (c.z[j] as f64).atan2(c.y[j] as f64);
                [
                    r * phi.sin(),
                    r * phi.cos() * theta.cos(),
                    r * phi.cos() * theta.sin(),
                ]
            })
            .collect()
    };
    let (rms, max, normal) = plane_fit(&decoded);
    assert!(rms < 2.0e-3 && max < 10e-3, "rms {rms} max {max}");
    assert!(normal.x.abs() < 0.05, "the wall's normal {normal}");
    let x_span = decoded.iter().map(|p| p[0]).fold(f64::MIN, f64::max)
        - decoded.iter().map(|p| p[0]).fold(f64::MAX, f64::min);
    assert!(x_span > 0.15, "the layers spread {x_span} m along x0");
    eprintln!(
        "MRS1104 wall, {} points: plane rms {:.3} mm, max {:.2} mm, normal {:.3?}, x0 span {:.3} m",
        wall.len(),
        rms * 1e3,
        max * 1e3,
        normal.as_slice(),
        x_span
    );
    for k in [0.5, 1.5] {
        let (worse, _, _) = plane_fit(&placed(k));
        eprintln!("  elevations x {k}: plane rms {:.3} mm", worse * 1e3);
        assert!(worse > 1.03 * rms, "elevation x {k}: rms {worse} vs {rms}");
    }
    let (_, _, flat_normal) = plane_fit(&placed(0.0));
    assert!(flat_normal.x.abs() > 0.999, "no elevation: the scan plane");
    let (mirrored, _, _) = plane_fit(&placed(-1.0));
    assert!((mirrored - rms).abs() < 1e-6, "{mirrored} vs {rms}");
}

/// What data/sick/SOURCES.md (and the original's notes in the repository it came from) state
/// of one recording, independently of bedscan: the reference its decode is checked against.
struct Stated {
    file: &'static str,
    device: &'static str,
    /// The family bedscan files it under (its `device` option).
    family: &'static str,
    /// Frames (JSON entries), distinct scan telegrams.
    frames: usize,
    scans: usize,
    version: u16,
    serial: u32,
    telegram_counters: (u16, u16),
    scan_counters: (u16, u16),
    /// Scan frequency (1/100 Hz) and measurement frequency (100 Hz units), as on the wire.
    scan_frequency: u32,
    measurement_frequency: u32,
    /// DIST1: start angle and step (1/10000 deg), beams.
    start: i32,
    step: u16,
    beams: usize,
    /// Zero ranges over the whole recording, and the largest range (mm); the smallest
    /// non-zero range where the source states it.
    zeros: usize,
    dist_max: u16,
    dist_min: Option<u16>,
    /// RSSI1: width in bits and value range, if sent.
    rssi: Option<(u8, u16, u16)>,
    /// Layer-angle values in the order they repeat (1/100 deg); `[0]` for one plane.
    layers: Vec<i16>,
}

/// The stated figures, one row a recording, the columns [`Stated`]'s fields in order: file,
/// device, family, frames, scans, version, serial, telegram and scan counters (first..last),
/// scan and measurement frequency, DIST1 start, step and beams, zeros, largest and smallest
/// range (`-`: not stated), RSSI1 as bits:min..max (`-`: not sent), layer angles.
const STATED: &str = "\
20210302_lms111.pcapng.json | LMS111 | LMS1xx | 277 | 172 | 1 | 18090362 | 63336..63507 | 4..175 | 5000 | 360 | -450000 | 5000 | 541 | 0 | 1841 | 62 | - | 0
20210301_lms511.pcapng.json | LMS511 | LMS5xx | 277 | 136 | 0 | 18110550 | 10203..10338 | 10335..10470 | 2500 | 540 | -50000 | 1667 | 1141 | 34 | 2921 | - | 8:0..254 | 0
20210125-tim781s-scandata.pcapng.json | TiM781S | TiM | 277 | 140 | 1 | 18480390 | 39216..39355 | 39236..39375 | 1500 | 162 | -450000 | 3333 | 811 | 0 | 2983 | 277 | 16:7501..34807 | 0
20210722_143600_ros2_mrs1104_sick_scan_xd.pcapng.json | MRS1104 | MRS1000 | 172 | 96 | 1 | 17100001 | 21835..21930 | 21835..21930 | 5000 | 180 | -475000 | 2500 | 1101 | 1722 | 6148 | 95 | - | 250,-500,0,-250";

/// [`STATED`], read.
fn stated() -> Vec<Stated> {
    fn num<T: std::str::FromStr>(cell: &str) -> T
    where
        T::Err: std::fmt::Debug,
    {
        cell.parse()
            .unwrap_or_else(|e| panic!("STATED: `{cell}`: {e:?}"))
    }
    fn range(cell: &str) -> (u16, u16) {
        let (first, last) = cell.split_once("..").expect("first..last");
        (num(first), num(last))
    }
    STATED
        .lines()
        .map(|line| {
            let c: Vec<&'static str> = line.split('|').map(str::trim).collect();
            assert_eq!(c.len(), 19, "STATED row: {line}");
            Stated {
                file: c[0],
                device: c[1],
                family: c[2],
                frames: num(c[3]),
                scans: num(c[4]),
                version: num(c[5]),
                serial: num(c[6]),
                telegram_counters: range(c[7]),
                scan_counters: range(c[8]),
                scan_frequency: num(c[9]),
                measurement_frequency: num(c[10]),
                start: num(c[11]),
                step: num(c[12]),
                beams: num(c[13]),
                zeros: num(c[14]),
                dist_max: num(c[15]),
                dist_min: (c[16] != "-").then(|| num(c[16])),
                rssi: (c[17] != "-").then(|| {
                    let (bits, bounds) = c[17].split_once(':').expect("bits:min..max");
                    let (lo, hi) = range(bounds);
                    (num(bits), lo, hi)
                }),
                layers: c[18].split(',').map(num::<i16>).collect(),
            }
        })
        .collect()
}

/// Every bundled recording, decoded with no option (as an unseen capture would be): first
/// the hand reading is held to what the recording's source states (counts, counters,
/// frequencies, DIST1 geometry, range and RSSI bounds, layer order), then the decode to the
/// hand reading beam by beam (every point's position, range, beam angle and remission; the
/// first and last beam of every telegram), and its summary to the same stated values.
/// Prints one line per device: the figures of docs/sick-data.md "Per-device figures".
#[test]
fn every_recording_matches_its_source_beam_by_beam() {
    println!("device | frames | scans | beams/scan | first..last beam deg | step deg | layers | scan Hz | shot kHz | channels | points | no echo");
    let all = stated();
    assert_eq!(all.len(), 4, "STATED rows");
    for st in &all {
        let name = st.file;
        let raws = independent_reading(name);
        // The hand reading against the source's statements.
        assert_eq!(frames(name).len(), st.frames, "{name}: frames");
        assert_eq!(raws.len(), st.scans, "{name}: distinct scan telegrams");
        for (k, r) in raws.iter().enumerate() {
            assert_eq!(
                (r.version, r.serial, r.encoders),
                (st.version, st.serial, 0)
            );
            assert_eq!(r.telegram_counter, st.telegram_counters.0 + k as u16);
            assert_eq!(r.scan_counter, st.scan_counters.0 + k as u16);
            assert_eq!(
                (r.scan_frequency, r.measurement_frequency),
                (st.scan_frequency, st.measurement_frequency),
                "{name}"
            );
            assert_eq!(
                r.layer,
                st.layers[k % st.layers.len()],
                "{name} telegram {k}"
            );
            let d = &r.channels_16[0];
            assert_eq!(
                (d.start, d.step, d.data.len()),
                (st.start, st.step, st.beams)
            );
            match (st.rssi, r.channel("RSSI1")) {
                (Some((bits, lo, hi)), Some((c, width))) => {
                    assert_eq!(width, bits, "{name}: RSSI1 width");
                    assert_eq!((c.start, c.step, c.data.len()), (d.start, d.step, st.beams));
                    assert!(c.data.iter().all(|v| (lo..=hi).contains(v)));
                }
                (None, None) => {}
                (want, got) => panic!("{name}: RSSI1 {want:?} stated, {:?} read", got.is_some()),
            }
        }
        let last = raws.last().unwrap();
        assert_eq!(last.telegram_counter, st.telegram_counters.1);
        assert_eq!(last.scan_counter, st.scan_counters.1);
        let all = || raws.iter().flat_map(|r| r.dist.iter().copied());
        assert_eq!(all().filter(|&v| v == 0).count(), st.zeros, "{name}");
        assert_eq!(all().max(), Some(st.dist_max), "{name}");
        if let Some(lo) = st.dist_min {
            assert_eq!(all().filter(|&v| v > 0).min(), Some(lo), "{name}");
        }
        if let Some((_, lo, hi)) = st.rssi {
            let rssi = || {
                raws.iter()
                    .flat_map(|r| r.channel("RSSI1").unwrap().0.data.iter().copied())
            };
            assert_eq!((rssi().min(), rssi().max()), (Some(lo), Some(hi)), "{name}");
        }

        // The decode, with no option, against the hand reading.
        let out = decode(name, json!({}));
        let multi = st.layers.len() > 1;
        check_points(name, &out, &raws, multi);
        let c = out.cloud.as_ref().unwrap();
        let (si, bi) = (
            c.scan_index.as_ref().unwrap(),
            c.beam_index.as_ref().unwrap(),
        );
        // Every telegram's first and last beam, where they made a point.
        let (first_deg, last_deg) = (
            st.start as f64 / 1e4,
            (st.start as f64 + (st.beams - 1) as f64 * st.step as f64) / 1e4,
        );
        let mut ends = 0;
        for j in 0..c.len() {
            let i = bi[j] as usize;
            if i == 0 || i == st.beams - 1 {
                let want = if i == 0 { first_deg } else { last_deg };
                let got = (c.z[j] as f64).atan2(c.y[j] as f64).to_degrees();
                let got = if got < want - 180.0 { got + 360.0 } else { got };
                assert!(
                    (got - want).abs() < 1e-3,
                    "{name}: beam {i}: {got} vs {want}"
                );
                let r = raws[si[j] as usize].dist[i] as f64 / 1e3;
                let norm = (c.x[j] as f64).hypot(c.y[j] as f64).hypot(c.z[j] as f64);
                assert!(
                    (norm - r).abs() < 2e-6,
                    "{name}: beam {i}: |p| {norm} vs {r}"
                );
                ends += 1;
            }
        }
        let s = &out.summary;
        assert_eq!(s["scans"], st.scans, "{name}");
        assert_eq!(s["beams_per_scan"], json!([st.beams as f64]), "{name}");
        for (field, want) in [
            ("start_angle_deg", first_deg),
            ("angle_step_deg", st.step as f64 / 1e4),
        ] {
            let got = s[field].as_array().unwrap();
            assert!(
                got.len() == 1 && (got[0].as_f64().unwrap() - want).abs() < 1e-9,
                "{name}: {field} {got:?} vs {want}"
            );
        }
        assert_eq!(
            s["scan_frequency_hz"],
            json!([st.scan_frequency as f64 / 100.0]),
            "{name}"
        );
        let headline = s["headline"].as_str().unwrap();
        let geometry = format!(
            "{} scans x {} beams from {first_deg} deg by {} deg, {} Hz",
            st.scans,
            st.beams,
            st.step as f64 / 1e4,
            st.scan_frequency as f64 / 100.0
        );
        assert!(headline.contains(&geometry), "{name}: {headline}");
        assert_eq!(s["device"]["serial_number"], st.serial, "{name}");
        assert_eq!(s["multi_layer"], multi, "{name}");
        assert_eq!(s["drops"]["no_echo"], st.zeros, "{name}");
        assert_eq!(s["beams"], (st.scans * st.beams) as u64, "{name}");
        if multi {
            assert_eq!(s["layers"].as_array().unwrap().len(), st.layers.len());
        } else {
            assert!(c.layer.is_none(), "{name}: one plane, no layer column");
        }
        // The same capture with its family given as the option decodes to the same cloud.
        let named = decode(name, json!({ "device": st.family.to_lowercase() }));
        assert_eq!(named.summary["device"]["family"], st.family);
        let n = named.cloud.as_ref().unwrap();
        assert!(n.x == c.x && n.y == c.y && n.z == c.z && n.intensity == c.intensity);
        let channels: Vec<String> = raws[0]
            .channels_16
            .iter()
            .map(|c| format!("{} 16-bit", c.name))
            .chain(
                raws[0]
                    .channels_8
                    .iter()
                    .map(|c| format!("{} 8-bit", c.name)),
            )
            .collect();
        println!(
            "{} | {} | {} | {} | {first_deg}..{last_deg} | {} | {} | {} | {} | {} | {} | {} (first/last-beam points checked: {ends})",
            st.device,
            st.frames,
            st.scans,
            st.beams,
            st.step as f64 / 1e4,
            st.layers.len(),
            st.scan_frequency as f64 / 100.0,
            st.measurement_frequency as f64 / 10.0,
            channels.join(", "),
            c.len(),
            st.zeros,
        );
    }
}

/// sick_scan_xd's raw `test.pcapng` (TiM781, Ethernet/IPv4/TCP, data/sick/SOURCES.md):
/// the pcapng path, TCP reassembly included, against the test's own reading of the packets,
/// beam by beam; the TiM's 2 mm blinded-beam codes dropped and counted.
#[test]
fn raw_pcapng_decodes_beam_by_beam() {
    let name = "sick_scan_xd_test.pcapng";
    let raws = independent_reading(name);
    assert_eq!(raws.len(), 16, "SOURCES.md: 16 scans");
    for r in &raws {
        let d = &r.channels_16[0];
        assert_eq!((d.start, d.step, d.data.len()), (-450000, 3333, 811));
        assert_eq!((r.serial, r.scan_frequency), (18480390, 1500));
        assert!(r.channel("RSSI1").is_some_and(|(_, bits)| bits == 16));
    }
    let below: usize = raws
        .iter()
        .map(|r| r.dist.iter().filter(|&&v| v > 0 && v < 50).count())
        .sum();
    assert_eq!(below, 178);
    let out = decode(name, json!({}));
    check_points(name, &out, &raws, false);
    let s = &out.summary;
    assert_eq!(s["container"], "pcapng");
    assert_eq!(s["points"], 12798);
    assert_eq!(s["drops"]["below_min_range"], below);
    assert_eq!(s["drops"]["no_echo"], 0);
}

/// sick_scan_xd's RMS1xxx radar start-up (CoLa-A, `sRA DItype F RMS2731C-636111`, then
/// `LMDradardata`): refused, naming the device.
#[test]
fn an_rms_radar_recording_is_refused_by_name() {
    let name = "20221018_rms_1xxx_ascii_rms2_objects.pcapng.json";
    let stage = DecodeSick::new(
        serde_json::from_value(json!({ "file": recording(name) })).unwrap(),
        &BuildContext::default(),
    )
    .unwrap();
    let e = stage
        .run(&Input::default(), &RunContext::default())
        .map(|_| ())
        .expect_err("an RMS recording must not decode")
        .to_string();
    assert!(
        e.contains("\"RMS2731C-636111\"") && e.contains("RMS radar is not supported"),
        "{e}"
    );
}
