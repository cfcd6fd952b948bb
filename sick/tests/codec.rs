//! Encoding rules, bad input reporting, unwrapping, and property tests (never a panic).

use bedscan_sick::*;
use proptest::prelude::*;

/// The real LMS5xx CoLa-A header of spec §5.2 with a name block (§5.5) and a time block.
fn lms5xx_like() -> ScanData {
    let mut s = ScanData::lms1xx_template();
    s.command_type = "sRA".into();
    s.version = 0;
    s.digital_outputs = [0x3F, 0];
    s.scan_frequency = 0x1388;
    s.measurement_frequency = 0x21C;
    s.encoders = vec![Encoder {
        position: 0,
        speed: 0,
    }];
    s.channels_16bit = vec![Channel::new("DIST1", -50000, 3333, vec![0, 0x1234, 7])];
    s.channels_8bit = vec![Channel::new("RSSI1", -50000, 3333, vec![0, 254, 9])];
    s.name = Some("SN 18220118".into());
    s.time = Some(TimeBlock {
        year: 1970,
        month: 1,
        day: 3,
        hour: 0x11,
        minute: 0x11,
        second: 0x24,
        microsecond: 28000,
    });
    s
}

fn text(frame: &[u8]) -> String {
    assert_eq!((frame[0], *frame.last().unwrap()), (2, 3));
    String::from_utf8(frame[1..frame.len() - 1].to_vec()).unwrap()
}

#[test]
fn cola_a_is_what_the_device_writes() {
    let t = text(&encode_scan(&lms5xx_like(), Dialect::ColaA).unwrap());
    assert!(t.starts_with("sRA LMDscandata 0 1 114097A 0 0 0 0 0 0 0 0 3F 0 0 1388 21C 1 0 0 1 DIST1 3F800000 00000000 FFFF3CB0 D05 3 0 1234 7 1 RSSI1"), "{t}");
    assert!(
        t.ends_with(" 0 1 B SN 18220118 0 1 7B2 1 3 11 11 24 6D60 0"),
        "{t}"
    );
}

#[test]
fn both_dialects_decode_to_the_same_scan() {
    let s = lms5xx_like();
    for d in [Dialect::ColaA, Dialect::ColaB] {
        let f = encode_scan(&s, d).unwrap();
        assert_eq!(decode_frame(&f).unwrap(), (d, Telegram::Scan(s.clone())));
    }
}

#[test]
fn cola_a_reader_accepts_host_forms() {
    // Leading zeros and +/- decimals (spec §2) read as the same values.
    let canon = text(&encode_scan(&lms5xx_like(), Dialect::ColaA).unwrap());
    let host = canon
        .replacen("FFFF3CB0", "-50000", 1)
        .replacen(" D05 ", " +3333 ", 1)
        .replacen(" 1234 ", " 01234 ", 1);
    assert_ne!(host, canon);
    let frame = frame_payload(host.as_bytes(), Dialect::ColaA);
    assert_eq!(
        decode_frame(&frame).unwrap().1,
        Telegram::Scan(lms5xx_like())
    );
}

#[test]
fn encoder_refuses_what_the_wire_cannot_carry() {
    let mut s = lms5xx_like();
    s.channels_8bit[0].data[0] = 256;
    assert_eq!(
        encode_scan(&s, Dialect::ColaB).unwrap_err().field,
        "RSSI1 data"
    );
    let mut s = lms5xx_like();
    s.channels_16bit[0].name = "DIST".into();
    assert!(encode_scan(&s, Dialect::ColaA).is_err());
}

fn stream(n: usize, dialect: Dialect) -> (Vec<u8>, Vec<usize>) {
    let mut out = Vec::new();
    let mut starts = Vec::new();
    for k in 0..n {
        let mut s = lms5xx_like();
        s.scan_counter = k as u16;
        s.telegram_counter = k as u16;
        s.time_since_startup_us = 1000 + 20000 * k as u32;
        starts.push(out.len());
        encode_scan_into(&s, dialect, &mut out).unwrap();
    }
    (out, starts)
}

