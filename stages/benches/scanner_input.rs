//! decode + deskew + transform of a 675,000-beam capture: a 25 s sweep of an LMS1xx at
//! 25 Hz / 0.25 deg (1081 beams x 625 scans), synthesised with the codec's own encoder.
//! Targets on 2 cores: CoLa-B < 40 ms, CoLa-A < 80 ms (a scanner sends a 25 s sweep in 25 s;
//! reading it should cost a small part of the pipeline's 0.3 s budget).
//!
//! `cargo bench -p bedscan-stages --bench scanner_input`

use bedscan_pipeline::Stage;
use bedscan_pipeline::{BuildContext, Frame};
use bedscan_sick::{encode_scan_into, Channel, DecodeOptions, Dialect, Encoder, ScanData};
use bedscan_stages::decode_sick::DecodeSick;
use bedscan_stages::deskew::Deskew;
use bedscan_stages::transform::transform_cloud;
use criterion::{criterion_group, Criterion};
use nalgebra::{Matrix4, Vector3};

mod common;
use common::cpu_seconds;

const SCANS: usize = 625;
const BEAMS: usize = 1081;

fn capture(dialect: Dialect) -> Vec<u8> {
    let mut out = Vec::new();
    for k in 0..SCANS {
        let mut s = ScanData::lms1xx_template();
        s.scan_frequency = 2500;
        s.scan_counter = k as u16;
        s.telegram_counter = k as u16;
        s.time_since_startup_us = 5_000_000 + 40_000 * k as u32;
        s.time_of_transmission_us = s.time_since_startup_us + 3_000;
        // 12 deg/s, 3.6e6 ticks per revolution.
        s.encoders = vec![Encoder {
            position: (k as u32) * 4800,
            speed: 0,
        }];
        // Ranges of a bay: 1.5..20 m, a few thousand distinct values.
        let data = (0..BEAMS)
            .map(|i| 1500 + ((i * 37 + k * 11) % 18500) as u16)
            .collect();
        s.channels_16bit = vec![Channel::new("DIST1", -450000, 2500, data)];
        encode_scan_into(&s, dialect, &mut out).unwrap();
    }
    out
}

fn bench(c: &mut Criterion) {
    let decode = DecodeSick::new(
        serde_json::from_value(serde_json::json!({ "file": "-" })).unwrap(),
        &BuildContext::default(),
    )
    .unwrap();
    let deskew = Deskew::new(
        serde_json::from_value(
            serde_json::json!({ "ticks_per_rev": 3.6e6, "max_drop_share": 0.01 }),
        )
        .unwrap(),
        &BuildContext::default(),
    )
    .unwrap();
    let world_from_rotation = Matrix4::new_translation(&Vector3::new(-1.7, -1.2, 2.7))
        * Matrix4::new_rotation(Vector3::new(0.01, -0.02, 0.3));
    let opts = DecodeOptions::default();
    let mut group = c.benchmark_group("scanner_input_675k_beams");
    group.sample_size(20);
    for dialect in [Dialect::ColaB, Dialect::ColaA] {
        let bytes = capture(dialect);
        let name = format!("{dialect:?}_{}kB", bytes.len() / 1000);
        group.bench_function(format!("{name}/decode_deskew_transform"), |b| {
            b.iter(|| {
                let cap = bedscan_sick::decode_bytes(&bytes, &opts).unwrap();
                let (cloud, table, _) = decode.build(&cap).unwrap();
                let (r, _) = deskew.apply(&cloud, Some(&table)).unwrap();
                let w = transform_cloud(&r, &world_from_rotation, Frame::World);
                assert!(w.len() > 670_000);
                w
            })
        });
        group.bench_function(format!("{name}/decode_only"), |b| {
            b.iter(|| bedscan_sick::decode_bytes(&bytes, &opts).unwrap())
        });
        if dialect == Dialect::ColaB {
            // The stages alone (the same for both dialects).
            let cap = bedscan_sick::decode_bytes(&bytes, &opts).unwrap();
            group.bench_function("cloud_in_L_only", |b| {
                b.iter(|| decode.build(&cap).unwrap())
            });
            let (cloud, table, _) = decode.build(&cap).unwrap();
            group.bench_function("deskew_only", |b| {
                b.iter(|| deskew.apply(&cloud, Some(&table)).unwrap())
            });
            let (r, _) = deskew.apply(&cloud, Some(&table)).unwrap();
            group.bench_function("transform_only", |b| {
                b.iter(|| transform_cloud(&r, &world_from_rotation, Frame::World))
            });
        }
    }
    group.finish();
}

/// `BEDSCAN_BENCH_CPU=1 cargo bench -p bedscan-stages --bench scanner_input`: CPU time per
/// decode + deskew + transform and per step, 30 runs per dialect.
fn cpu_report() {
    if std::env::var_os("BEDSCAN_BENCH_CPU").is_none() {
        return;
    }
    let decode = DecodeSick::new(
        serde_json::from_value(serde_json::json!({ "file": "-" })).unwrap(),
        &BuildContext::default(),
    )
    .unwrap();
    let deskew = Deskew::new(
        serde_json::from_value(serde_json::json!({ "ticks_per_rev": 3.6e6 })).unwrap(),
        &BuildContext::default(),
    )
    .unwrap();
    let m = Matrix4::new_translation(&Vector3::new(-1.7, -1.2, 2.7));
    for dialect in [Dialect::ColaB, Dialect::ColaA] {
        let bytes = capture(dialect);
        let runs = 30;
        // CPU seconds of the codec, the decode stage, deskew and transform.
        let mut stage_cpu = [0.0; 4];
        let mut lap = {
            let mut last = cpu_seconds().unwrap_or(0.0);
            move |stage: usize, cpu: &mut [f64; 4]| {
                let now = cpu_seconds().unwrap_or(0.0);
                cpu[stage] += now - last;
                last = now;
            }
        };
        let w0 = std::time::Instant::now();
        for _ in 0..runs {
            lap(3, &mut stage_cpu); // nothing runs between two laps: adds 0
            let cap = bedscan_sick::decode_bytes(&bytes, &DecodeOptions::default()).unwrap();
            lap(0, &mut stage_cpu);
            let (cloud, table, _) = decode.build(&cap).unwrap();
            lap(1, &mut stage_cpu);
            let (r, _) = deskew.apply(&cloud, Some(&table)).unwrap();
            lap(2, &mut stage_cpu);
            std::hint::black_box(transform_cloud(&r, &m, Frame::World));
            lap(3, &mut stage_cpu);
        }
        let per_run_ms = stage_cpu.map(|c| c * 1e3 / runs as f64);
        let cpu: f64 = per_run_ms.iter().sum();
        let wall = w0.elapsed().as_secs_f64() * 1e3 / runs as f64;
        println!(
            "{dialect:?}: CPU {cpu:.1} ms per run (codec {:.1}, decode stage {:.1}, deskew {:.1}, \
             transform {:.1}; CPU/2 cores = {:.1} ms), wall {wall:.1} ms",
            per_run_ms[0],
            per_run_ms[1],
            per_run_ms[2],
            per_run_ms[3],
            cpu / 2.0,
        );
    }
}

criterion_group!(benches, bench);

fn main() {
    cpu_report();
    benches();
    Criterion::default().configure_from_args().final_summary();
}
