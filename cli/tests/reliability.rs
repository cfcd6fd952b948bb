//! The binary under hostile conditions: a closed stdout, signals, oversized and non-regular
//! inputs, every shipped pipeline as shipped, and reports that do not depend on threads.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_bedscan"))
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn bedscan(args: &[&str], cwd: &Path) -> (i32, String, String) {
    outcome(bin().args(args).current_dir(cwd))
}

/// Runs `command` to its end: exit code, stdout, stderr.
fn outcome(command: &mut Command) -> (i32, String, String) {
    let out = command.output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// `bedscan run pipelines/inspect.yaml` on `capture` from a standing scanner (rate 0, as
/// docs/angle-source.md says for one), in `cwd`; the caller adds `--out` and the rest.
fn inspect_standing(capture: &Path, cwd: &Path) -> Command {
    let mut command = bin();
    command
        .arg("run")
        .arg(repo().join("pipelines/inspect.yaml"))
        .arg("--set")
        .arg(format!("capture={}", capture.display()))
        .args(["--set", "angle_source=rate", "--set", "rate_deg_s=0"])
        .current_dir(cwd);
    command
}

/// Waits for a child at most `limit`; kills it (and fails) past that.
fn wait_bounded(
    child: &mut std::process::Child,
    limit: Duration,
    what: &str,
) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            panic!("{what}: still running after {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_closed_stdout_ends_the_program_quietly() {
    let dir = tempfile::tempdir().unwrap();
    for args in [
        vec!["stages"],
        vec!["graph", "pipelines/trucks/light.yaml"],
        vec!["validate", "pipelines/inspect.yaml"],
    ] {
        let mut child = bin()
            .args(&args)
            .current_dir(repo())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        drop(child.stdout.take()); // the reader is gone before the first line
        let mut stderr = String::new();
        child
            .stderr
            .take()
            .unwrap()
            .read_to_string(&mut stderr)
            .unwrap();
        let status = wait_bounded(&mut child, Duration::from_secs(60), "closed stdout");
        assert_eq!(status.code(), Some(0), "{args:?}: {stderr}");
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
    }
    drop(dir);
}

/// A capture of `scans` LMS1xx telegrams (541 beams each, 25 Hz) for a standing scanner.
fn capture(dir: &Path, scans: u16) -> PathBuf {
    let mut bytes = vec![];
    for k in 0..scans {
        let mut s = bedscan_sick::ScanData::lms1xx_template();
        s.scan_counter = k;
        s.telegram_counter = k;
        s.time_since_startup_us = 1_000_000 + 40_000 * k as u32;
        let ranges = (0..541)
            .map(|i| 3000 + ((i * 37 + k as u32 * 11) % 500) as u16)
            .collect();
        s.channels_16bit = vec![bedscan_sick::Channel::new("DIST1", -450000, 5000, ranges)];
        bedscan_sick::encode_scan_into(&s, bedscan_sick::Dialect::ColaB, &mut bytes).unwrap();
    }
    let p = dir.join("capture.cola");
    std::fs::write(&p, bytes).unwrap();
    p
}

fn temp_files(dir: &Path) -> Vec<String> {
    let mut found = vec![];
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.file_name().unwrap().to_string_lossy().ends_with(".tmp") {
                found.push(p.display().to_string());
            }
        }
    }
    found
}

