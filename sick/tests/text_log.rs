//! CoLa-A text logs (what a terminal logger or `nc` writes: a line break after each frame)
//! and files that are not captures at all.

use std::path::PathBuf;

use bedscan_sick::*;

fn lms111() -> Capture {
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/sick/20210302_lms111.pcapng.json");
    read_capture(&path).unwrap()
}

/// The LMS111 recording's scans as a CoLa-A log: one frame per line, `\r\n` or `\n` after
/// each (alternating), a blank line at the start.
fn text_log(cap: &Capture) -> Vec<u8> {
    let mut log = b"\n".to_vec();
    for (k, rec) in cap.scans.iter().enumerate() {
        encode_scan_into(&rec.scan, Dialect::ColaA, &mut log).unwrap();
        log.extend_from_slice(if k % 2 == 0 { b"\r\n" } else { b"\n" });
    }
    log
}

#[test]
fn a_log_with_line_breaks_decodes_as_the_stream() {
    let reference = lms111();
    let log = text_log(&reference);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("lms111.log");
    std::fs::write(&path, &log).unwrap();
    let cap = read_capture(&path).unwrap();
    assert_eq!(cap.container, Container::Raw);
    assert!(cap.text_log);
    assert_eq!(cap.dialect(), Some(Dialect::ColaA));
    assert_eq!(cap.scans.len(), reference.scans.len());
    for (a, b) in cap.scans.iter().zip(&reference.scans) {
        assert_eq!(a.scan, b.scan);
    }
    let n = reference.scans.len() as u64;
    assert_eq!(cap.stats.separator_line_breaks, n + 1);
    assert_eq!(cap.stats.separator_bytes, 1 + n + n.div_ceil(2));
    assert_eq!((cap.stats.dropped, cap.stats.bytes_dropped), (0, 0));
}

#[test]
fn a_bad_line_costs_only_its_frame_and_is_named_by_line_and_column() {
    let reference = lms111();
    let mut log = text_log(&reference);
    // Line 11 holds scan 9 (line 1 is blank): break one of its tokens.
    let line_start = log
        .iter()
        .enumerate()
        .filter(|(_, &c)| c == b'\n')
        .nth(9)
        .unwrap()
        .0
        + 1;
    // A character inside a token: the error names the token's first column.
    let changed = line_start + 41;
    assert_ne!(log[changed], b' ');
    log[changed] = b'Z';
    let token_start = log[..changed].iter().rposition(|&c| c == b' ').unwrap() + 1;
    let column = token_start - line_start + 1;
    let fail = decode_bytes(&log, &DecodeOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        fail.contains(&format!("(line 11, column {column})")),
        "{fail}"
    );
    let skip = DecodeOptions {
        on_error: OnError::Skip,
        max_drop_fraction: 0.01,
    };
    let cap = decode_bytes(&log, &skip).unwrap();
    assert_eq!(cap.stats.dropped, 1, "{:?}", cap.errors);
    assert_eq!(cap.scans.len(), reference.scans.len() - 1);
    assert_eq!(cap.errors[0].line_column, Some((11, column as u64)));
    // A binary stream has no lines: its errors name the byte offset only.
    let mut binary = Vec::new();
    for rec in reference.scans.iter().take(3) {
        encode_scan_into(&rec.scan, Dialect::ColaB, &mut binary).unwrap();
    }
    binary[1500] ^= 0x40;
    let e = decode_bytes(&binary, &skip).unwrap_err();
    assert!(!e.to_string().contains("line"), "{e}");
}

#[test]
fn a_file_that_is_not_a_capture_is_refused_with_the_formats_understood() {
    let dir = tempfile::tempdir().unwrap();
    for (name, bytes, says) in [
        ("empty.cola", &b""[..], "empty"),
        ("notes.txt", b"scan at 10:00, nothing else", "73 63 61 6e"),
        ("cloud.las", b"LASF\x00\x00\x01\x04", "LAS point cloud"),
        ("dump.gz", b"\x1f\x8b\x08\x00\x00", "gzip"),
    ] {
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).unwrap();
        let e = read_capture(&path).unwrap_err().to_string();
        assert!(e.starts_with(&path.display().to_string()), "{e}");
        for format in [
            says,
            "raw CoLa-A or CoLa-B",
            "text log",
            ".pcapng.json",
            "pcap",
        ] {
            assert!(e.contains(format), "{name}: {e}");
        }
    }
}
