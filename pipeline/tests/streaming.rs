//! The streaming engine with toy stages: which stages stream, errors and panics while
//! pushing and finishing, a stage that stops streaming, threads. (The real stages' exactness
//! is tested in bedscan-stages' tests/streaming.rs.)

use std::path::Path;
use std::sync::Arc;

use bedscan_pipeline::config::Pipeline;
use bedscan_pipeline::exec::{RunError, RunOptions};
use bedscan_pipeline::stream::{
    scan_rows, Delta, Feed, Finished, Revised, StreamingRun, StreamingStage,
};
use bedscan_pipeline::{
    BuildContext, Frame, Input, Need, Output, PointCloud, PortType, Ports, Registry, RunContext,
    ScanInfo, ScanTable, Stage, StageError,
};
use schemars::JsonSchema;
use serde::Deserialize;

/// One number per line: a point at x = the number, one scan per line. `panic` panics, `bad`
/// is an error (in `run` and while streaming alike).
#[derive(Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
struct LinesConfig {
    /// The file `run` reads.
    file: String,
    /// Panic when finishing a stream.
    #[serde(default)]
    panic_at_finish: bool,
}

struct Lines(LinesConfig);

fn parse(text: &str) -> Result<Vec<f32>, StageError> {
    text.lines()
        .map(|l| match l.trim() {
            "panic" => panic!("a line says panic"),
            l => l
                .parse::<f32>()
                .map_err(|_| StageError::failed(format!("{l:?} is not a number"))),
        })
        .collect()
}

fn cloud_of(xs: &[f32], first: u32) -> PointCloud {
    let mut c = PointCloud::from_xyz(
        Frame::Lidar,
        xs.to_vec(),
        vec![0.0; xs.len()],
        vec![0.0; xs.len()],
    );
    c.scan_index = Some((first..first + xs.len() as u32).collect::<Vec<_>>().into());
    c
}

fn table_of(xs: &[f32], first: u32) -> Vec<ScanInfo> {
    (0..xs.len() as u32)
        .map(|k| ScanInfo {
            telegram_index: (first + k) as u64,
            byte_offset: 0,
            time_s: (first + k) as f64,
            beam_dt_s: 0.0,
            encoder_ticks: None,
            layer: 0,
            elevation_deg: 0.0,
        })
        .collect()
}

fn lines_output(xs: &[f32]) -> Output {
    let mut out =
        Output::cloud(cloud_of(xs, 0)).with_summary(serde_json::json!({ "lines": xs.len() }));
    out.scans = Some(Arc::new(ScanTable {
        scans: table_of(xs, 0),
        median_period_s: None,
    }));
    out
}

impl Stage for Lines {
    type Config = LinesConfig;
    const TYPE: &'static str = "lines";
    const SUMMARY: &'static str = "numbers, one per line";
    fn new(c: LinesConfig, _: &BuildContext) -> Result<Self, StageError> {
        Ok(Lines(c))
    }
    fn ports(&self) -> Ports {
        Ports::source(&[PortType::Cloud])
    }
    fn run(&self, _: &Input, _: &RunContext) -> Result<Output, StageError> {
        let text =
            std::fs::read_to_string(&self.0.file).map_err(|e| StageError::file(&self.0.file, e))?;
        Ok(lines_output(&parse(&text)?))
    }
    fn streaming(self: Arc<Self>, _: &RunContext) -> Option<Box<dyn StreamingStage>> {
        Some(Box::new(LinesStream {
            stage: self,
            text: String::new(),
            done: 0,
        }))
    }
}

struct LinesStream {
    stage: Arc<Lines>,
    text: String,
    /// Lines turned into scans.
    done: usize,
}

impl StreamingStage for LinesStream {
    fn push(&mut self, feed: Feed<'_>) -> Result<Delta, StageError> {
        let Feed::Bytes(b) = feed else { unreachable!() };
        self.text.push_str(std::str::from_utf8(b).unwrap());
        let complete = self.text.rfind('\n').map_or("", |i| &self.text[..i + 1]);
        let xs = parse(complete)?;
        let new = &xs[self.done..];
        let first = self.done as u32;
        self.done = xs.len();
        Ok(Delta {
            row_scans: first..xs.len() as u32,
            rows: (!new.is_empty()).then(|| Arc::new(cloud_of(new, first))),
            scans: table_of(new, first),
        })
    }
    fn finish(self: Box<Self>, _: &Input, _: &Revised) -> Result<Finished, StageError> {
        if self.stage.0.panic_at_finish {
            panic!("finishing went wrong");
        }
        Ok(Finished {
            output: lines_output(&parse(&self.text)?),
            revised: Revised::None,
        })
    }
}

