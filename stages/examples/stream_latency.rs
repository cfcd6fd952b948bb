//! The latency from a sweep's last byte to its report, batch against streaming.
//!
//! ```sh
//! cargo run --release -p bedscan-stages --example stream_latency -- \
//!     SCENE PIPELINE RUNS [--set KEY=VALUE ...]
//! ```
//!
//! SCENE is simulated into a temporary folder (as `bedscan simulate` does); the pipeline
//! gets `capture` (the sweep) and `calibration` (the simulator's exact scanner pose and range
//! bias, so that no calibration sweep is needed: the latency does not depend on it), then
//! the `--set`s. Each of `RUNS` rounds times, one right after the other:
//! - **batch**: `Plan::run` on the complete file (what a station does when the last byte is
//!   written), from its start to its return, report.json written;
//! - **streaming**: `Plan::start_streaming`, every frame pushed on its own as a scanner
//!   sends them (back to back: a push returns when its work is done, so when the last push
//!   starts nothing else is pending, as when telegrams arrive 40 ms apart), then `finish`;
//!   the latency is from the start of the last push (its bytes have just arrived) to the
//!   return of `finish`, report.json written.
//!
//! Both runs' measurements and reports (timings and the `streaming` record aside) are
//! compared, and the process fails if they differ. Printed: each round's two latencies, the
//! CPU time of the process over the round, where the streaming latency goes (the last push,
//! completing the streamed stages, each stage the executor runs after them, writing
//! report.json and the dumps), and the medians.

use std::path::{Path, PathBuf};
use std::time::Instant;

use bedscan_pipeline::calibration::Calibration;
use bedscan_pipeline::config::Pipeline;
use bedscan_pipeline::exec::{RunOptions, RunResult};
use bedscan_pipeline::stream::report_without_timings as stable;

fn main() {
    if let Err(e) = run() {
        eprintln!("stream_latency: {e}");
        std::process::exit(1);
    }
}

/// User + system CPU seconds of this process (all threads), from `/proc/self/stat`.
fn cpu_s() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // The fields after the command name (in parentheses, which may hold spaces).
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    // utime and stime are fields 14 and 15 of stat(5): 11 and 12 after the name and state.
    (ticks(11) + ticks(12)) / 100.0
}

/// The capture's frames: what precedes the first scan telegram, then one telegram each.
fn frames(bytes: &[u8]) -> Result<Vec<&[u8]>, String> {
    let options = bedscan_sick::DecodeOptions {
        on_error: bedscan_sick::OnError::Skip,
        max_drop_fraction: 1.0,
    };
    let cap = bedscan_sick::decode_bytes(bytes, &options).map_err(|e| e.to_string())?;
    let mut starts: Vec<usize> = cap.scans.iter().map(|s| s.byte_offset as usize).collect();
    starts.insert(0, 0);
    starts.push(bytes.len());
    starts.dedup();
    Ok(starts.windows(2).map(|w| &bytes[w[0]..w[1]]).collect())
}

/// Simulates `scene` into `dir`: the capture and a calibration of the simulator's truth.
fn simulate(scene: &Path, dir: &Path) -> Result<(PathBuf, PathBuf), String> {
    let scene = bedscan_sim::Scene::load(scene).map_err(|e| e.to_string())?;
    let sim = bedscan_sim::simulate(&scene).map_err(|e| e.to_string())?;
    sim.write_dir(dir).map_err(|e| e.to_string())?;
    let m = bedscan_pipeline::calibration::from_rows(&sim.truth.world_from_rotation);
    let mut cal = Calibration::from_world_from_rotation(m);
    cal.range_offset_m = scene.range.bias_m;
    let calibration = dir.join("calibration.yaml");
    cal.save(&calibration).map_err(|e| e.to_string())?;
    Ok((dir.join("capture.cola"), calibration))
}

/// Where a streaming run's time after the last byte goes, in ms: the last push, completing
/// the streamed stages, then each executor stage's wall (its record's `wall_s`; stages that
/// run side by side overlap) and what the executor spends outside the stages (handing
/// over, the dumps' and report.json's commit).
fn breakdown(report: &serde_json::Value, last_push_ms: f64) -> Vec<(String, f64)> {
    let ms = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN) * 1e3;
    let mut parts = vec![
        ("last push".to_string(), last_push_ms),
        (
            "finish streamed".to_string(),
            ms(&report["streaming"]["finish_streamed_s"]),
        ),
    ];
    let stages = report["stages"].as_array().cloned().unwrap_or_default();
    let mut last_end = 0.0f64;
    for s in &stages {
        let id = s["id"].as_str().unwrap_or("?");
        parts.push((id.to_string(), ms(&s["wall_s"])));
        last_end = last_end.max(ms(&s["end_s"]));
    }
    parts.push((
        "after the stages (report, commit)".to_string(),
        ms(&report["wall_s"]) - last_end,
    ));
    parts
}

