//! LAS/LAZ dump and read speed on a cloud the size of one real sweep (155 142 points, the
//! LMS511 recording), every bedscan column present. `cargo bench -p bedscan-pipeline`.

use bedscan_pipeline::{las, Frame, PointCloud};
use criterion::{criterion_group, criterion_main, Criterion};

fn sweep(n: usize) -> PointCloud {
    let f = |k: f32| {
        (0..n)
            .map(|i| ((i as f32) * k).sin() * 20.0)
            .collect::<Vec<f32>>()
    };
    let mut c = PointCloud::from_xyz(Frame::Rotation, f(0.001), f(0.0013), f(0.0007));
    c.alpha_deg = Some(f(0.0001).into());
    c.beam_angle_deg = Some(f(0.01).into());
    c.range_m = Some(f(0.02).into());
    c.intensity = Some((0..n).map(|i| (i % 4096) as u16).collect::<Vec<_>>().into());
    c.time_s = Some((0..n).map(|i| i as f64 * 1.5e-5).collect::<Vec<_>>().into());
    c.scan_index = Some((0..n).map(|i| (i / 1141) as u32).collect::<Vec<_>>().into());
    c.beam_index = Some((0..n).map(|i| (i % 1141) as u16).collect::<Vec<_>>().into());
    c.label = Some(
        (0..n)
            .map(|i| [2u8, 64, 65][i % 3])
            .collect::<Vec<_>>()
            .into(),
    );
    c.plane_id = Some((0..n).map(|i| (i % 5) as u16).collect::<Vec<_>>().into());
    c
}

fn bench(c: &mut Criterion) {
    let cloud = sweep(155_142);
    let dir = tempfile::tempdir().unwrap();
    let mut g = c.benchmark_group("las_155k");
    g.sample_size(10);
    for name in ["sweep.las", "sweep.laz"] {
        let path = dir.path().join(name);
        g.bench_function(format!("write {name}"), |b| {
            b.iter(|| las::write_las(&path, &cloud).unwrap())
        });
        g.bench_function(format!("read {name}"), |b| {
            b.iter(|| las::read_las(&path).unwrap())
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
