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
    let back = bedscan_pipeline::las::read_las(&dir.path().join("copy.laz")).unwrap();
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
