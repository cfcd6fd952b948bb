//! The real recordings bundled in `data/sick/`, checked against what its SOURCES.md says of
//! them, and the round trip encode(decode(x)) == x on every scan telegram.

use std::path::PathBuf;

use bedscan_sick::*;

/// The repository's `data/sick/` (Apache-2.0 recordings with their SOURCES.md).
fn data_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/sick")
}

fn load(name: &str) -> (Capture, Vec<u8>) {
    let path = data_dir().join(name);
    let capture = read_capture(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let stream = pcapng_json_stream(&std::fs::read(&path).unwrap()).unwrap();
    (capture, stream)
}

fn assert_round_trip(capture: &Capture, stream: &[u8]) {
    for rec in &capture.scans {
        assert_eq!(rec.dialect, Dialect::ColaB);
        let bytes = encode_scan(&rec.scan, Dialect::ColaB).unwrap();
        let off = rec.byte_offset as usize;
        assert_eq!(
            &stream[off..off + bytes.len()],
            &bytes[..],
            "telegram {}",
            rec.telegram_index
        );
        // The frame ends exactly there: the next frame (or the end) follows.
        assert!(off + bytes.len() == stream.len() || stream[off + bytes.len()] == 0x02);
        // And the other dialect carries the same values.
        let a = encode_scan(&rec.scan, Dialect::ColaA).unwrap();
        let (d, t) = decode_frame(&a).unwrap();
        assert_eq!(d, Dialect::ColaA);
        assert_eq!(t, Telegram::Scan(rec.scan.clone()));
    }
}

#[test]
fn lms111_recording_matches_sources_md() {
    let (cap, stream) = load("20210302_lms111.pcapng.json");
    let s = &cap.stats;
    assert_eq!(s.frames, 277, "every entry is one frame");
    assert_eq!(s.dropped, 0);
    assert_eq!(s.scan_telegrams, 175);
    assert_eq!(s.duplicates, 3);
    assert_eq!(s.scans, 172);
    assert_eq!(s.telegrams_by_name["sSN LMDscandata"], 175);
    assert_eq!(s.telegrams_by_name["sSN LIDoutputstate"], 1);
    assert_eq!(s.telegrams_by_name["sEA LFErec"], 1);
    assert_eq!(
        (
            s.scan_counter_gaps,
            s.telegram_counter_gaps,
            s.counter_backsteps
        ),
        (0, 0, 0)
    );
    let first = &cap.scans[0];
    let last = cap.scans.last().unwrap();
    assert_eq!(
        (first.scan.telegram_counter, last.scan.telegram_counter),
        (63336, 63507)
    );
    assert_eq!((first.scan.scan_counter, last.scan.scan_counter), (4, 175));
    assert_eq!(first.scan.serial_number, 18090362);
    for (k, rec) in cap.scans.iter().enumerate() {
        let sc = &rec.scan;
        assert_eq!(sc.version, 1);
        assert!(sc.encoders.is_empty());
        assert_eq!(sc.channels_16bit.len(), 1);
        assert!(sc.channels_8bit.is_empty());
        let d = &sc.channels_16bit[0];
        assert_eq!(
            (d.name.as_str(), d.scale_factor, d.scale_offset),
            ("DIST1", 1.0, 0.0)
        );
        assert_eq!(
            (d.start_angle, d.angle_step, d.data.len()),
            (-450000, 5000, 541)
        );
        assert!(d.data.iter().all(|&v| (62..=1841).contains(&v)));
        assert!(
            sc.position.is_none()
                && sc.name.is_none()
                && sc.comment.is_none()
                && sc.event.is_none()
        );
        assert_eq!(sc.time.unwrap().year, 1970);
        assert_eq!(sc.device_status, if k < 7 { [1, 0] } else { [0, 0] });
        assert!(rec.host_time_s.is_some());
    }
    let min = cap
        .scans
        .iter()
        .flat_map(|r| r.scan.channels_16bit[0].data.iter())
        .min()
        .unwrap();
    let max = cap
        .scans
        .iter()
        .flat_map(|r| r.scan.channels_16bit[0].data.iter())
        .max()
        .unwrap();
    assert_eq!((*min, *max), (62, 1841));
    // Measured period: median tick step 20 112 µs; t_tx - t_scan ≈ 3.1 ms.
    let mut steps: Vec<i64> = cap
        .scans
        .windows(2)
        .map(|w| w[1].time_us - w[0].time_us)
        .collect();
    steps.sort();
    assert!(
        (steps[steps.len() / 2] - 20112).abs() <= 2,
        "median {}",
        steps[steps.len() / 2]
    );
    let lag = last.transmission_time_us - last.time_us;
    assert!((3000..3300).contains(&lag), "{lag}");
    assert_round_trip(&cap, &stream);
}

#[test]
fn lms511_recording_matches_sources_md() {
    let (cap, stream) = load("20210301_lms511.pcapng.json");
    let s = &cap.stats;
    assert_eq!(s.frames, 277);
    assert_eq!(
        (s.scan_telegrams, s.scans, s.duplicates, s.dropped),
        (136, 136, 0, 0)
    );
    assert_eq!(s.telegrams_by_name["sSN LIDoutputstate"], 4);
    assert_eq!(s.telegrams_by_name["sSN LFErec"], 3);
    assert_eq!(s.telegrams_by_name["sFA"], 18);
    assert_eq!((s.scan_counter_gaps, s.telegram_counter_gaps), (0, 0));
    let (first, last) = (&cap.scans[0].scan, &cap.scans.last().unwrap().scan);
    assert_eq!(
        (first.telegram_counter, last.telegram_counter),
        (10203, 10338)
    );
    assert_eq!((first.scan_counter, last.scan_counter), (10335, 10470));
    let mut zeros = 0;
    for rec in &cap.scans {
        let sc = &rec.scan;
        assert_eq!(sc.version, 0);
        assert_eq!(sc.serial_number, 18110550);
        let dist = sc.channel("DIST1").unwrap();
        let rssi = &sc.channels_8bit[0];
        assert_eq!(rssi.name, "RSSI1", "RSSI1 is an 8-bit channel");
        assert_eq!(
            (dist.start_angle, dist.angle_step, dist.data.len()),
            (-50000, 1667, 1141)
        );
        assert!(dist.same_geometry(rssi));
        assert!(rssi.data.iter().all(|&v| v <= 254));
        for (d, r) in dist.data.iter().zip(&rssi.data) {
            assert_eq!(*d == 0, *r == 0, "RSSI is 0 exactly where DIST1 is 0");
            zeros += (*d == 0) as usize;
        }
        assert!(dist.data.iter().all(|&v| v <= 2921));
    }
    assert_eq!(zeros, 34);
    assert_eq!(
        cap.scans
            .iter()
            .flat_map(|r| r.scan.channels_16bit[0].data.iter())
            .max(),
        Some(&2921)
    );
    assert_round_trip(&cap, &stream);
}

#[test]
fn tim781s_and_mrs1104_recordings_round_trip() {
    // SOURCES.md 3 and 4: every scan telegram re-encodes to its bytes in the recording
    // (16-bit RSSI1 of the TiM, the MRS1104's layer-angle field), in both dialects.
    for (name, scans, frames) in [
        ("20210125-tim781s-scandata.pcapng.json", 140, 277),
        (
            "20210722_143600_ros2_mrs1104_sick_scan_xd.pcapng.json",
            96,
            172,
        ),
    ] {
        let (cap, stream) = load(name);
        assert_eq!(
            (cap.stats.scans, cap.stats.frames, cap.stats.dropped),
            (scans, frames, 0),
            "{name}"
        );
        assert_round_trip(&cap, &stream);
    }
}
