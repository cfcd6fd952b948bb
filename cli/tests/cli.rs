//! The binary: exit codes, report.json, validate/graph/stages output.

use std::path::Path;
use std::process::Command;

fn bedscan(args: &[&str], cwd: &Path) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_bedscan"))
        .args(args)
        .current_dir(cwd)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A pipeline that reads a LAS file back and dumps it again (only engine-owned stages).
fn setup(dir: &Path) {
    let mut c = bedscan_pipeline::PointCloud::from_xyz(
        bedscan_pipeline::Frame::World,
        (0..100).map(|i| i as f32 * 0.01).collect(),
        vec![1.0; 100],
        vec![2.0; 100],
    );
    c.range_m = Some(vec![3.5; 100].into());
    bedscan_pipeline::las::write_las(&dir.join("in.las"), &c).unwrap();
    std::fs::write(
        dir.join("p.yaml"),
        "name: copy\nparams:\n  input: in.las\n  output: copy.laz\nstages:\n  read:\n    type: read_las\n    file: ${input}\n    dump: ${output}\n",
    )
    .unwrap();
}

#[test]
fn run_writes_report_and_dump() {
    let dir = tempfile::tempdir().unwrap();
    setup(dir.path());
    let (code, stdout, stderr) = bedscan(&["run", "p.yaml", "--out", "o"], dir.path());
    assert_eq!(code, 0, "{stdout}{stderr}");
    assert!(
        stdout.contains("read") && stdout.contains("report: o/report.json"),
        "{stdout}"
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("o/report.json")).unwrap())
            .unwrap();
    assert_eq!(report["pipeline"], "copy");
    assert_eq!(report["stages"][0]["points_out"], 100);
    // A relative dump path is inside --out.
    let back = bedscan_pipeline::las::read_las(&dir.path().join("o/copy.laz")).unwrap();
    assert_eq!(back.range_m.as_deref().unwrap()[99], 3.5);
    assert!(
        stderr.is_empty(),
        "no progress output when stderr is not a terminal: {stderr}"
    );
}

#[test]
fn exit_codes() {
    let dir = tempfile::tempdir().unwrap();
    setup(dir.path());
    // Invalid pipeline: 2, with file:line:col.
    let (code, _, stderr) = bedscan(&["validate", "p.yaml", "--set", "read.files=x"], dir.path());
    assert_eq!(code, 2);
    assert!(
        stderr.contains(
            "--set read.files=x:1:1: stage `read`: read_las option: unknown field `files`"
        ),
        "{stderr}"
    );
    // A stage that fails at run time: 1, and no report.
    std::fs::write(dir.path().join("bad.las"), b"not a las file").unwrap();
    let (code, _, stderr) = bedscan(
        &["run", "p.yaml", "--set", "input=bad.las", "--out", "o2"],
        dir.path(),
    );
    assert_eq!(code, 1, "{stderr}");
    assert!(
        stderr.contains("stage `read` (read_las, p.yaml:6:3) failed"),
        "{stderr}"
    );
    assert!(!dir.path().join("o2/report.json").exists());
    // Bad command line: 2.
    let (code, _, _) = bedscan(&["run"], dir.path());
    assert_eq!(code, 2);
    let (code, _, _) = bedscan(&["run", "missing.yaml"], dir.path());
    assert_eq!(code, 2);
    // A calibration source evaluate does not know: 2, naming the option and both sources
    // (the message Python's bedscan.evaluate gives, with `--`).
    let (code, _, stderr) = bedscan(&["evaluate", "--calibration", "guess"], dir.path());
    assert_eq!(code, 2, "{stderr}");
    assert!(
        stderr.contains(r#"--calibration "guess": use "pipeline" ("#)
            && stderr.contains(r#" or "truth" ("#),
        "{stderr}"
    );
}

#[test]
fn validate_graph_and_stages() {
    let dir = tempfile::tempdir().unwrap();
    setup(dir.path());
    let (code, stdout, _) = bedscan(&["validate", "p.yaml"], dir.path());
    assert_eq!(code, 0);
    assert!(stdout.contains("ok (1 stages)"), "{stdout}");
    let (_, dot, _) = bedscan(&["graph", "p.yaml"], dir.path());
    assert!(
        dot.starts_with("digraph \"copy\"")
            && dot.contains("\"read\" [label=\"read\\n(read_las)\"]"),
        "{dot}"
    );
    let (_, mermaid, _) = bedscan(&["graph", "p.yaml", "--format", "mermaid"], dir.path());
    assert!(
        mermaid.starts_with("flowchart LR") && mermaid.contains("s0[\"read<br/>(read_las)\"]"),
        "{mermaid}"
    );
    let (code, text, _) = bedscan(&["stages", "read_las"], dir.path());
    assert_eq!(code, 0);
    assert!(
        text.contains("file (string, required)") && text.contains("The LAS or LAZ file"),
        "{text}"
    );
    let (code, _, stderr) = bedscan(&["stages", "read_lass"], dir.path());
    assert_eq!(code, 2);
    assert!(stderr.contains("did you mean `read_las`?"), "{stderr}");
}

#[test]
fn graph_render_needs_a_known_extension_and_uses_graphviz_when_present() {
    let dir = tempfile::tempdir().unwrap();
    setup(dir.path());
    let (code, _, err) = bedscan(&["graph", "p.yaml", "--render", "g.txt"], dir.path());
    assert_eq!(code, 2, "{err}");
    assert!(err.contains(".svg, .png or .pdf"), "{err}");

    let (code, _, err) = bedscan(&["graph", "p.yaml", "--render", "g.svg"], dir.path());
    let svg = dir.path().join("g.svg");
    let have_dot = Command::new("dot").arg("-V").output().is_ok();
    if have_dot {
        assert_eq!(code, 0, "{err}");
        let text = std::fs::read_to_string(&svg).unwrap();
        assert!(text.contains("<svg") && text.contains("read"), "{text}");
    } else {
        // Without Graphviz: a clear error that says what to install, and no file.
        assert_eq!(code, 1, "{err}");
        assert!(err.contains("apt-get install graphviz"), "{err}");
        assert!(!svg.exists());
    }
}

/// `bedscan run pipelines/inspect.yaml` with `--set`, returning the report and the LAS dump.
fn inspect(dir: &Path, sets: &[String]) -> (serde_json::Value, bedscan_pipeline::PointCloud) {
    let pipeline = Path::new(env!("CARGO_MANIFEST_DIR")).join("../pipelines/inspect.yaml");
    let las = dir.join("inspect.las");
    let mut args = vec!["run".to_string(), pipeline.display().to_string()];
    for set in sets
        .iter()
        .cloned()
        .chain([format!("out_las={}", las.display())])
    {
        args.extend(["--set".to_string(), set]);
    }
    args.extend(["--out".to_string(), "report".to_string()]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let (code, stdout, stderr) = bedscan(&args, dir);
    assert_eq!(code, 0, "{stdout}{stderr}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report/report.json")).unwrap())
            .unwrap();
    let cloud = bedscan_pipeline::las::read_las(&las).unwrap();
    (report, cloud)
}

/// The summary of stage `id` in a report.
fn stage_summary<'a>(report: &'a serde_json::Value, id: &str) -> &'a serde_json::Value {
    let stages = report["stages"].as_array().unwrap();
    &stages.iter().find(|s| s["id"] == id).unwrap()["summary"]
}