fn fail(bytes: &[u8]) -> DecodeError {
    match decode_stream(bytes) {
        Err(CaptureError::Telegram(e)) => *e,
        other => panic!("expected a telegram error, got {other:?}"),
    }
}

#[test]
fn bad_checksum_is_located_and_skippable() {
    let (mut b, starts) = stream(5, Dialect::ColaB);
    let last_of_2 = starts[3] - 1;
    b[last_of_2] ^= 0xFF;
    let e = fail(&b);
    assert_eq!((e.telegram_index, e.byte_offset), (2, last_of_2 as u64));
    assert!(matches!(e.kind, ErrorKind::Checksum { .. }), "{e}");
    assert!(
        e.to_string().starts_with(&format!(
            "telegram 2 at byte offset {last_of_2}: checksum mismatch"
        )),
        "{e}"
    );
    let opts = DecodeOptions {
        on_error: OnError::Skip,
        max_drop_fraction: 0.25,
    };
    let cap = decode_stream_with(&b, &opts).unwrap();
    assert_eq!(
        (
            cap.stats.scans,
            cap.stats.dropped,
            cap.stats.scan_counter_gaps,
            cap.stats.scans_missing
        ),
        (4, 1, 1, 1)
    );
    assert_eq!(cap.errors.len(), 1);
    let strict = DecodeOptions {
        on_error: OnError::Skip,
        max_drop_fraction: 0.1,
    };
    assert!(matches!(
        decode_stream_with(&b, &strict),
        Err(CaptureError::TooManyDropped {
            dropped: 1,
            total: 5,
            ..
        })
    ));
}

#[test]
fn garbage_truncation_and_bad_tokens_are_located() {
    // Garbage between frames.
    let (b, starts) = stream(3, Dialect::ColaA);
    let mut g = b[..starts[1]].to_vec();
    g.extend_from_slice(b"xyz");
    g.extend_from_slice(&b[starts[1]..]);
    let e = fail(&g);
    assert_eq!(
        (e.telegram_index, e.byte_offset, e.kind.clone()),
        (1, starts[1] as u64, ErrorKind::Garbage { length: 3 })
    );
    let cap = decode_stream_with(
        &g,
        &DecodeOptions {
            on_error: OnError::Skip,
            max_drop_fraction: 0.5,
        },
    )
    .unwrap();
    assert_eq!(cap.stats.scans, 3, "garbage loses no frame");

    // A truncated last frame.
    let (b, starts) = stream(3, Dialect::ColaB);
    let e = fail(&b[..b.len() - 10]);
    assert_eq!(e.telegram_index, 2);
    assert!(matches!(e.kind, ErrorKind::Truncated { .. }), "{e}");
    let _ = starts;

    // A CoLa-A token that is not hex: index 1, offset of the token.
    let (b, starts) = stream(2, Dialect::ColaA);
    let t = String::from_utf8(b.clone()).unwrap();
    let at = t[starts[1]..].find(" 1234 ").unwrap() + starts[1] + 1;
    let mut bad = b.clone();
    bad[at + 1] = b'G';
    let e = fail(&bad);
    assert_eq!((e.telegram_index, e.byte_offset), (1, at as u64), "{e}");
    assert!(
        matches!(&e.kind, ErrorKind::BadToken { field, .. } if field == "channel data"),
        "{e}"
    );

    // A field count that does not add up: one value more than the count says.
    let s = lms5xx_like();
    let t = text(&encode_scan(&s, Dialect::ColaA).unwrap()).replacen(
        " 3 0 1234 7 ",
        " 3 0 1234 7 8 ",
        1,
    );
    let e = fail(&frame_payload(t.as_bytes(), Dialect::ColaA));
    assert_eq!(e.telegram_index, 0);
    assert!(
        matches!(
            &e.kind,
            ErrorKind::BadToken { .. }
                | ErrorKind::BadValue { .. }
                | ErrorKind::TrailingBytes { .. }
        ),
        "{e}"
    );
    // CoLa-B: an extra byte before the checksum.
    let mut f = encode_scan(&s, Dialect::ColaB).unwrap();
    let x = f.pop().unwrap();
    f.push(0);
    f.push(x);
    let len = u32::from_be_bytes(f[4..8].try_into().unwrap()) + 1;
    f[4..8].copy_from_slice(&len.to_be_bytes());
    let e = fail(&f);
    assert_eq!(
        (e.byte_offset, e.kind.clone()),
        (f.len() as u64 - 2, ErrorKind::TrailingBytes { count: 1 })
    );
}

