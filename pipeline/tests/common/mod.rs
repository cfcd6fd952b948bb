//! Toy stages for engine tests (real stages live in bedscan-stages).

#![allow(dead_code)]

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Mutex, OnceLock};
use std::time::Duration;

use bedscan_pipeline::geom::PlaneSet;
use bedscan_pipeline::{
    BuildContext, Frame, Input, Need, Output, PointCloud, PortType, Ports, Registry, RunContext,
    Stage, StageError,
};
use schemars::JsonSchema;
use serde::Deserialize;

/// How often each `counter` tag ran (tests run in parallel: each uses its own tag).
pub fn runs(tag: &str) -> usize {
    counters().lock().unwrap().get(tag).copied().unwrap_or(0)
}

fn counters() -> &'static Mutex<HashMap<String, usize>> {
    static C: OnceLock<Mutex<HashMap<String, usize>>> = OnceLock::new();
    C.get_or_init(Default::default)
}

fn count(tag: &Option<String>) {
    if let Some(t) = tag {
        *counters().lock().unwrap().entry(t.clone()).or_default() += 1;
    }
}

/// Makes `n` points on the x axis.
#[derive(Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct MakeConfig {
    /// Number of points.
    pub n: usize,
    /// Sleep this long (ms) to make the stage slow.
    #[serde(default)]
    pub sleep_ms: u64,
    /// Count runs under this tag.
    #[serde(default)]
    pub counter: Option<String>,
}
pub struct Make(MakeConfig);
impl Stage for Make {
    type Config = MakeConfig;
    const TYPE: &'static str = "make_points";
    const SUMMARY: &'static str = "test source";
    fn new(c: MakeConfig, _: &BuildContext) -> Result<Self, StageError> {
        if c.n == 0 {
            return Err(StageError::param("n", "must be at least 1"));
        }
        Ok(Make(c))
    }
    fn ports(&self) -> Ports {
        Ports::source(&[PortType::Cloud])
    }
    fn run(&self, _: &Input, _: &RunContext) -> Result<Output, StageError> {
        count(&self.0.counter);
        std::thread::sleep(Duration::from_millis(self.0.sleep_ms));
        let n = self.0.n;
        let mut c = PointCloud::from_xyz(
            Frame::World,
            (0..n).map(|i| i as f32).collect(),
            vec![0.0; n],
            vec![0.0; n],
        );
        c.scan_index = Some((0..n as u32).collect::<Vec<_>>().into());
        Ok(Output::cloud(c).with_summary(serde_json::json!({ "n": n })))
    }
}

/// Shifts a cloud along x.
#[derive(Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ShiftConfig {
    /// Shift, metres.
    #[serde(default)]
    pub dx: f32,
    #[serde(default)]
    pub sleep_ms: u64,
    #[serde(default)]
    pub counter: Option<String>,
    /// Fail instead (tests the failure path).
    #[serde(default)]
    pub fail: bool,
    /// Keep every k-th point.
    #[serde(default = "one")]
    pub keep_every: usize,
    /// A warning to return with the output.
    #[serde(default)]
    pub warn: Option<String>,
}
fn one() -> usize {
    1
}
pub struct Shift(ShiftConfig);
impl Stage for Shift {
    type Config = ShiftConfig;
    const TYPE: &'static str = "shift";
    const SUMMARY: &'static str = "test filter";
    fn new(c: ShiftConfig, _: &BuildContext) -> Result<Self, StageError> {
        Ok(Shift(c))
    }
    fn ports(&self) -> Ports {
        Ports::new(&[(PortType::Cloud, Need::One)], &[PortType::Cloud])
    }
    fn run(&self, input: &Input, _: &RunContext) -> Result<Output, StageError> {
        count(&self.0.counter);
        std::thread::sleep(Duration::from_millis(self.0.sleep_ms));
        if self.0.fail {
            return Err(StageError::failed("boom: asked to fail"));
        }
        let c = input.cloud()?;
        let keep: Vec<bool> = (0..c.len())
            .map(|i| i % self.0.keep_every.max(1) == 0)
            .collect();
        let c = c.filter(&keep);
        let x = c.x.iter().map(|v| v + self.0.dx).collect();
        let mut output = Output::cloud(c.with_xyz(c.frame, x, c.y.to_vec(), c.z.to_vec()));
        output.warnings.extend(self.0.warn.clone());
        Ok(output)
    }
}

