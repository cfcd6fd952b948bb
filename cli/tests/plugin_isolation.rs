//! `bedscan run` with a crashing C plugin: isolated (the default), the run fails with exit
//! code 1 and an error naming the plugin, the stage and the signal, and `report.json` is not
//! written; in process, the same plugin kills bedscan. `bedscan validate` loads and dry-runs an
//! isolated plugin in its worker.

use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn faults(dir: &Path, variant: &str, defines: &[&str]) -> PathBuf {
    let source = Path::new(env!("CARGO_MANIFEST_DIR")).join("../plugins/faults/faults.c");
    bedscan_plugin::testing::build_c_plugin(&source, &format!("faults_{variant}"), defines, dir)
        .unwrap()
}

/// A LAS cloud and a pipeline that segments it with the plugin at `plugin` (with `extra`
/// stage options) and dumps the result.
fn pipeline(dir: &Path, plugin: &Path, extra: &str) -> PathBuf {
    let cloud = bedscan_pipeline::PointCloud::from_xyz(
        bedscan_pipeline::Frame::World,
        (0..500).map(|i| i as f32 * 0.01).collect(),
        vec![1.0; 500],
        vec![0.5; 500],
    );
    bedscan_pipeline::las::write_las(&dir.join("in.las"), &cloud).unwrap();
    let file = dir.join("p.yaml");
    std::fs::write(
        &file,
        format!(
            "stages:\n  read: {{type: read_las, file: in.las}}\n  segment:\n    type: plugin\n    inputs: [read]\n    path: {}\n{extra}    dump: segmented.las\n",
            plugin.display()
        ),
    )
    .unwrap();
    file
}

fn bedscan(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bedscan"))
        .args(args)
        .current_dir(cwd)
        .output()
        .unwrap()
}

#[test]
fn an_isolated_segfault_fails_the_run_not_bedscan() {
    let dir = tempfile::tempdir().unwrap();
    let plugin = faults(dir.path(), "segv", &["FAULT_SEGFAULT"]);
    pipeline(dir.path(), &plugin, "");
    let out = bedscan(&["run", "p.yaml", "--out", "out"], dir.path());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    for part in [
        "segment",
        "plugin `faults`",
        "libbedscan_faults_segv",
        "killed by signal 11 (SIGSEGV",
        "faults: crashing in segment now",
    ] {
        assert!(stderr.contains(part), "`{part}` missing from: {stderr}");
    }
    assert!(!dir.path().join("out/report.json").exists());
    assert!(!dir.path().join("out/segmented.las").exists());
}

#[test]
fn the_same_segfault_in_process_kills_bedscan() {
    let dir = tempfile::tempdir().unwrap();
    let plugin = faults(dir.path(), "segv", &["FAULT_SEGFAULT"]);
    pipeline(dir.path(), &plugin, "    isolation: in_process\n");
    let out = bedscan(&["run", "p.yaml", "--out", "out"], dir.path());
    assert_eq!(out.status.signal(), Some(11), "{:?}", out.status);
}

#[test]
fn an_isolated_hang_times_out() {
    let dir = tempfile::tempdir().unwrap();
    let plugin = faults(dir.path(), "hang", &["FAULT_HANG"]);
    pipeline(dir.path(), &plugin, "    timeout_s: 0.5\n");
    let out = bedscan(&["run", "p.yaml", "--out", "out"], dir.path());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("did not finish segmenting the cloud within 0.5 s"),
        "{stderr}"
    );
}

#[test]
fn an_isolated_plugin_runs_validates_and_reports_its_isolation() {
    let dir = tempfile::tempdir().unwrap();
    let plugin = faults(dir.path(), "ok", &[]);
    pipeline(dir.path(), &plugin, "");
    let out = bedscan(&["validate", "p.yaml"], dir.path());
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = bedscan(&["run", "p.yaml", "--out", "out"], dir.path());
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("out/report.json")).unwrap())
            .unwrap();
    let text = report.to_string();
    assert!(text.contains(r#""isolation":"process""#), "{text}");
    let cloud = bedscan_pipeline::las::read_las(&dir.path().join("out/segmented.las")).unwrap();
    assert_eq!(
        &*cloud.label.unwrap(),
        &[bedscan_pipeline::labels::OTHER; 500][..]
    );
    // A crash while validating (in create) is a validation error, not the end of bedscan.
    let crashing = faults(
        dir.path(),
        "create",
        &["FAULT_ABORT", "FAULT_CRASH_IN_CREATE"],
    );
    pipeline(dir.path(), &crashing, "");
    let out = bedscan(&["validate", "p.yaml"], dir.path());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("crashed while creating its instance") && stderr.contains("SIGABRT"),
        "{stderr}"
    );
}

#[test]
fn the_worker_subcommand_is_not_for_people() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_bedscan"))
        .arg("__plugin-worker")
        .current_dir(dir.path())
        .stdin(std::process::Stdio::null())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("plugin worker"));
}