#[test]
fn stamps_and_counters_unwrap_and_duplicates_drop() {
    let mut out = Vec::new();
    let mut s = lms5xx_like();
    let stamps = [u32::MAX - 15000, u32::MAX - 5000, 4_999, 14_999];
    let counters = [65534u16, 65535, 0, 2];
    for (t, c) in stamps.iter().zip(counters) {
        s.time_since_startup_us = *t;
        s.scan_counter = c;
        s.telegram_counter = c;
        encode_scan_into(&s, Dialect::ColaB, &mut out).unwrap();
        if c == 0 {
            encode_scan_into(&s, Dialect::ColaB, &mut out).unwrap(); // retransmission
        }
    }
    let cap = decode_stream(&out).unwrap();
    let t: Vec<i64> = cap.scans.iter().map(|r| r.time_us).collect();
    let base = (u32::MAX - 15000) as i64;
    assert_eq!(t, vec![base, base + 10000, base + 20000, base + 30000]);
    let c: Vec<i64> = cap.scans.iter().map(|r| r.scan_counter).collect();
    assert_eq!(c, vec![65534, 65535, 65536, 65538]);
    assert_eq!(
        (
            cap.stats.duplicates,
            cap.stats.time_wraps,
            cap.stats.scan_counter_gaps,
            cap.stats.scans_missing
        ),
        (1, 1, 1, 1)
    );
    assert_eq!(
        cap.scans[3].telegram_index, 4,
        "the duplicate is a telegram too"
    );
}

fn arb_channel(wide: bool) -> impl Strategy<Value = Channel> {
    let max = if wide { u16::MAX } else { 255 };
    (
        "(DIST|RSSI)[1-5]",
        any::<i32>(),
        any::<u16>(),
        proptest::collection::vec(0..=max, 0..40),
        -1e6f32..1e6,
        -100f32..100.0,
    )
        .prop_map(
            |(name, start_angle, angle_step, data, scale_factor, scale_offset)| Channel {
                name,
                scale_factor,
                scale_offset,
                start_angle,
                angle_step,
                data,
            },
        )
}