#[test]
fn sigint_and_sigterm_remove_the_runs_temporary_files() {
    let dir = tempfile::tempdir().unwrap();
    let cap = capture(dir.path(), 3000); // 1.6 M points: the dump takes a while
    for (signal, name) in [(libc::SIGINT, "int"), (libc::SIGTERM, "term")] {
        let out = dir.path().join(format!("out-{name}"));
        // A stale temp file of a dead run in the output directory is removed too.
        std::fs::create_dir_all(&out).unwrap();
        let stale = out.join(".inspect.las.bedscan-999999999-1.AbC.tmp");
        std::fs::write(&stale, b"left by a killed run").unwrap();
        let mut child = inspect_standing(&cap, &repo())
            .args(["--set", "out_las=inspect.laz", "--out"])
            .arg(&out)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // Wait until the dump is being written (its temp file exists), then interrupt.
        let t0 = Instant::now();
        let own = loop {
            let own: Vec<String> = temp_files(&out)
                .into_iter()
                .filter(|f| !f.contains("999999999"))
                .collect();
            if !own.is_empty() || t0.elapsed() > Duration::from_secs(120) {
                break own;
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        assert!(!own.is_empty(), "{name}: the run never staged its dump");
        assert!(
            !stale.exists(),
            "{name}: the stale temp file of a dead run is removed"
        );
        unsafe { libc::kill(child.id() as i32, signal) };
        let status = wait_bounded(&mut child, Duration::from_secs(60), name);
        use std::os::unix::process::ExitStatusExt;
        assert!(
            status.signal() == Some(signal) || status.code() == Some(128 + signal),
            "{name}: {status:?}"
        );
        assert!(
            temp_files(&out).is_empty(),
            "{name}: left {:?}",
            temp_files(&out)
        );
        assert!(!out.join("report.json").exists() && !out.join("inspect.laz").exists());
    }
}

#[test]
fn oversized_and_non_regular_inputs_are_refused_with_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    // An alias bomb: each level doubles the one before.
    let mut bomb = String::from("a0: &a0 [x, x, x, x, x, x, x, x]\n");
    for k in 1..40 {
        bomb += &format!(
            "a{k}: &a{k} [*a{}, *a{}, *a{}, *a{}]\n",
            k - 1,
            k - 1,
            k - 1,
            k - 1
        );
    }
    std::fs::write(dir.path().join("bomb.yaml"), bomb).unwrap();
    let (code, _, stderr) = bedscan(&["validate", "bomb.yaml"], dir.path());
    assert_eq!(code, 2, "{stderr}");
    assert!(
        stderr.contains("bomb.yaml:") && stderr.contains("more than 1000000 values"),
        "{stderr}"
    );
    // A pipeline file that is a directory, a character device.
    let (code, _, stderr) = bedscan(&["validate", "/dev/zero"], dir.path());
    assert_eq!(code, 2);
    assert!(stderr.contains("character device"), "{stderr}");
    // A capture that never ends, and one that would block forever.
    let (code, _, stderr) =
        outcome(inspect_standing(Path::new("/dev/zero"), dir.path()).args(["--out", "o"]));
    assert_eq!(code, 1, "{stderr}");
    assert!(
        stderr.contains("/dev/zero") && stderr.contains("character device"),
        "{stderr}"
    );
    let fifo = dir.path().join("fifo.cola");
    if Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .is_ok_and(|s| s.success())
    {
        let mut child = inspect_standing(&fifo, dir.path())
            .args(["--out", "o"])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let status = wait_bounded(&mut child, Duration::from_secs(60), "FIFO capture");
        let mut stderr = String::new();
        child
            .stderr
            .take()
            .unwrap()
            .read_to_string(&mut stderr)
            .unwrap();
        assert_eq!(status.code(), Some(1), "{stderr}");
        assert!(stderr.contains("FIFO"), "{stderr}");
    } else {
        eprintln!("SKIPPED the FIFO case: mkfifo is not available");
    }
}

#[test]
fn a_pipeline_of_16k_stages_validates() {
    // Linear in the stages (was quadratic: 11 s for 16k); no time limit here (CI machines
    // vary), the number is in the notes.
    let dir = tempfile::tempdir().unwrap();
    let mut text = String::from("stages:\n  s0: {type: read_las, file: in.las}\n");
    for k in 1..16_384 {
        text += &format!(
            "  s{k}: {{type: crop, inputs: [s{}], min: [-1, -1, -1], max: [1, 1, 1]}}\n",
            k - 1
        );
    }
    text += "  last: {type: crop, inputs: [s16383], min: [-1, -1, -1], max: [1, 1, 1], dump: last.las}\n";
    std::fs::write(dir.path().join("big.yaml"), text).unwrap();
    std::fs::write(dir.path().join("in.las"), b"").unwrap();
    let t0 = Instant::now();
    let (code, stdout, stderr) = bedscan(&["validate", "big.yaml"], dir.path());
    eprintln!(
        "16,385 stages validated in {:.2} s",
        t0.elapsed().as_secs_f64()
    );
    assert_eq!(code, 0, "{stdout}{stderr}");
    assert!(stdout.contains("ok (16385 stages)"), "{stdout}");
}

#[test]
fn every_shipped_pipeline_validates_as_shipped() {
    let bands = bedscan_plugin_path();
    for dir in ["pipelines", "pipelines/trucks", "pipelines/bench"] {
        for entry in std::fs::read_dir(repo().join(dir)).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_none_or(|e| e != "yaml") {
                continue;
            }
            let mut cmd = bin();
            cmd.arg("validate").arg(&path).current_dir(repo());
            if let Some(b) = &bands {
                cmd.env("BEDSCAN_PLUGIN_PATH", b);
            }
            let out = cmd.output().unwrap();
            let stderr = String::from_utf8_lossy(&out.stderr);
            if stderr.contains("no plugin named") && bands.is_none() {
                eprintln!("SKIPPED {}: the bands plugin is not built", path.display());
                continue;
            }
            assert_eq!(out.status.code(), Some(0), "{}: {stderr}", path.display());
            // What is left to the run is said, with the params to set.
            if stderr.contains("a run needs this") {
                assert!(stderr.contains("--set angle_source=..."), "{stderr}");
            }
        }
    }
}

