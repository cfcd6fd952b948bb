//! Rendering cost on a dense cloud: `cargo bench -p bedscan-render`.

use bedscan_render::{bed_side_view, bed_top_view, RenderOptions};
use criterion::{criterion_group, criterion_main, Criterion};

#[path = "../tests/synthetic/mod.rs"]
#[allow(dead_code)]
mod synthetic;

fn views(c: &mut Criterion) {
    let bed = synthetic::Bed::new(synthetic::V3::new(2.0, 1.0, 0.0), 2.0);
    // Surface points every 4 mm: about 675,000 points, a full-resolution sweep's bed.
    let cloud = bed.cloud_with_step(1, 0.004);
    let m = bed.measurement();
    let opts = RenderOptions::default();
    let mut group = c.benchmark_group(format!("render {} points", cloud.len()));
    group.sample_size(20);
    group.bench_function("bed_top_view", |b| {
        b.iter(|| bed_top_view(&cloud, &m, &opts).unwrap())
    });
    group.bench_function("bed_side_view", |b| {
        b.iter(|| bed_side_view(&cloud, &m, &opts).unwrap())
    });
    group.finish();
}

criterion_group!(benches, views);
criterion_main!(benches);