/// Doubles x. While streaming it refuses 13 (it then runs at the end; `run` takes 13).
#[derive(Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
struct DoubleConfig {}

struct Double;

fn doubled(c: &PointCloud) -> PointCloud {
    let x: Vec<f32> = c.x.iter().map(|v| v * 2.0).collect();
    PointCloud {
        x: x.into(),
        ..c.clone()
    }
}

impl Stage for Double {
    type Config = DoubleConfig;
    const TYPE: &'static str = "double";
    const SUMMARY: &'static str = "x times 2";
    fn new(_: DoubleConfig, _: &BuildContext) -> Result<Self, StageError> {
        Ok(Double)
    }
    fn ports(&self) -> Ports {
        Ports::new(&[(PortType::Cloud, Need::One)], &[PortType::Cloud])
    }
    fn run(&self, input: &Input, _: &RunContext) -> Result<Output, StageError> {
        let c = input.cloud()?;
        Ok(Output::cloud(doubled(c)).with_summary(serde_json::json!({ "points": c.len() })))
    }
    fn streaming(self: Arc<Self>, _: &RunContext) -> Option<Box<dyn StreamingStage>> {
        Some(Box::new(DoubleStream { parts: vec![] }))
    }
}

struct DoubleStream {
    parts: Vec<(std::ops::Range<u32>, PointCloud)>,
}

impl StreamingStage for DoubleStream {
    fn push(&mut self, feed: Feed<'_>) -> Result<Delta, StageError> {
        let Feed::Delta(d) = feed else { unreachable!() };
        let Some(rows) = &d.rows else {
            return Ok(d.clone());
        };
        if rows.x.contains(&13.0) {
            return Err(StageError::failed("13 cannot be streamed"));
        }
        if rows.x.contains(&666.0) {
            panic!("666 while pushing");
        }
        let out = doubled(rows);
        self.parts.push((d.row_scans.clone(), out.clone()));
        Ok(Delta {
            row_scans: d.row_scans.clone(),
            rows: Some(Arc::new(out)),
            scans: d.scans.clone(),
        })
    }
    fn finish(self: Box<Self>, input: &Input, upstream: &Revised) -> Result<Finished, StageError> {
        let c = input.cloud()?;
        assert_eq!(*upstream, Revised::None);
        let done = self.parts.last().map_or(0, |(s, _)| s.end);
        let tail = scan_rows(c, done..u32::MAX);
        let idx: Vec<u32> = (tail.start as u32..tail.end as u32).collect();
        let rest = doubled(&c.select(&idx));
        let mut parts: Vec<&PointCloud> = self.parts.iter().map(|(_, p)| p).collect();
        parts.push(&rest);
        let out = PointCloud::concat(Frame::Lidar, &parts);
        Ok(Finished {
            output: Output::cloud(out).with_summary(serde_json::json!({ "points": c.len() })),
            revised: Revised::None,
        })
    }
}

/// Sums x (not a streaming stage: it runs at the end).
#[derive(Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
struct SumConfig {}

struct Sum;

impl Stage for Sum {
    type Config = SumConfig;
    const TYPE: &'static str = "sum";
    const SUMMARY: &'static str = "sum of x";
    fn new(_: SumConfig, _: &BuildContext) -> Result<Self, StageError> {
        Ok(Sum)
    }
    fn ports(&self) -> Ports {
        Ports::new(&[(PortType::Cloud, Need::One)], &[PortType::Cloud])
    }
    fn run(&self, input: &Input, _: &RunContext) -> Result<Output, StageError> {
        let c = input.cloud()?;
        let sum: f32 = c.x.iter().sum();
        Ok(Output::cloud((**c).clone()).with_summary(serde_json::json!({ "sum": sum })))
    }
}

