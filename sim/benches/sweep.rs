//! `cargo bench -p bedscan-sim --bench sweep`: one full sweep of the heavy-truck bay scene,
//! 625 telegrams x 1081 beams = 675,625 beams, ray casting + range model + telegram
//! encoding (CoLa-A), on all cores. Prints the wall time of each run and the median.

use std::path::PathBuf;
use std::time::Instant;

use bedscan_sim::{simulate, Scene};

fn main() {
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../pipelines/scenes/bay-heavy-truck.yaml");
    let mut scene = Scene::load(&path).unwrap_or_else(|e| panic!("{e}"));
    scene.platform.end_angle_deg = None;
    scene.platform.duration_s = Some(25.0);
    let runs = 7;
    let mut times = Vec::with_capacity(runs);
    let mut beams = 0;
    for _ in 0..runs {
        let start = Instant::now();
        let sim = simulate(&scene).unwrap_or_else(|e| panic!("{e}"));
        times.push(start.elapsed().as_secs_f64());
        beams = sim.truth.counts.beams;
        std::hint::black_box(&sim.capture);
    }
    times.sort_by(f64::total_cmp);
    println!(
        "sweep: {beams} beams, {} threads: median {:.3} s, min {:.3} s, max {:.3} s ({:.2} Mbeam/s)",
        rayon::current_num_threads(),
        times[runs / 2],
        times[0],
        times[runs - 1],
        beams as f64 / times[runs / 2] / 1e6
    );
}