/// Concatenates any number of clouds.
#[derive(Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct MergeConfig {}
pub struct Merge;
impl Stage for Merge {
    type Config = MergeConfig;
    const TYPE: &'static str = "merge";
    const SUMMARY: &'static str = "test merge";
    fn new(_: MergeConfig, _: &BuildContext) -> Result<Self, StageError> {
        Ok(Merge)
    }
    fn ports(&self) -> Ports {
        Ports::new(&[(PortType::Cloud, Need::Many)], &[PortType::Cloud])
    }
    fn run(&self, input: &Input, _: &RunContext) -> Result<Output, StageError> {
        let (mut x, mut y, mut z) = (vec![], vec![], vec![]);
        for (_, c) in input.clouds() {
            x.extend_from_slice(&c.x);
            y.extend_from_slice(&c.y);
            z.extend_from_slice(&c.z);
        }
        Ok(Output::cloud(PointCloud::from_xyz(Frame::World, x, y, z)))
    }
}

/// Outputs an empty plane set (for port-type tests).
#[derive(Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PlanesConfig {}
pub struct Planes;
impl Stage for Planes {
    type Config = PlanesConfig;
    const TYPE: &'static str = "planes_only";
    const SUMMARY: &'static str = "test planes source";
    fn new(_: PlanesConfig, _: &BuildContext) -> Result<Self, StageError> {
        Ok(Planes)
    }
    fn ports(&self) -> Ports {
        Ports::source(&[PortType::Planes])
    }
    fn run(&self, _: &Input, _: &RunContext) -> Result<Output, StageError> {
        Ok(Output {
            planes: Some(std::sync::Arc::new(PlaneSet {
                frame: Frame::World,
                planes: vec![],
            })),
            ..Default::default()
        })
    }
}

/// Panics (tests that a panicking stage is an error, not a crash).
#[derive(Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PanicConfig {}
pub struct Panics;
impl Stage for Panics {
    type Config = PanicConfig;
    const TYPE: &'static str = "panics";
    const SUMMARY: &'static str = "test panic";
    fn new(_: PanicConfig, _: &BuildContext) -> Result<Self, StageError> {
        Ok(Panics)
    }
    fn ports(&self) -> Ports {
        Ports::new(&[(PortType::Cloud, Need::One)], &[PortType::Cloud])
    }
    fn run(&self, _: &Input, _: &RunContext) -> Result<Output, StageError> {
        panic!("index out of bounds in a test stage")
    }
}

/// Passes its cloud through and writes a file of its own through the run's outputs (like
/// calibrate_321's calibration file).
#[derive(Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct WriteFileConfig {
    /// The file.
    pub path: std::path::PathBuf,
    /// Its content.
    #[serde(default)]
    pub text: String,
}
pub struct WriteFile(WriteFileConfig);
impl Stage for WriteFile {
    type Config = WriteFileConfig;
    const TYPE: &'static str = "write_file";
    const SUMMARY: &'static str = "test stage writing a file";
    fn new(c: WriteFileConfig, _: &BuildContext) -> Result<Self, StageError> {
        Ok(WriteFile(c))
    }
    fn ports(&self) -> Ports {
        Ports::new(&[(PortType::Cloud, Need::One)], &[PortType::Cloud])
    }
    fn output_files(&self) -> Vec<(std::path::PathBuf, String)> {
        vec![(self.0.path.clone(), "the test file".into())]
    }
    fn run(&self, input: &Input, ctx: &RunContext) -> Result<Output, StageError> {
        ctx.outputs
            .write_bytes(&self.0.path, self.0.text.as_bytes())?;
        Ok(Output {
            cloud: Some(input.cloud()?.clone()),
            ..Default::default()
        })
    }
}

pub fn registry() -> Registry {
    let mut r = Registry::new();
    r.register::<Make>()
        .register::<Shift>()
        .register::<Merge>()
        .register::<Planes>()
        .register::<Panics>()
        .register::<WriteFile>();
    r
}

/// Writes `text` as `name` in `dir` and returns the path.
pub fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}
