//! `bedscan record` against `bedscan emulate`, as processes on 127.0.0.1 (free ports): the
//! recording holds the served telegrams byte for byte and processes like the original;
//! Ctrl-C keeps what was recorded; a failure writes nothing.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::Duration;

fn bedscan() -> Command {
    Command::new(env!("CARGO_BIN_EXE_bedscan"))
}

/// A simulated 0.3 s sweep of the paper's lab (8 telegrams of 1081 beams) with its encoder log.
fn simulate(dir: &Path, dialect: &str) -> PathBuf {
    let scene =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../pipelines/scenes/paper-lab-foam-bed.yaml");
    let mut text = std::fs::read_to_string(scene)
        .unwrap()
        .replace("end_angle_deg: 180.0", "duration_s: 0.3");
    text = text.replace("  dialect: cola-b\n", &format!("  dialect: {dialect}\n"));
    std::fs::write(dir.join("scene.yaml"), text).unwrap();
    let out = dir.join("sim");
    let run = bedscan()
        .args(["simulate", "scene.yaml", "--out", "sim"])
        .current_dir(dir)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    out
}

/// Starts `bedscan emulate` on a free port; returns the process and its address.
fn emulate(capture: &Path, extra: &[&str]) -> (Child, String) {
    let mut child = bedscan()
        .arg("emulate")
        .arg(capture)
        .args(["--listen", "127.0.0.1:0"])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    BufReader::new(child.stdout.as_mut().unwrap())
        .read_line(&mut first)
        .unwrap();
    let addr = first
        .trim()
        .strip_prefix("listening on ")
        .unwrap_or_else(|| panic!("first line: {first:?}"))
        .to_string();
    (child, addr)
}

/// Ctrl-C for a child process.
fn interrupt(child: &Child) {
    send(child, libc::SIGINT);
}

/// The scan telegrams of a stream, each frame's exact bytes.
fn scan_frames(bytes: &[u8]) -> Vec<Vec<u8>> {
    bedscan_scanner::stream::split_all(bytes)
        .into_iter()
        .filter(|p| {
            matches!(&p.kind, bedscan_scanner::FrameKind::Telegram { name, command_type, .. }
                if name == "LMDscandata" && command_type == "sSN")
        })
        .map(|p| p.bytes)
        .collect()
}

/// bedscan's hidden temporary files in `dir` (`.NAME.bedscan-PID-START.XXXX.tmp`).
fn leftovers(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.') && n.contains(".bedscan-") && n.ends_with(".tmp"))
        .collect()
}

/// Sends `signal` to a child process.
fn send(child: &Child, signal: libc::c_int) {
    // SAFETY: kill(2) with a pid this test spawned and has not yet waited for.
    let r = unsafe { libc::kill(child.id() as libc::pid_t, signal) };
    assert_eq!(r, 0, "kill: {}", std::io::Error::last_os_error());
}

/// Starts `bedscan record` into `out` and waits until its temporary file exists.
fn start_recording(dir: &Path, addr: &str, out: &Path, extra: &[&str]) -> Child {
    let rec = bedscan()
        .args(["record", "--scanner", addr, "--out"])
        .arg(out)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut waited = 0;
    while leftovers(dir).is_empty() && waited < 200 {
        std::thread::sleep(Duration::from_millis(50));
        waited += 1;
    }
    assert!(!leftovers(dir).is_empty(), "the recording did not start");
    rec
}

fn inspect(dir: &Path, capture: &Path, encoder: &Path, name: &str) -> bedscan_pipeline::PointCloud {
    let pipeline = Path::new(env!("CARGO_MANIFEST_DIR")).join("../pipelines/inspect.yaml");
    let las = dir.join(format!("{name}.las"));
    let run = bedscan()
        .arg("run")
        .arg(pipeline)
        .args(["--set", &format!("capture={}", capture.display())])
        .args(["--set", &format!("encoder={}", encoder.display())])
        .args(["--set", &format!("out_las={}", las.display())])
        .args([
            "--out",
            &dir.join(format!("report-{name}")).display().to_string(),
        ])
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    bedscan_pipeline::las::read_las(&las).unwrap()
}