/// The run's final measurement without its quality block, and a digest of all of it (the
/// quality block holds every surface's fit): two builds that give the same digest measured
/// the same to the bit.
fn print_measurement(report: &serde_json::Value) {
    let last = report["stages"]
        .as_array()
        .into_iter()
        .flatten()
        .rfind(|s| s.get("measurement").is_some_and(|m| !m.is_null()));
    let Some(stage) = last else {
        return;
    };
    let full = stage["measurement"].to_string();
    // FNV-1a, 64 bits: a digest to compare by eye, not a security matter.
    let digest = full.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    });
    let mut brief = stage["measurement"].clone();
    if let Some(map) = brief.as_object_mut() {
        map.remove("quality");
    }
    println!(
        "measurement of `{}` (digest {digest:016x} with its quality block): {brief}",
        stage["id"].as_str().unwrap_or("?")
    );
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn run() -> Result<(), String> {
    let mut args = std::env::args().skip(1);
    let usage = "usage: stream_latency SCENE PIPELINE RUNS [--set KEY=VALUE ...]";
    let scene = PathBuf::from(args.next().ok_or(usage)?);
    let pipeline = PathBuf::from(args.next().ok_or(usage)?);
    let runs: usize = args
        .next()
        .ok_or(usage)?
        .parse()
        .map_err(|e| format!("RUNS: {e}"))?;
    let out = tempfile::tempdir().map_err(|e| e.to_string())?;
    let (capture, calibration) = simulate(&scene, out.path())?;
    let mut sets = vec![
        format!("capture={}", capture.display()),
        format!("calibration={}", calibration.display()),
    ];
    while let Some(a) = args.next() {
        match a.as_str() {
            "--set" => sets.push(args.next().ok_or("--set needs KEY=VALUE")?),
            other => return Err(format!("unknown argument `{other}`; {usage}")),
        }
    }
    let loaded = Pipeline::load(&pipeline, &sets).map_err(|e| e.to_string())?;
    let plan = loaded
        .plan(&bedscan_stages::builtin_registry())
        .map_err(|e| e.to_string())?;
    let bytes = std::fs::read(&capture).map_err(|e| format!("{}: {e}", capture.display()))?;
    let frames = frames(&bytes)?;
    let options = |name: &str| RunOptions {
        out_dir: Some(out.path().join(name)),
        ..Default::default()
    };
    println!(
        "pipeline {}, scene {}: {} bytes, {} frames pushed one at a time",
        pipeline.display(),
        scene.display(),
        bytes.len(),
        frames.len()
    );
    let (mut batch_ms, mut stream_ms) = (vec![], vec![]);
    let mut per_part: Vec<Vec<(String, f64)>> = vec![];
    for round in 0..runs {
        let cpu0 = cpu_s();
        let t = Instant::now();
        let batch: RunResult = plan.run(&options("batch")).map_err(|e| e.to_string())?;
        let batch_latency = t.elapsed().as_secs_f64() * 1e3;
        let cpu_batch = cpu_s() - cpu0;

        let cpu0 = cpu_s();
        let mut stream = plan
            .start_streaming(&options("stream"))
            .map_err(|e| e.to_string())?;
        let (last, rest) = frames.split_last().ok_or("an empty capture")?;
        for f in rest {
            stream.push(f).map_err(|e| e.to_string())?;
        }
        let t = Instant::now();
        stream.push(last).map_err(|e| e.to_string())?;
        let last_push_ms = t.elapsed().as_secs_f64() * 1e3;
        let streamed = stream.finish().map_err(|e| e.to_string())?;
        let stream_latency = t.elapsed().as_secs_f64() * 1e3;
        let cpu_stream = cpu_s() - cpu0;

        if stable(&batch.report) != stable(&streamed.report) {
            return Err(format!(
                "round {round}: the streamed report differs from the batch one"
            ));
        }
        let finish_streamed = streamed.report["streaming"]["finish_streamed_s"]
            .as_f64()
            .unwrap_or(f64::NAN);
        println!(
            "round {round}: batch {batch_latency:7.1} ms (CPU {:.0} ms) | streaming {stream_latency:7.1} ms \
             after the last byte (of which completing the streamed stages {:.1} ms; CPU of the whole \
             streamed run {:.0} ms) | reports identical",
            cpu_batch * 1e3,
            finish_streamed * 1e3,
            cpu_stream * 1e3
        );
        if round == 0 {
            print_measurement(&batch.report);
        }
        let parts = breakdown(&streamed.report, last_push_ms);
        println!(
            "  after the last byte: {}",
            parts
                .iter()
                .map(|(name, ms)| format!("{name} {ms:.1}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
        batch_ms.push(batch_latency);
        stream_ms.push(stream_latency);
        per_part.push(parts);
    }
    if runs > 0 {
        println!(
            "median of {runs}: batch {:.1} ms, streaming {:.1} ms from the last byte to report.json",
            median(&mut batch_ms),
            median(&mut stream_ms)
        );
        let medians: Vec<String> = (0..per_part[0].len())
            .map(|k| {
                let mut v: Vec<f64> = per_part.iter().map(|p| p[k].1).collect();
                format!("{} {:.1}", per_part[0][k].0, median(&mut v))
            })
            .collect();
        println!("median ms after the last byte: {}", medians.join(", "));
    }
    Ok(())
}