/// A source that does not stream.
#[derive(Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
struct PlainConfig {}

struct Plain;

impl Stage for Plain {
    type Config = PlainConfig;
    const TYPE: &'static str = "plain";
    const SUMMARY: &'static str = "one point";
    fn new(_: PlainConfig, _: &BuildContext) -> Result<Self, StageError> {
        Ok(Plain)
    }
    fn ports(&self) -> Ports {
        Ports::source(&[PortType::Cloud])
    }
    fn run(&self, _: &Input, _: &RunContext) -> Result<Output, StageError> {
        Ok(Output::cloud(cloud_of(&[1.0], 0)))
    }
}

fn registry() -> Registry {
    let mut r = Registry::new();
    r.register::<Lines>()
        .register::<Double>()
        .register::<Sum>()
        .register::<Plain>();
    r
}

fn plan(dir: &Path, yaml: &str) -> bedscan_pipeline::plan::Plan {
    let path = dir.join("p.yaml");
    std::fs::write(&path, yaml).unwrap();
    Pipeline::load(&path, &[])
        .unwrap()
        .plan(&registry())
        .unwrap()
}

const CHAIN: &str = "name: chain
stages:
  lines: { type: lines, file: data.txt }
  double: { type: double, inputs: [lines] }
  sum: { type: sum, inputs: [double] }
";

fn options(dir: &Path, sub: &str) -> RunOptions {
    RunOptions {
        out_dir: Some(dir.join(sub)),
        threads: Some(2),
        ..Default::default()
    }
}

/// Streams `text` in pieces of `chunk` bytes.
fn streamed(run: &mut StreamingRun<'_>, text: &str, chunk: usize) -> Result<(), RunError> {
    for piece in text.as_bytes().chunks(chunk) {
        run.push(piece)?;
    }
    Ok(())
}

#[test]
fn chains_stream_and_the_rest_runs_at_the_end() {
    let dir = tempfile::tempdir().unwrap();
    let text = "1\n2\n3.5\n4\n5\n6\n";
    std::fs::write(dir.path().join("data.txt"), text).unwrap();
    let yaml = CHAIN.replace(
        "data.txt",
        &dir.path().join("data.txt").display().to_string(),
    );
    let plan = plan(dir.path(), &yaml);
    let batch = plan.run(&options(dir.path(), "batch")).unwrap();
    for chunk in [1, 3, 100] {
        let mut run = plan.start_streaming(&options(dir.path(), "s")).unwrap();
        assert_eq!(run.streaming_stages(), ["lines", "double"]);
        streamed(&mut run, text, chunk).unwrap();
        let s = run.finish().unwrap();
        for id in ["lines", "double", "sum"] {
            assert!(batch.outputs[id].cloud == s.outputs[id].cloud, "{id}");
            assert_eq!(batch.outputs[id].summary, s.outputs[id].summary, "{id}");
        }
        assert_eq!(s.outputs["sum"].summary["sum"], 43.0);
        let record = &s.report["streaming"];
        assert_eq!(record["bytes"], text.len());
        assert!(record["stages"]["double"]["pushes"].as_u64().unwrap() > 0);
        assert!(record["stages"]["double"]["finish_s"].is_number());
        let on_disk: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join("s/report.json")).unwrap())
                .unwrap();
        assert_eq!(on_disk["streaming"]["bytes"], text.len());
    }
}

