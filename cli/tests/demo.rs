//! `bedscan demo` end to end, as a user runs it: simulate, calibrate, measure; then check that
//! every output exists, parses, and agrees with the simulator's truth.

use std::path::{Path, PathBuf};
use std::process::Command;

use bedscan_pipeline::labels;
use bedscan_pipeline::Frame;

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn read_json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The README's demo table ("Accuracy"): each figure's error and 1-sigma by name, and the
/// calibration line's rotation error (deg), origin error (mm) and range offset error (mm).
struct ReadmeDemo {
    rows: Vec<(String, f64, f64)>,
    rotation_error_deg: f64,
    origin_error_mm: f64,
    offset_error_mm: f64,
}

fn readme_demo() -> ReadmeDemo {
    let readme = std::fs::read_to_string(workspace_root().join("README.md")).unwrap();
    let block = readme
        .split("## Accuracy")
        .nth(1)
        .and_then(|s| s.split("```text\n").nth(1))
        .and_then(|s| s.split("```").next())
        .expect("README: the demo's output under \"## Accuracy\"");
    let number = |text: &str, before: &str, after: &str| -> f64 {
        let start = text
            .find(before)
            .unwrap_or_else(|| panic!("README demo: no `{before}`"));
        let rest = &text[start + before.len()..];
        rest[..rest.find(after).unwrap()].trim().parse().unwrap()
    };
    let cal = block.lines().next().unwrap();
    let offset = number(cal, "range offset ", "±");
    let true_offset = number(cal, "(true ", "mm)");
    let mut rows = vec![];
    for line in block.lines().skip_while(|l| !l.contains("1 sigma")).skip(1) {
        let words: Vec<&str> = line.split_whitespace().collect();
        if let [name @ .., _unit, _measured, _true, error, sigma] = &words[..] {
            rows.push((
                name.join(" "),
                error.parse().unwrap(),
                sigma.parse().unwrap(),
            ));
        }
    }
    ReadmeDemo {
        rows,
        rotation_error_deg: number(cal, "rotation error ", "deg"),
        origin_error_mm: number(cal, "origin error ", "mm"),
        offset_error_mm: (offset - true_offset).abs(),
    }
}

/// The bound a README figure puts on a test's: twice it, or the last digit it is printed to
/// when it rounds to (nearly) zero.
fn twice(readme: f64, last_digit: f64) -> f64 {
    (2.0 * readme.abs()).max(last_digit)
}