/// The directory of the built bands plugin, if it is built.
fn bedscan_plugin_path() -> Option<PathBuf> {
    let exe = PathBuf::from(env!("CARGO_BIN_EXE_bedscan"));
    let dir = exe.parent()?.to_path_buf();
    dir.join("libbedscan_bands.so").exists().then_some(dir)
}

#[test]
fn a_missing_angle_source_names_the_params_to_set() {
    let dir = tempfile::tempdir().unwrap();
    let cap = capture(dir.path(), 5);
    let (code, _, stderr) = bedscan(
        &[
            "run",
            &repo().join("pipelines/inspect.yaml").display().to_string(),
            "--set",
            &format!("capture={}", cap.display()),
            "--out",
            "o",
        ],
        dir.path(),
    );
    assert_eq!(code, 2, "{stderr}");
    for want in [
        "no platform angle source",
        "--set angle_source=...",
        "--set encoder=... (option `encoder_log`)",
        "--set rate_deg_s=...",
        "docs/angle-source.md",
    ] {
        assert!(stderr.contains(want), "{want}: {stderr}");
    }
    // A standing scanner, as the docs say: rate 0.
    let (code, _, stderr) = outcome(inspect_standing(&cap, dir.path()).args(["--out", "o"]));
    assert_eq!(code, 0, "{stderr}");
    assert!(
        dir.path().join("o/inspect.las").exists(),
        "the LAS is inside --out"
    );
}

/// report.json without the fields that are times of this run.
fn figures(report: &Path) -> String {
    fn strip(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(m) => {
                for k in ["start_s", "end_s", "wall_s", "started_unix_s", "threads"] {
                    m.remove(k);
                }
                m.values_mut().for_each(strip);
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(strip),
            _ => {}
        }
    }
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(report).unwrap()).unwrap();
    strip(&mut v);
    serde_json::to_string_pretty(&v).unwrap()
}

#[test]
fn reports_are_byte_identical_at_one_and_two_threads() {
    let dir = tempfile::tempdir().unwrap();
    // The demo (sped up): calibration and truck run through their pipelines.
    // Both into the same --out, so that the paths in the reports are the same too.
    let run = |threads: &str| {
        let (code, stdout, stderr) = bedscan(
            &[
                "demo",
                "--speedup",
                "4",
                "--threads",
                threads,
                "--out",
                "demo",
            ],
            dir.path(),
        );
        assert_eq!(code, 0, "{stdout}{stderr}");
        ["calibration/report.json", "truck/report.json"]
            .map(|report| figures(&dir.path().join("demo").join(report)))
    };
    let (one, two) = (run("1"), run("2"));
    for (report, (one, two)) in ["calibration", "truck"].iter().zip(one.iter().zip(&two)) {
        assert!(one == two, "{report} differs between 1 and 2 threads");
    }
}