#[test]
fn a_stage_that_cannot_go_on_streaming_runs_at_the_end() {
    let dir = tempfile::tempdir().unwrap();
    let text = "1\n2\n13\n4\n";
    std::fs::write(dir.path().join("data.txt"), text).unwrap();
    let yaml = CHAIN.replace(
        "data.txt",
        &dir.path().join("data.txt").display().to_string(),
    );
    let plan = plan(dir.path(), &yaml);
    let batch = plan.run(&options(dir.path(), "batch")).unwrap();
    let mut run = plan.start_streaming(&options(dir.path(), "s")).unwrap();
    streamed(&mut run, text, 2).unwrap();
    assert_eq!(run.streaming_stages(), ["lines"]);
    let s = run.finish().unwrap();
    assert!(batch.outputs["double"].cloud == s.outputs["double"].cloud);
    let why = &s.report["streaming"]["stages"]["double"]["ran_at_end"];
    assert!(
        why.as_str().unwrap().contains("13 cannot be streamed"),
        "{why}"
    );

    // A panic while pushing is the same: the stage runs at the end (here it succeeds).
    let text = "1\n666\n";
    std::fs::write(dir.path().join("data.txt"), text).unwrap();
    let batch = plan.run(&options(dir.path(), "batch")).unwrap();
    let mut run = plan.start_streaming(&options(dir.path(), "s")).unwrap();
    streamed(&mut run, text, 100).unwrap();
    let s = run.finish().unwrap();
    assert!(batch.outputs["double"].cloud == s.outputs["double"].cloud);
    let why = s.report["streaming"]["stages"]["double"]["ran_at_end"].to_string();
    assert!(why.contains("panicked: 666 while pushing"), "{why}");
}

#[test]
fn a_source_error_fails_the_push_and_spends_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let plan = plan(dir.path(), &CHAIN.replace("data.txt", "unused.txt"));
    let mut run = plan.start_streaming(&options(dir.path(), "s")).unwrap();
    run.push(b"1\n2\n").unwrap();
    let e = run.push(b"x\n").err().unwrap().to_string();
    assert!(
        e.contains("stage `lines` (lines") && e.contains("\"x\" is not a number"),
        "{e}"
    );
    let again = run.push(b"3\n").err().unwrap().to_string();
    assert!(
        again.contains("already failed") && again.contains("not a number"),
        "{again}"
    );
    assert!(run.finish().is_err());
    assert!(
        !dir.path().join("s/report.json").exists(),
        "a failed run writes nothing"
    );

    let mut run = plan.start_streaming(&options(dir.path(), "s")).unwrap();
    let e = run.push(b"panic\n").err().unwrap();
    assert!(matches!(e, RunError::Panic(_)), "{e}");
    assert!(e.to_string().contains("a line says panic"), "{e}");
}

#[test]
fn a_panic_while_finishing_is_the_stages_panic() {
    let dir = tempfile::tempdir().unwrap();
    let yaml = "name: p
stages:
  lines: { type: lines, file: x, panic_at_finish: true }
  sum: { type: sum, inputs: [lines] }
";
    let plan = plan(dir.path(), yaml);
    let mut run = plan.start_streaming(&options(dir.path(), "s")).unwrap();
    run.push(b"1\n").unwrap();
    let e = run.finish().err().unwrap();
    assert!(matches!(&e, RunError::Panic(f) if f.id == "lines"), "{e}");
    assert!(e.to_string().contains("finishing went wrong"), "{e}");
}

#[test]
fn pipelines_that_cannot_stream_say_why() {
    let dir = tempfile::tempdir().unwrap();
    let none = "name: none
stages:
  plain: { type: plain }
  sum: { type: sum, inputs: [plain] }
";
    let e = plan(dir.path(), none)
        .start_streaming(&RunOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("no stage of pipeline `none` can take a capture"),
        "{e}"
    );
    let two = "name: two
stages:
  a: { type: lines, file: x }
  b: { type: lines, file: y }
  sum: { type: sum, inputs: [a] }
  sum2: { type: sum, inputs: [b] }
";
    let e = plan(dir.path(), two)
        .start_streaming(&RunOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("2 capture sources (a, b)"), "{e}");
}

#[test]
fn a_shared_run_records_on_one_thread_and_finishes_on_another() {
    fn is_send<T: Send>(_: &T) {}
    let dir = tempfile::tempdir().unwrap();
    let yaml = CHAIN.replace("data.txt", "unused.txt");
    let plan = Arc::new(plan(dir.path(), &yaml));
    let mut run = plan
        .start_streaming_shared(&options(dir.path(), "s"))
        .unwrap();
    is_send(&run);
    let recorder = std::thread::spawn(move || {
        for k in 0..50 {
            run.push(format!("{k}\n").as_bytes()).unwrap();
        }
        run
    });
    let run = recorder.join().unwrap();
    let result = std::thread::spawn(move || run.finish().unwrap())
        .join()
        .unwrap();
    assert_eq!(result.outputs["sum"].summary["sum"], 2450.0);
}