#[test]
fn inspect_a_simulated_capture() {
    let dir = tempfile::tempdir().unwrap();
    // The paper's lab scene, shortened to a 0.3 s sweep (8 telegrams of 1081 beams).
    let scene =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../pipelines/scenes/paper-lab-foam-bed.yaml");
    let text = std::fs::read_to_string(scene)
        .unwrap()
        .replace("end_angle_deg: 180.0", "duration_s: 0.3");
    std::fs::write(dir.path().join("scene.yaml"), text).unwrap();
    let (code, stdout, stderr) = bedscan(&["simulate", "scene.yaml", "--out", "sim"], dir.path());
    assert_eq!(code, 0, "{stdout}{stderr}");
    let sim = dir.path().join("sim");
    let truth: serde_json::Value =
        serde_json::from_slice(&std::fs::read(sim.join("truth.json")).unwrap()).unwrap();
    let (report, las) = inspect(
        dir.path(),
        &[
            format!("capture={}", sim.join("capture.cola").display()),
            format!("encoder={}", sim.join("encoder.csv").display()),
        ],
    );
    let decode = stage_summary(&report, "decode");
    let counts = &truth["counts"];
    assert_eq!(decode["scans"], counts["telegrams"]);
    assert_eq!(
        decode["telegrams_by_name"]["sSN LMDscandata"],
        counts["telegrams"]
    );
    assert_eq!(decode["beams"], counts["beams"]);
    assert_eq!(decode["points"], counts["echoes"]);
    assert_eq!(
        decode["zero_ranges"].as_u64().unwrap(),
        counts["beams"].as_u64().unwrap() - counts["echoes"].as_u64().unwrap()
    );
    for clean in ["duplicates", "dropped", "scan_counter_gaps", "time_wraps"] {
        assert_eq!(decode[clean], 0, "{clean}");
    }
    let deskew = stage_summary(&report, "deskew");
    assert_eq!(deskew["alpha_source"], "encoder_log");
    assert_eq!(las.len() as u64, deskew["points"].as_u64().unwrap());
    assert!(las.len() as u64 > counts["echoes"].as_u64().unwrap() * 9 / 10);
    assert_eq!(las.frame, bedscan_pipeline::Frame::Rotation);
    assert!(las.alpha_deg.is_some() && las.range_m.is_some());
}

#[test]
fn inspect_a_real_recording() {
    // The LMS111 recording of data/sick (its SOURCES.md): 175 scan telegrams, 3 of them
    // retransmitted duplicates, 541 beams each, no zero ranges, scan counter 4..175; no
    // encoder, so a standing scanner (rate 0).
    let dir = tempfile::tempdir().unwrap();
    let capture =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/sick/20210302_lms111.pcapng.json");
    let (report, las) = inspect(
        dir.path(),
        &[
            format!("capture={}", capture.display()),
            "rate_deg_s=0".to_string(),
        ],
    );
    let decode = stage_summary(&report, "decode");
    assert_eq!(decode["telegrams_by_name"]["sSN LMDscandata"], 175);
    assert_eq!(decode["telegrams_by_name"]["sSN LIDoutputstate"], 1);
    assert_eq!(decode["duplicates"], 3);
    assert_eq!(decode["scans"], 172);
    assert_eq!(decode["beams"], 172 * 541);
    assert_eq!(decode["zero_ranges"], 0);
    assert_eq!(decode["scan_counter_gaps"], 0);
    assert_eq!(decode["dropped"], 0);
    assert_eq!(decode["dialect"], "cola-b");
    let deskew = stage_summary(&report, "deskew");
    assert_eq!(deskew["alpha_source"], "constant_rate");
    assert_eq!(las.len(), 172 * 541);
    // Ranges 62..1841 mm (SOURCES.md), in the LAS dump as in the telegrams.
    let r = las.range_m.as_ref().unwrap();
    let (lo, hi) = r
        .iter()
        .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    assert!(
        (lo - 0.062).abs() < 1e-6 && (hi - 1.841).abs() < 1e-6,
        "{lo} {hi}"
    );
}