prop_compose! {
    fn arb_scan()(
        head in (any::<u16>(), any::<u16>(), any::<u32>(), any::<[u8; 2]>(), any::<u16>(), any::<u16>(), any::<u32>(), any::<u32>()),
        io in (any::<[u8; 2]>(), any::<[u8; 2]>(), any::<u16>(), any::<u32>(), any::<u32>()),
        encoders in proptest::collection::vec((any::<u32>(), any::<u16>()), 0..3),
        c16 in proptest::collection::vec(arb_channel(true), 0..3),
        c8 in proptest::collection::vec(arb_channel(false), 0..2),
        name in proptest::option::of("[ -~]{0,16}"),
        comment in proptest::option::of("[ -~]{0,20}"),
        time in proptest::option::of((any::<u16>(), any::<[u8; 5]>(), 0u32..1_000_000)),
        event in proptest::option::of(("[A-Z]{4}", any::<u32>(), any::<u32>(), any::<i32>())),
        position in proptest::option::of((proptest::array::uniform6(-1e3f32..1e3), any::<u8>())),
    ) -> ScanData {
        ScanData {
            command_type: "sSN".into(),
            version: head.0, device_number: head.1, serial_number: head.2, device_status: head.3,
            telegram_counter: head.4, scan_counter: head.5, time_since_startup_us: head.6, time_of_transmission_us: head.7,
            digital_inputs: io.0, digital_outputs: io.1, reserved_a: io.2, scan_frequency: io.3, measurement_frequency: io.4,
            encoders: encoders.into_iter().map(|(position, speed)| Encoder { position, speed }).collect(),
            channels_16bit: c16, channels_8bit: c8,
            position: position.map(|(p, rotation_type)| PositionBlock { x: p[0], y: p[1], z: p[2], x_rotation: p[3], y_rotation: p[4], z_rotation: p[5], rotation_type }),
            name, comment,
            time: time.map(|(year, b, microsecond)| TimeBlock { year, month: b[0], day: b[1], hour: b[2], minute: b[3], second: b[4], microsecond }),
            event: event.map(|(event_type, encoder_position, event_time_us, angular_position)| EventBlock { event_type, encoder_position, event_time_us, angular_position }),
        }
    }
}

proptest! {
    // Fixed seed: the suite is deterministic; failures persist in proptest-regressions/.
    #![proptest_config(ProptestConfig { cases: 256, rng_seed: proptest::test_runner::RngSeed::Fixed(0x5EED_0003), ..ProptestConfig::default() })]

    #[test]
    fn any_scan_round_trips_in_both_dialects(s in arb_scan()) {
        let a = encode_scan(&s, Dialect::ColaA).unwrap();
        let b = encode_scan(&s, Dialect::ColaB).unwrap();
        prop_assert_eq!(decode_frame(&a).unwrap().1, Telegram::Scan(s.clone()));
        prop_assert_eq!(decode_frame(&b).unwrap().1, Telegram::Scan(s.clone()));
        // Stable: encoding what was decoded gives the same bytes.
        if let (_, Telegram::Scan(back)) = decode_frame(&a).unwrap() {
            prop_assert_eq!(encode_scan(&back, Dialect::ColaA).unwrap(), a);
        }
    }

    #[test]
    fn mutated_streams_never_panic_and_lose_only_what_is_hit(
        dialect in prop_oneof![Just(Dialect::ColaA), Just(Dialect::ColaB)],
        edits in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>(), 0u8..3), 1..6),
    ) {
        let (mut b, _) = stream(6, dialect);
        let n_edits = edits.len();
        for (at, byte, op) in edits {
            let i = at.index(b.len());
            match op {
                0 => b[i] = byte,
                1 => { b.insert(i, byte); }
                _ => { b.remove(i); }
            }
        }
        let _ = decode_stream(&b);
        let opts = DecodeOptions { on_error: OnError::Skip, max_drop_fraction: 1.0 };
        let cap = decode_stream_with(&b, &opts).unwrap();
        // Resynchronisation: an edit spoils the frame it hits and, when a shortened CoLa-B
        // frame passes its XOR by chance (1 in 256) and swallows the next frame's first byte,
        // that neighbour too; never more.
        prop_assert!(cap.stats.scans as usize + 2 * n_edits >= 6, "{} scans after {} edits", cap.stats.scans, n_edits);
        let _ = decode_bytes(&b, &opts);
    }

    #[test]
    fn random_bytes_never_panic(b in proptest::collection::vec(prop_oneof![Just(2u8), Just(3u8), Just(b' '), Just(b's'), any::<u8>()], 0..400)) {
        let opts = DecodeOptions { on_error: OnError::Skip, max_drop_fraction: 1.0 };
        let cap = decode_stream_with(&b, &opts).unwrap();
        prop_assert_eq!(cap.stats.bytes, b.len() as u64);
        let _ = decode_frame(&b);
    }
}