#[test]
fn a_recording_of_the_emulator_holds_the_served_telegrams_and_processes_the_same() {
    for dialect in ["cola-a", "cola-b"] {
        let dir = tempfile::tempdir().unwrap();
        let sim = simulate(dir.path(), dialect);
        let original = std::fs::read(sim.join("capture.cola")).unwrap();
        let scans = scan_frames(&original);
        let (mut emu, addr) = emulate(&sim.join("capture.cola"), &["--speed", "20"]);
        let out = dir.path().join("rec/bay.cola");
        let run: Output = bedscan()
            .args(["record", "--scanner", &addr, "--out"])
            .arg(&out)
            .args(["--telegrams", &scans.len().to_string(), "--no-encoder"])
            .output()
            .unwrap();
        interrupt(&emu);
        let status = emu.wait().unwrap();
        assert!(status.success(), "emulate exits 0 on Ctrl-C");
        let stdout = String::from_utf8_lossy(&run.stdout);
        assert!(
            run.status.success(),
            "{dialect}: {stdout}{}",
            String::from_utf8_lossy(&run.stderr)
        );
        assert!(
            stdout.contains(&format!("recorded {} scan telegrams", scans.len())),
            "{stdout}"
        );
        let recorded = std::fs::read(&out).unwrap();
        assert_eq!(
            scan_frames(&recorded),
            scans,
            "{dialect}: byte-identical scan telegrams"
        );
        // The start-up answers are in the file, before the scans.
        let decoded = bedscan_sick::decode_stream(&recorded).unwrap();
        assert!(decoded
            .stats
            .telegrams_by_name
            .contains_key("sAN SetAccessMode"));
        assert!(leftovers(out.parent().unwrap()).is_empty());
        // `bedscan run` on the recording gives the cloud of the original.
        let a = inspect(
            dir.path(),
            &sim.join("capture.cola"),
            &sim.join("encoder.csv"),
            "original",
        );
        let b = inspect(dir.path(), &out, &sim.join("encoder.csv"), "recorded");
        assert_eq!(a.len(), b.len());
        assert_eq!(a.x, b.x);
        assert_eq!(a.y, b.y);
        assert_eq!(a.z, b.z);
    }
}

#[test]
fn ctrl_c_ends_a_recording_cleanly_and_keeps_it() {
    let dir = tempfile::tempdir().unwrap();
    let sim = simulate(dir.path(), "cola-b");
    let (mut emu, addr) = emulate(&sim.join("capture.cola"), &["--loop"]);
    let out = dir.path().join("live.cola");
    // SIGHUP (the terminal closed) is a clean stop like Ctrl-C.
    let rec = start_recording(dir.path(), &addr, &out, &[]);
    std::thread::sleep(Duration::from_millis(400));
    send(&rec, libc::SIGHUP);
    let run = rec.wait_with_output().unwrap();
    interrupt(&emu);
    emu.wait().unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(stdout.contains("(interrupted)"), "{stdout}");
    let capture = bedscan_sick::decode_stream(&std::fs::read(&out).unwrap()).unwrap();
    assert!(capture.scans.len() >= 5, "{} scans", capture.scans.len());
    // It unsubscribed: the emulator's answer to `sEN LMDscandata 0` closes the file.
    assert!(capture.stats.telegrams_by_name["sEA LMDscandata"] >= 2);
    assert!(leftovers(dir.path()).is_empty());
}

#[test]
fn a_second_ctrl_c_ends_a_hanging_stop_at_once_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let sim = simulate(dir.path(), "cola-b");
    // The scanner never answers LMCstopmeas: the clean stop waits for it for a minute.
    let (mut emu, addr) = emulate(
        &sim.join("capture.cola"),
        &["--loop", "--ignore", "LMCstopmeas"],
    );
    let out = dir.path().join("live.cola");
    let mut rec = start_recording(dir.path(), &addr, &out, &["--answer-timeout-s", "60"]);
    std::thread::sleep(Duration::from_millis(300));
    interrupt(&rec);
    std::thread::sleep(Duration::from_millis(300));
    interrupt(&rec);
    let mut waited = 0;
    let status = loop {
        if let Some(status) = rec.try_wait().unwrap() {
            break status;
        }
        assert!(
            waited < 200,
            "record still runs 10 s after the second Ctrl-C"
        );
        std::thread::sleep(Duration::from_millis(50));
        waited += 1;
    };
    interrupt(&emu);
    emu.wait().unwrap();
    use std::os::unix::process::ExitStatusExt;
    assert_eq!(status.signal(), Some(libc::SIGINT), "{status}");
    assert!(!out.exists());
    assert!(
        leftovers(dir.path()).is_empty(),
        "{:?}",
        leftovers(dir.path())
    );
}

