//! A run's outputs (dumps, report.json, files stages write) are checked before it starts and
//! committed together at its end, or not at all; a full disk is an error, never a panic.

mod common;

use std::path::{Path, PathBuf};

use bedscan_pipeline::config::Pipeline;
use bedscan_pipeline::exec::{RunError, RunOptions};

fn run(
    path: &Path,
    sets: &[String],
    out: &Path,
) -> Result<bedscan_pipeline::exec::RunResult, RunError> {
    let plan = Pipeline::load(path, sets)
        .unwrap()
        .plan(&common::registry())
        .unwrap();
    plan.run(&RunOptions {
        out_dir: Some(out.to_path_buf()),
        progress: false,
        threads: Some(2),
    })
}

/// Every file under `dir`, relative, sorted (hidden temp files included).
fn tree(dir: &Path) -> Vec<String> {
    let mut out = vec![];
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p.strip_prefix(dir).unwrap().display().to_string());
            }
        }
    }
    out.sort();
    out
}

const PIPELINE: &str = r#"stages:
  src: {type: make_points, n: 2000, counter: "${tag}", dump: src.las}
  file: {type: write_file, inputs: [src], path: "${file}", text: calibration}
  last: {type: shift, inputs: [file], fail: "${fail}", sleep_ms: 50, dump: last.laz}
params: {tag: t, file: cal.yaml, fail: false}
"#;

fn sets(tag: &str, file: &Path, fail: bool) -> Vec<String> {
    vec![
        format!("tag={tag}"),
        format!("file={}", file.display()),
        format!("fail={fail}"),
    ]
}

#[test]
fn every_output_commits_together_or_none() {
    let dir = tempfile::tempdir().unwrap();
    let p = common::write(dir.path(), "p.yaml", PIPELINE);
    let data = dir.path().join("data");
    std::fs::create_dir(&data).unwrap();
    let out = data.join("out");
    let cal = data.join("cal.yaml");
    // A stage fails after the file stage wrote its file and the dump was written: nothing stays.
    let err = run(&p, &sets("commit-fail", &cal, true), &out)
        .err()
        .unwrap();
    assert_eq!(err.stage_id(), Some("last"));
    assert!(tree(&data).is_empty(), "left behind: {:?}", tree(&data));
    // The same run without the failure: dumps inside --out, the file, the report.
    let result = run(&p, &sets("commit-ok", &cal, false), &out).unwrap();
    assert_eq!(
        tree(&data),
        ["cal.yaml", "out/last.laz", "out/report.json", "out/src.las"]
    );
    assert_eq!(std::fs::read_to_string(&cal).unwrap(), "calibration");
    assert_eq!(
        result.records[0].dump.as_ref().unwrap().path,
        out.join("src.las")
    );
    // A failed rerun leaves the previous run's files as they were.
    std::fs::write(&cal, "previous").unwrap();
    run(&p, &sets("commit-fail2", &cal, true), &out)
        .err()
        .unwrap();
    assert_eq!(std::fs::read_to_string(&cal).unwrap(), "previous");
    assert_eq!(tree(&data).len(), 4, "{:?}", tree(&data));
}

#[test]
fn output_locations_are_checked_before_any_stage_runs() {
    let dir = tempfile::tempdir().unwrap();
    let p = common::write(dir.path(), "p.yaml", PIPELINE);
    let file = dir.path().join("a-file");
    std::fs::write(&file, "x").unwrap();
    let report_dir = dir.path().join("out2");
    std::fs::create_dir_all(report_dir.join("report.json")).unwrap();
    let cal_dir = dir.path().join("cal-is-a-dir");
    std::fs::create_dir(&cal_dir).unwrap();
    let ok_cal = dir.path().join("cal.yaml");
    let cases: Vec<(&str, PathBuf, PathBuf, &str)> = vec![
        (
            "under-file",
            file.join("out"),
            ok_cal.clone(),
            "is a file, not a directory",
        ),
        (
            "out-is-file",
            file.clone(),
            ok_cal.clone(),
            "is a file, not a directory",
        ),
        (
            "report-dir",
            report_dir.clone(),
            ok_cal.clone(),
            "is a directory",
        ),
        (
            "stage-file-dir",
            dir.path().join("out3"),
            cal_dir.clone(),
            "is a directory",
        ),
        (
            "twice",
            dir.path().join("out4"),
            dir.path().join("out4/src.las"),
            "written twice",
        ),
    ];
    for (tag, out, cal, expect) in cases {
        let before = tree(dir.path());
        let err = run(&p, &sets(tag, &cal, false), &out).err().unwrap();
        let text = err.to_string();
        assert!(matches!(err, RunError::OutputCheck(_)), "{tag}: {text}");
        assert!(text.contains(expect), "{tag}: {text}");
        assert_eq!(common::runs(tag), 0, "{tag}: no stage ran");
        assert_eq!(tree(dir.path()), before, "{tag}: nothing written");
    }
    // A directory the user cannot write to (only testable when not root: root writes anyway).
    let ro = dir.path().join("read-only");
    std::fs::create_dir(&ro).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&ro, std::fs::Permissions::from_mode(0o555)).unwrap();
    if std::fs::write(ro.join("probe"), "x").is_err() {
        let err = run(&p, &sets("read-only", &ok_cal, false), &ro.join("out"))
            .err()
            .unwrap();
        assert!(err.to_string().contains("cannot write in"), "{err}");
        assert_eq!(common::runs("read-only"), 0);
    } else {
        let _ = std::fs::remove_file(ro.join("probe"));
        eprintln!("SKIPPED the read-only case: running as root, which may write anywhere");
    }
    std::fs::set_permissions(&ro, std::fs::Permissions::from_mode(0o755)).unwrap();
}

/// A small tmpfs mounted for the test, unmounted when dropped (needs root and mount rights).
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(dir: &Path, size: &str) -> Option<Tmpfs> {
        std::fs::create_dir_all(dir).ok()?;
        let ok = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir)
            .stderr(std::process::Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        ok.then(|| Tmpfs(dir.to_path_buf()))
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg(&self.0).status();
    }
}

#[test]
fn a_full_disk_is_an_error_naming_the_file_and_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let Some(disk) = Tmpfs::mount(&dir.path().join("small"), "8k") else {
        // CI may forbid mounts: las.rs's fault-injecting sink test covers the writer there.
        eprintln!(
            "SKIPPED: cannot mount a tmpfs here (the fault-injecting writer tests still run)"
        );
        return;
    };
    let p = common::write(
        dir.path(),
        "p.yaml",
        "stages:\n  src: {type: make_points, n: 400000, dump: big.las}\n",
    );
    let plan = Pipeline::load(&p, &[])
        .unwrap()
        .plan(&common::registry())
        .unwrap();
    for name in ["big.las", "big.laz"] {
        let mut plan_sets = vec![];
        plan_sets.push(format!("src.dump={name}"));
        let plan = Pipeline::load(&p, &plan_sets)
            .unwrap()
            .plan(&common::registry())
            .unwrap();
        let err = plan
            .run(&RunOptions {
                out_dir: Some(disk.0.clone()),
                progress: false,
                threads: Some(2),
            })
            .err()
            .unwrap_or_else(|| panic!("{name}: the disk is full"));
        let text = err.to_string();
        assert!(
            text.contains(name) && text.contains("No space left"),
            "{text}"
        );
        assert!(tree(&disk.0).is_empty(), "left behind: {:?}", tree(&disk.0));
    }
    drop(plan);
}
