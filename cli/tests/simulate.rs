//! `bedscan simulate`: writes the capture, the encoder log and the truth; bad scenes exit 2
//! with the file and line.

use std::path::PathBuf;
use std::process::Command;

fn bedscan() -> Command {
    Command::new(env!("CARGO_BIN_EXE_bedscan"))
}

fn short_scene(dir: &std::path::Path, name: &str) -> PathBuf {
    let src = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../pipelines/scenes")
        .join(name);
    let text = std::fs::read_to_string(src).unwrap();
    // A 0.2 s sweep keeps the test fast.
    let text = text
        .replace("end_angle_deg: 180.0", "duration_s: 0.2")
        .replace("end_angle_deg: 90.0", "duration_s: 0.2");
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn simulate_writes_capture_encoder_log_and_truth() {
    let dir = tempfile::tempdir().unwrap();
    let scene = short_scene(dir.path(), "paper-lab-foam-bed.yaml");
    let out = dir.path().join("out");
    let run = bedscan()
        .arg("simulate")
        .arg(&scene)
        .arg("--out")
        .arg(&out)
        .args(["--seed", "7"])
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(stdout.contains("length 2009.5 mm"), "{stdout}");
    let truth: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("truth.json")).unwrap()).unwrap();
    assert_eq!(truth["seed"], 7);
    assert_eq!(truth["bed"]["length_mm"], 2009.5);
    let capture =
        bedscan_sick::decode_stream(&std::fs::read(out.join("capture.cola")).unwrap()).unwrap();
    assert_eq!(
        capture.scans.len() as u64,
        truth["counts"]["telegrams"].as_u64().unwrap()
    );
    let csv = std::fs::read_to_string(out.join("encoder.csv")).unwrap();
    assert!(csv.starts_with("time_us,alpha_deg\n"));
}

#[test]
fn a_bad_scene_exits_2_naming_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let scene = short_scene(dir.path(), "bay-light-truck.yaml");
    let text = std::fs::read_to_string(&scene)
        .unwrap()
        .replace("  r_m: 0.0168", "  r_m: 0.0168\n  typo: 1");
    std::fs::write(&scene, &text).unwrap();
    let run = bedscan()
        .arg("simulate")
        .arg(&scene)
        .arg("--out")
        .arg(dir.path().join("out"))
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&run.stderr);
    let line = text.lines().position(|l| l.trim() == "typo: 1").unwrap() + 1;
    assert!(
        stderr.contains(&format!("bay-light-truck.yaml:{line}:")) && stderr.contains("typo"),
        "{stderr}"
    );
    assert!(!dir.path().join("out").exists(), "nothing written");
}