#[test]
fn a_lost_connection_writes_nothing_unless_asked() {
    let dir = tempfile::tempdir().unwrap();
    let sim = simulate(dir.path(), "cola-a");
    let (mut emu, addr) = emulate(
        &sim.join("capture.cola"),
        &["--speed", "50", "--close-after", "3"],
    );
    let out = dir.path().join("lost.cola");
    let run = bedscan()
        .args(["record", "--scanner", &addr, "--out"])
        .arg(&out)
        .args(["--telegrams", "8"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("connection to the scanner was lost"),
        "{stderr}"
    );
    assert!(stderr.contains("nothing written"), "{stderr}");
    assert!(!out.exists());
    assert!(leftovers(dir.path()).is_empty());
    let run = bedscan()
        .args(["record", "--scanner", &addr, "--out"])
        .arg(&out)
        .args(["--telegrams", "8", "--keep-partial"])
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(1));
    let capture = bedscan_sick::decode_stream(&std::fs::read(&out).unwrap()).unwrap();
    assert_eq!(capture.scans.len(), 3);
    interrupt(&emu);
    emu.wait().unwrap();
}

#[test]
fn bad_input_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("empty.cola"),
        b"\x02sRA SCdevicestate 1\x03",
    )
    .unwrap();
    let run = bedscan()
        .args(["emulate", "empty.cola"])
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains("empty.cola") && stderr.contains("no LMDscandata"),
        "{stderr}"
    );
    // Nobody listens on a port just freed.
    let free = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap();
    let run = bedscan()
        .args(["record", "--scanner", &free.to_string(), "--out", "x.cola"])
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&run.stderr).contains("cannot reach the scanner"));
    assert!(!dir.path().join("x.cola").exists());
    assert!(leftovers(dir.path()).is_empty());
    let run = bedscan()
        .args([
            "record",
            "--scanner",
            "h",
            "--out",
            "x.cola",
            "--password-hash",
            "xyz",
        ])
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(2));
}

#[test]
fn until_alpha_needs_the_encoder_block_and_stops_at_the_angle() {
    let dir = tempfile::tempdir().unwrap();
    // The paper's lab scene has its angle in an encoder log, not in the telegrams.
    let sim = simulate(dir.path(), "cola-b");
    let (mut emu, addr) = emulate(&sim.join("capture.cola"), &["--speed", "50", "--loop"]);
    let out = dir.path().join("alpha.cola");
    let run = bedscan()
        .args(["record", "--scanner", &addr, "--out"])
        .arg(&out)
        .args(["--until-alpha-deg", "10", "--ticks-per-rev", "36000"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("encoder block"), "{stderr}");
    assert!(!out.exists());
    interrupt(&emu);
    emu.wait().unwrap();
    // The bay scenes carry the platform angle in the encoder block (144000 ticks per turn).
    let scene =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../pipelines/scenes/bay-light-truck.yaml");
    let text = std::fs::read_to_string(scene)
        .unwrap()
        .replace("end_angle_deg: 90.0", "duration_s: 1.0");
    std::fs::write(dir.path().join("bay.yaml"), &text).unwrap();
    let run = bedscan()
        .args(["simulate", "bay.yaml", "--out", "bay"])
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let ticks = text
        .split("ticks_per_rev:")
        .nth(1)
        .and_then(|t| t.split([',', '}']).next())
        .map(|t| t.trim().to_string())
        .unwrap();
    let (mut emu, addr) = emulate(&dir.path().join("bay/capture.cola"), &["--speed", "2"]);
    let run = bedscan()
        .args(["record", "--scanner", &addr, "--out"])
        .arg(&out)
        .args(["--until-alpha-deg", "2", "--ticks-per-rev", &ticks])
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    interrupt(&emu);
    emu.wait().unwrap();
    let capture = bedscan_sick::decode_stream(&std::fs::read(&out).unwrap()).unwrap();
    let tpr: f64 = ticks.parse().unwrap();
    let first = capture.scans.first().unwrap().encoder_ticks.unwrap();
    let last = capture.scans.last().unwrap().encoder_ticks.unwrap();
    let turned = (last - first) as f64 / tpr * 360.0;
    // It stopped at the first telegram at or past 2 degrees; the file also keeps the few that
    // arrived while the unsubscribe was on its way (12 deg/s at speed 2: 0.5 deg per 20 ms).
    assert!(turned.abs() >= 2.0 && turned.abs() < 3.5, "{turned} deg");
}
