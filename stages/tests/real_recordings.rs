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

/// One scan telegram read by hand: the fields the cloud depends on.
#[derive(Debug)]
struct Raw {
    layer: i16,
    time_us: u32,
    measurement_frequency: u32,
    start: i32,
    step: u16,
    dist: Vec<u16>,
}

fn be16(b: &[u8], o: usize) -> u16 {
    u16::from_be_bytes([b[o], b[o + 1]])
}
fn be32(b: &[u8], o: usize) -> u32 {
    u32::from_be_bytes(b[o..o + 4].try_into().unwrap())
}

/// The scan telegrams of a `.pcapng.json`, read with the frame offsets of the spec (valid
/// for telegrams without encoder, the case of every bundled recording: asserted), without
/// duplicates.
fn independent_reading(name: &str) -> Vec<Raw> {
    let json: Value = serde_json::from_slice(&std::fs::read(recording(name)).unwrap()).unwrap();
    let mut seen = std::collections::HashSet::new();
    let mut out = vec![];
    for entry in json.as_array().unwrap() {
        let hex = entry["_source"]["layers"]["tcp"]["tcp.payload"]
            .as_str()
            .unwrap();
        let b: Vec<u8> = hex
            .split(':')
            .map(|h| u8::from_str_radix(h, 16).unwrap())
            .collect();
        if b.get(8..24).is_none_or(|c| c != b"sSN LMDscandata ") || !seen.insert(b.clone()) {
            continue;
        }
        assert_eq!(be16(&b, 60), 0, "no encoder in the bundled recordings");
        assert_eq!(&b[64..69], b"DIST1", "DIST1 is the first 16-bit channel");
        let n = be16(&b, 83) as usize;
        out.push(Raw {
            layer: be16(&b, 50) as i16,
            time_us: be32(&b, 38),
            measurement_frequency: be32(&b, 56),
            start: be32(&b, 77) as i32,
            step: be16(&b, 81),
            dist: (0..n).map(|i| be16(&b, 85 + 2 * i)).collect(),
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
        let theta = ((raw.start as f64 + i as f64 * raw.step as f64) / 1e4).to_radians();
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
    }
}

#[test]
fn lms111_lms511_and_tim781s_decode_point_for_point() {
    for (name, family, scans, beams, hz) in [
        ("20210302_lms111.pcapng.json", "LMS1xx", 172, 541, 50.0),
        ("20210301_lms511.pcapng.json", "LMS5xx", 136, 1141, 25.0),
        (
            "20210125-tim781s-scandata.pcapng.json",
            "TiM",
            140,
            811,
            15.0,
        ),
    ] {
        let raws = independent_reading(name);
        assert_eq!(raws.len(), scans, "{name}");
        let out = decode(name, json!({ "device": family.to_lowercase() }));
        let s = &out.summary;
        assert_eq!(s["scans"], scans);
        assert_eq!(s["beams_per_scan"], json!([beams as f64]), "{name}");
        assert_eq!(s["scan_frequency_hz"], json!([hz]), "{name}");
        assert_eq!(s["multi_layer"], false);
        assert_eq!(s["echoes"], 1);
        assert_eq!(s["encoder"], false);
        assert_eq!(s["device"]["family"], family);
        assert_eq!(s["beams"], (scans * beams) as u64);
        let zeros: usize = raws
            .iter()
            .map(|r| r.dist.iter().filter(|&&d| d == 0).count())
            .sum();
        assert_eq!(s["drops"]["no_echo"], zeros as u64, "{name}");
        check_points(name, &out, &raws, false);
        let c = out.cloud.as_ref().unwrap();
        assert!(
            c.layer.is_none() && c.echo.is_none(),
            "{name}: one plane, one echo"
        );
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
