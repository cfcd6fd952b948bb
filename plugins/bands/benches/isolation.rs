//! What process isolation costs: the `bands` plugin on a simulated heavy-truck sweep in W
//! (the cloud `pipelines/trucks/heavy.yaml` hands its segmenter), called in bedscan's process
//! and in a worker process, and the start of a worker (load + create).
//!
//! ```sh
//! cargo build --release -p bedscan -p bedscan-plugin-bands   # the worker is `bedscan` itself
//! cargo bench -p bedscan-plugin-bands --bench isolation
//! ```

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use bedscan_pipeline::plugin_host::isolated::{self, IsolatedInstance, WorkerCommand};
use bedscan_pipeline::{plugin_host, PointCloud};
use criterion::{criterion_group, criterion_main, Criterion};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Simulates the bay's calibration and heavy-truck sweeps, calibrates, and runs the heavy
/// truck pipeline; returns the cloud in W and the `segment` stage's options.
fn truck_cloud(dir: &Path) -> (Arc<PointCloud>, serde_json::Value) {
    let registry = bedscan_stages::builtin_registry();
    // Each sweep's encoder block, which the shipped pipelines take as params.
    let mut encoder = std::collections::HashMap::new();
    for (scene, sub) in [
        ("bay-calibration.yaml", "cal"),
        ("bay-heavy-truck.yaml", "truck"),
    ] {
        let scene = bedscan_sim::Scene::load(&repo().join("pipelines/scenes").join(scene)).unwrap();
        let sim = bedscan_sim::simulate(&scene).unwrap();
        sim.write_dir(&dir.join(sub)).unwrap();
        let e = &sim.truth.encoder;
        let block = vec![
            format!(
                "ticks_per_rev={}",
                e.ticks_per_rev.expect("a telegram encoder")
            ),
            format!("zero_ticks={}", e.zero_ticks.expect("a telegram encoder")),
        ];
        encoder.insert(sub, block);
    }
    let calibration = dir.join("calibration.yaml");
    let capture = |sub: &str| format!("capture={}", dir.join(sub).join("capture.cola").display());
    let sets = |sub: &str| {
        let mut sets = vec![
            capture(sub),
            format!("calibration={}", calibration.display()),
        ];
        sets.extend(encoder[sub].iter().cloned());
        sets
    };
    bedscan_pipeline::run_file(
        &repo().join("pipelines/calibrate.yaml"),
        &registry,
        &sets("cal"),
        Some(&dir.join("cal-out")),
    )
    .unwrap();
    let sets = sets("truck");
    let truck = repo().join("pipelines/trucks/heavy.yaml");
    let pipeline = bedscan_pipeline::config::Pipeline::load(&truck, &sets).unwrap();
    let options = pipeline.stage("segment").unwrap().options.to_json();
    let result = bedscan_pipeline::run_file(&truck, &registry, &sets, None).unwrap();
    let cloud = result.outputs["transform"].cloud.clone().unwrap();
    (cloud, options)
}

fn isolation(c: &mut Criterion) {
    let dir = tempfile::tempdir().unwrap();
    let (cloud, options) = truck_cloud(dir.path());
    let bands = bedscan_plugin::testing::workspace_cdylib("bedscan_bands").unwrap();
    // The bench runs from target/release/deps, where cargo may also put the cdylib; the
    // bedscan binary is in target/release.
    let dir = bands.parent().unwrap();
    let bedscan = [dir.join("bedscan"), dir.join("../bedscan")]
        .into_iter()
        .find(|p| p.is_file())
        .unwrap_or_else(|| {
            panic!(
                "no bedscan binary in {} or its parent: cargo build --release -p bedscan",
                dir.display()
            )
        });
    isolated::set_worker_command(WorkerCommand {
        program: bedscan,
        args: vec!["__plugin-worker".into()],
    });
    eprintln!("cloud: {} points", cloud.len());
    let in_process = plugin_host::load(&bands).unwrap().create(&options).unwrap();
    let isolated = IsolatedInstance::start(&bands, &options, None, None).unwrap();
    // Both give the same labels.
    assert_eq!(
        in_process.segment(&cloud, None).unwrap().labels,
        isolated.segment(&cloud, None).unwrap().labels
    );
    let mut group = c.benchmark_group("bands on a heavy truck");
    group
        .sample_size(20)
        .measurement_time(Duration::from_secs(10));
    group.bench_function("in process", |b| {
        b.iter(|| in_process.segment(&cloud, None).unwrap())
    });
    group.bench_function("isolated", |b| {
        b.iter(|| isolated.segment(&cloud, None).unwrap())
    });
    group.bench_function("start a worker (load + create)", |b| {
        b.iter(|| IsolatedInstance::start(&bands, &options, None, None).unwrap())
    });
    group.finish();
}

criterion_group!(benches, isolation);
criterion_main!(benches);
