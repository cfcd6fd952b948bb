//! LAS 1.4 writer/reader: every attribute survives a round trip (LAS and LAZ), and the Extra
//! Bytes VLR is what the spec says, byte by byte.

use bedscan_pipeline::las::{self, DESCRIPTOR_LEN};
use bedscan_pipeline::{Frame, PointCloud};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn full_cloud(n: usize) -> PointCloud {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut f = |lo: f32, hi: f32| {
        (0..n)
            .map(|_| rng.random_range(lo..hi))
            .collect::<Vec<f32>>()
    };
    let (x, y, z) = (f(-40.0, 40.0), f(-40.0, 40.0), f(-2.0, 6.0));
    let (alpha, beam, range) = (f(0.0, 360.0), f(-45.0, 225.0), f(0.1, 60.0));
    let mut c = PointCloud::from_xyz(Frame::Rotation, x, y, z);
    c.alpha_deg = Some(alpha.into());
    c.beam_angle_deg = Some(beam.into());
    c.range_m = Some(range.into());
    c.intensity = Some(
        (0..n)
            .map(|i| (i * 37 % 65536) as u16)
            .collect::<Vec<_>>()
            .into(),
    );
    c.time_s = Some(
        (0..n)
            .map(|i| 1234.5 + i as f64 * 1.3e-5)
            .collect::<Vec<_>>()
            .into(),
    );
    // Scan indices beyond u16 check the full u32 comes back from the extra bytes.
    c.scan_index = Some(
        (0..n)
            .map(|i| (i as u32) * 70_001 / 3)
            .collect::<Vec<_>>()
            .into(),
    );
    c.beam_index = Some((0..n).map(|i| (i % 1141) as u16).collect::<Vec<_>>().into());
    let labels = [0u8, 1, 2, 7, 64, 65, 66, 67, 68, 69];
    c.label = Some(
        (0..n)
            .map(|i| labels[i % labels.len()])
            .collect::<Vec<_>>()
            .into(),
    );
    c.plane_id = Some((0..n).map(|i| (i % 7) as u16).collect::<Vec<_>>().into());
    c.layer = Some((0..n).map(|i| (i % 4) as u8).collect::<Vec<_>>().into());
    c.echo = Some((0..n).map(|i| (1 + i % 5) as u8).collect::<Vec<_>>().into());
    c
}

fn assert_same(a: &PointCloud, b: &PointCloud) {
    assert_eq!(a.len(), b.len());
    assert_eq!(b.frame, a.frame);
    for i in 0..a.len() {
        for (u, v) in [(a.x[i], b.x[i]), (a.y[i], b.y[i]), (a.z[i], b.z[i])] {
            assert!(
                (u - v).abs() <= 0.5e-4 + 4e-6,
                "point {i}: {u} vs {v} (scale 0.1 mm)"
            );
        }
    }
    assert_eq!(a.alpha_deg, b.alpha_deg, "f32 extra bytes are bit exact");
    assert_eq!(a.beam_angle_deg, b.beam_angle_deg);
    assert_eq!(a.range_m, b.range_m);
    assert_eq!(a.intensity, b.intensity);
    assert_eq!(a.time_s, b.time_s, "GPS time is an f64: exact");
    assert_eq!(a.scan_index, b.scan_index);
    assert_eq!(a.beam_index, b.beam_index);
    assert_eq!(a.label, b.label);
    assert_eq!(a.plane_id, b.plane_id);
    assert_eq!(a.layer, b.layer);
    assert_eq!(a.echo, b.echo);
}

#[test]
fn las_and_laz_round_trip_every_attribute() {
    let dir = tempfile::tempdir().unwrap();
    let cloud = full_cloud(5000);
    for name in ["c.las", "c.laz"] {
        let path = dir.path().join(name);
        las::write_las(&path, &cloud).unwrap();
        let back = las::read_las(&path).unwrap();
        assert_same(&cloud, &back);
    }
    let las_size = std::fs::metadata(dir.path().join("c.las")).unwrap().len();
    let laz_size = std::fs::metadata(dir.path().join("c.laz")).unwrap().len();
    assert!(
        laz_size < las_size,
        ".laz compresses: {laz_size} vs {las_size}"
    );
}

#[test]
fn only_present_columns_come_back() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("xyz.las");
    let cloud = PointCloud::from_xyz(Frame::World, vec![1.0, 2.0], vec![3.0, 4.0], vec![5.0, 6.0]);
    las::write_las(&path, &cloud).unwrap();
    let back = las::read_las(&path).unwrap();
    assert_eq!(back.frame, Frame::World);
    assert!(back.intensity.is_none() && back.time_s.is_none() && back.label.is_none());
    assert!(back.alpha_deg.is_none() && back.scan_index.is_none() && back.plane_id.is_none());
    assert!(back.layer.is_none() && back.echo.is_none());
    // An empty cloud is a valid file too.
    let empty = PointCloud::from_xyz(Frame::Lidar, vec![], vec![], vec![]);
    las::write_las(&dir.path().join("e.las"), &empty).unwrap();
    assert_eq!(las::read_las(&dir.path().join("e.las")).unwrap().len(), 0);
}