#[test]
fn demo_runs_end_to_end_and_agrees_with_truth() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    // Exactly the README's demo command, so that its table is what is checked.
    let run = Command::new(env!("CARGO_BIN_EXE_bedscan"))
        .current_dir(workspace_root())
        .args(["demo", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        run.status.success(),
        "demo failed\nstdout:\n{stdout}\nstderr:\n{stderr}"
    );
    for figure in ["length", "width", "height", "A x", "omega"] {
        assert!(
            stdout.contains(figure),
            "table row {figure} missing:\n{stdout}"
        );
    }

    // The comparison against the simulator's truth: every figure within twice the error the
    // README reports for it and within 4 of its reported 1-sigma (which for the corners and
    // omega includes the calibration's own), the sigma within twice the README's.
    let readme = readme_demo();
    let demo = read_json(&out.join("demo.json"));
    let rows = demo["rows"].as_array().expect("rows");
    assert_eq!(rows.len(), 7);
    assert_eq!(readme.rows.len(), 7, "README demo table");
    for row in rows {
        let (name, error, sigma) = (
            row["figure"].as_str().unwrap(),
            row["error"].as_f64().unwrap(),
            row["sigma"].as_f64().unwrap(),
        );
        let unit = row["unit"].as_str().unwrap();
        let last_digit = if unit == "deg" { 0.001 } else { 0.1 };
        let (_, readme_error, readme_sigma) = readme
            .rows
            .iter()
            .find(|r| r.0 == name)
            .unwrap_or_else(|| panic!("README demo table has no row {name}"));
        assert!(
            sigma > 0.0 && sigma <= twice(*readme_sigma, last_digit),
            "{name}: sigma {sigma} {unit}, README {readme_sigma}"
        );
        assert!(
            error.abs() <= twice(*readme_error, last_digit) && error.abs() <= 4.0 * sigma,
            "{name}: error {error} {unit} (README {readme_error}), 1-sigma {sigma}"
        );
    }
    let cal = &demo["calibration"];
    let value = |key: &str| cal[key].as_f64().unwrap();
    assert!(
        value("rotation_error_deg") <= twice(readme.rotation_error_deg, 0.0001),
        "{cal} (README {} deg)",
        readme.rotation_error_deg
    );
    assert!(
        value("origin_error_mm") <= twice(readme.origin_error_mm, 0.01),
        "{cal} (README {} mm)",
        readme.origin_error_mm
    );
    assert!(
        (value("range_offset_mm") - value("true_range_bias_mm")).abs()
            <= twice(readme.offset_error_mm, 0.01),
        "{cal} (README {} mm off)",
        readme.offset_error_mm
    );
    let truth = read_json(&out.join("sweeps/truck/truth.json"));
    assert_eq!(demo["truth"]["length_mm"], truth["bed"]["length_mm"]);

    // Both runs' reports, with the measurement in the truck's.
    read_json(&out.join("calibration/report.json"));
    let report = read_json(&out.join("truck/report.json")).to_string();
    assert!(
        report.contains("\"length_mm\""),
        "no measurement in the truck report"
    );
    bedscan_pipeline::calibration::Calibration::load(&out.join("calibration.yaml")).unwrap();

    // LAS dumps read back: raw >= cleaned, segmented in W with the bed's labels.
    let raw = bedscan_pipeline::las::read_las(&out.join("truck-raw.las")).unwrap();
    let cleaned = bedscan_pipeline::las::read_las(&out.join("truck-cleaned.las")).unwrap();
    let segmented = bedscan_pipeline::las::read_las(&out.join("truck-segmented.las")).unwrap();
    assert!(!cleaned.is_empty() && cleaned.len() <= raw.len());
    assert_eq!(segmented.frame, Frame::World);
    let seg_labels = segmented.label.as_ref().expect("classification");
    for l in [
        labels::BED_FLOOR,
        labels::WALL_FRONT,
        labels::WALL_REAR,
        labels::WALL_LEFT,
        labels::WALL_RIGHT,
    ] {
        assert!(
            seg_labels.contains(&l),
            "no point labelled {l} ({:?})",
            labels::name(l)
        );
    }
    // Dust is labelled noise, so the cleaned cloud is the segmented one without it; the
    // simulator's per-beam truth says which echoes were dust. Almost every noise label is
    // dust; not every dust echo is caught: one in front of the sky (a neighbouring beam
    // without echo) or over the bed is not judged (measured here: 210 of 401).
    let beam_truth = std::fs::read(out.join("sweeps/truck/beam_labels.u8")).unwrap();
    let counts = &truth["counts"];
    let per_scan = counts["beams"].as_u64().unwrap() / counts["telegrams"].as_u64().unwrap();
    let (scan, beam) = (
        segmented.scan_index.as_ref().unwrap(),
        segmented.beam_index.as_ref().unwrap(),
    );
    let is_dust = |i: usize| {
        beam_truth[scan[i] as usize * per_scan as usize + beam[i] as usize] == labels::NOISE
    };
    let noise: Vec<usize> = (0..segmented.len())
        .filter(|&i| seg_labels[i] == labels::NOISE)
        .collect();
    let dust = (0..segmented.len()).filter(|&i| is_dust(i)).count();
    let hits = noise.iter().filter(|&&i| is_dust(i)).count();
    assert!(
        hits as f64 >= 0.9 * noise.len() as f64 && hits as f64 >= 0.4 * dust as f64,
        "noise labels: {} points, {hits} of them dust; {dust} dust echoes in the cloud",
        noise.len()
    );
    assert_eq!(cleaned.len(), segmented.len() - noise.len());
    let planes = bedscan_pipeline::las::read_las(&out.join("calibration-planes.las")).unwrap();
    assert!(planes.plane_id.is_some());

    // The pictures are well-formed SVG showing the measured figures.
    for name in ["bed-top.svg", "bed-side.svg", "calibration.svg"] {
        let text = std::fs::read_to_string(out.join(name)).unwrap();
        let doc = roxmltree::Document::parse(&text).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(doc.root_element().tag_name().name(), "svg");
    }
    // Each picture also as PNG, at the SVG's own size.
    for name in ["bed-top", "bed-side", "calibration"] {
        let svg = std::fs::read_to_string(out.join(format!("{name}.svg"))).unwrap();
        let doc = roxmltree::Document::parse(&svg).unwrap();
        let size = |attr| {
            doc.root_element()
                .attribute(attr)
                .unwrap()
                .parse::<u32>()
                .unwrap()
        };
        let png = std::fs::read(out.join(format!("{name}.png"))).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{name}.png");
        let be = |at: usize| u32::from_be_bytes(png[at..at + 4].try_into().unwrap());
        assert_eq!(
            (be(16), be(20)),
            (size("width"), size("height")),
            "{name}.png size"
        );
    }
    let top = std::fs::read_to_string(out.join("bed-top.svg")).unwrap();
    let length = demo["measurement"]["length_mm"].as_f64().unwrap();
    assert!(top.contains(&format!("length {length:.1} mm")));
    let calib = std::fs::read_to_string(out.join("calibration.svg")).unwrap();
    // The planes are named by the role the calibration gave them (render's legend).
    for plane in [": the ground: ", "board 2 (over x_W)", "board 3 (over y_W)"] {
        assert!(
            calib.contains(plane),
            "calibration picture does not name {plane}"
        );
    }
}

#[test]
fn demo_refuses_bad_arguments_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let demo = |option: [&str; 2], out: &str| {
        Command::new(env!("CARGO_BIN_EXE_bedscan"))
            .current_dir(dir.path())
            .arg("demo")
            .args(option)
            .arg("--out")
            .arg(dir.path().join(out))
            .output()
            .unwrap()
    };
    let run = demo(["--speedup", "0.5"], "x");
    assert_eq!(run.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&run.stderr).contains("--speedup"));
    let run = demo(["--truck-scene", "no/such/scene.yaml"], "y");
    assert_eq!(run.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("no/such/scene.yaml"), "{stderr}");
}