/// Reads the raw file: header fields, then walks the VLRs and decodes the Extra Bytes
/// descriptors by hand (offsets from LAS 1.4 R15 tables 3, 4 and 24).
#[test]
fn header_and_extra_bytes_vlr_are_per_spec() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v.las");
    let cloud = full_cloud(10);
    las::write_las(&path, &cloud).unwrap();
    let b = std::fs::read(&path).unwrap();
    let u16_at = |o: usize| u16::from_le_bytes([b[o], b[o + 1]]);
    let u32_at = |o: usize| u32::from_le_bytes(b[o..o + 4].try_into().unwrap());
    let f64_at = |o: usize| f64::from_le_bytes(b[o..o + 8].try_into().unwrap());
    assert_eq!(&b[0..4], b"LASF");
    assert_eq!((b[24], b[25]), (1, 4), "LAS 1.4");
    let header_size = u16_at(94) as usize;
    assert_eq!(header_size, 375, "LAS 1.4 header");
    let point_format = b[104] & 0x3f;
    assert_eq!(point_format, 6);
    let record_len = u16_at(105) as usize;
    assert_eq!(
        record_len,
        30 + 4 + 4 + 4 + 4 + 2 + 2 + 1 + 1,
        "format 6 + 22 extra bytes"
    );
    assert_eq!(
        (f64_at(131), f64_at(139), f64_at(147)),
        (1e-4, 1e-4, 1e-4),
        "scale 0.1 mm"
    );
    let (lo, hi) = cloud.bounds().unwrap();
    for (k, o) in [155usize, 163, 171].iter().enumerate() {
        let offset = f64_at(*o);
        let centre = (lo[k] + hi[k]) / 2.0;
        assert!(
            (offset - centre).abs() <= 0.5,
            "offset near the data: {offset} vs {centre}"
        );
    }
    let n_vlrs = u32_at(100) as usize;
    let mut at = header_size;
    let mut descriptors = None;
    for _ in 0..n_vlrs {
        let user = String::from_utf8_lossy(&b[at + 2..at + 18])
            .trim_end_matches('\0')
            .to_string();
        let record = u16_at(at + 18);
        let len = u16_at(at + 20) as usize;
        if user == "LASF_Spec" && record == 4 {
            descriptors = Some(b[at + 54..at + 54 + len].to_vec());
        }
        at += 54 + len;
    }
    let d = descriptors.expect("an Extra Bytes VLR (LASF_Spec, 4)");
    assert_eq!(d.len(), 8 * DESCRIPTOR_LEN);
    let expect = [
        ("alpha_deg", 9u8),
        ("beam_angle_deg", 9),
        ("range_m", 9),
        ("scan_index", 5),
        ("beam_index", 3),
        ("plane_id", 3),
        ("layer", 1),
        ("echo", 1),
    ];
    for (k, (name, ty)) in expect.iter().enumerate() {
        let e = &d[k * DESCRIPTOR_LEN..(k + 1) * DESCRIPTOR_LEN];
        assert_eq!(&e[0..2], &[0, 0], "reserved");
        assert_eq!(e[2], *ty, "{name}: data type");
        assert_eq!(e[3], 0, "{name}: options (no no_data/min/max/scale/offset)");
        let field_name = String::from_utf8_lossy(&e[4..36])
            .trim_end_matches('\0')
            .to_string();
        assert_eq!(field_name, *name);
        assert!(
            e[36..160].iter().all(|&x| x == 0),
            "{name}: unused, no_data, min, max, scale, offset zero"
        );
        let description = String::from_utf8_lossy(&e[160..192])
            .trim_end_matches('\0')
            .to_string();
        assert!(!description.is_empty(), "{name} has a description");
    }
    // The first point's extra bytes hold alpha as a little-endian f32 right after the 30
    // bytes of format 6.
    let first = u32_at(96) as usize; // offset to point data
    let alpha = f32::from_le_bytes(b[first + 30..first + 34].try_into().unwrap());
    assert_eq!(alpha, cloud.alpha_deg.as_ref().unwrap()[0]);
    let gps = f64_at(first + 22);
    assert_eq!(gps, cloud.time_s.as_ref().unwrap()[0]);
    assert_eq!(
        b[first + 16],
        cloud.label.as_ref().unwrap()[0],
        "classification byte"
    );
    assert_eq!(
        u16_at(first + 20),
        cloud.scan_index.as_ref().unwrap()[0] as u16,
        "point source id"
    );
    // And the library parser agrees with the hand decoding.
    let parsed = las::parse_descriptors(&d).unwrap();
    let offsets: Vec<usize> = parsed.iter().map(|f| f.offset).collect();
    assert_eq!(offsets, vec![0, 4, 8, 12, 16, 18, 20, 21]);
    // The layer and echo bytes of the first point, at their offsets.
    assert_eq!(b[first + 30 + 20], cloud.layer.as_ref().unwrap()[0]);
    assert_eq!(b[first + 30 + 21], cloud.echo.as_ref().unwrap()[0]);
}

#[test]
fn bad_files_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("junk.las");
    std::fs::write(&path, b"LASF but not really a las file").unwrap();
    let e = las::read_las(&path).unwrap_err().to_string();
    assert!(e.contains("junk.las"), "{e}");
    let e = las::read_las(&dir.path().join("missing.las"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("missing.las") && e.contains("cannot open"),
        "{e}"
    );
    assert!(las::parse_descriptors(&[0u8; 100]).is_err());
    // A label LAS 1.4 cannot store (12 is reserved in format 6) is an error, not a panic.
    let mut c = PointCloud::from_xyz(Frame::World, vec![0.0], vec![0.0], vec![0.0]);
    c.label = Some(vec![12u8].into());
    let e = las::write_las(&dir.path().join("l.las"), &c)
        .unwrap_err()
        .to_string();
    assert!(e.contains("label 12"), "{e}");
    assert!(!dir.path().join("l.las").exists());
}
