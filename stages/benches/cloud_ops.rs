//! Times `crop`, `sor` and `ransac_planes` on a LAS file, for the side-by-side comparison with
//! PCL, Open3D and CloudCompare in `shared/bench/peers/run_peers.sh` (docs/benchmarks.md).
//!
//! ```sh
//! python3 ../shared/bench/peers/make_cloud.py /tmp/cloud.las
//! cargo bench -p bedscan-stages --bench cloud_ops -- /tmp/cloud.las
//! ```
//! Environment: `SOR_K` (16), `SOR_STD` (1.0), `PLANE_THR` (0.02), `PLANE_IT` (1000), `REPS`
//! (5; the table shows the median and the minimum). Threads: rayon's default (all cores),
//! `RAYON_NUM_THREADS` to change it.

use std::time::Instant;

use bedscan_pipeline::{Frame, PointCloud};
use bedscan_stages::sor;

fn env<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

struct Loaded {
    cloud: PointCloud,
    truth_label: Vec<u8>,
}

fn read_las(path: &str) -> Loaded {
    let mut reader = las::Reader::from_path(path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let data = reader.read_all().unwrap_or_else(|e| panic!("{path}: {e}"));
    let x = data.x().map(|v| v as f32).collect();
    let y = data.y().map(|v| v as f32).collect();
    let z = data.z().map(|v| v as f32).collect();
    Loaded {
        cloud: PointCloud::from_xyz(Frame::Unknown, x, y, z),
        truth_label: data.user_data().collect(),
    }
}

/// Runs `f` `reps` times; (median, min) seconds and the last result.
fn time<R>(reps: usize, mut f: impl FnMut() -> R) -> (f64, f64, R) {
    let mut times = vec![];
    let mut last = None;
    for _ in 0..reps {
        let t = Instant::now();
        let r = f();
        times.push(t.elapsed().as_secs_f64());
        last = Some(r);
    }
    times.sort_by(f64::total_cmp);
    (times[times.len() / 2], times[0], last.expect("reps >= 1"))
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let Some(path) = args.first() else {
        eprintln!("usage: cargo bench -p bedscan-stages --bench cloud_ops -- CLOUD.las");
        std::process::exit(2);
    };
    let reps: usize = env("REPS", 5).max(1);
    let (k, std_ratio): (usize, f64) = (env("SOR_K", 16), env("SOR_STD", 1.0));
    let t = Instant::now();
    let loaded = read_las(path);
    let cloud = &loaded.cloud;
    println!(
        "# bedscan cloud_ops: {path}, {} points, read {:.3} s, {} threads, REPS={reps}",
        cloud.len(),
        t.elapsed().as_secs_f64(),
        rayon::current_num_threads()
    );
    println!("operation\tmedian_s\tmin_s\tpoints_in\tpoints_out\tnote");

    let params = sor::SorParams { k, std_ratio };
    let (med, min, res) = time(reps, || {
        sor::statistical_outliers(cloud, &params).expect("sor")
    });
    let truth_out = loaded.truth_label.iter().filter(|&&l| l == 9).count();
    let removed_truth = res
        .inlier
        .iter()
        .zip(&loaded.truth_label)
        .filter(|(&k, &l)| !k && l == 9)
        .count();
    println!(
        "sor k={k} std={std_ratio}\t{med:.3}\t{min:.3}\t{}\t{}\tthreshold {:.6} m, {} unique positions; removed {removed_truth} of {truth_out} true outliers",
        cloud.len(), res.inliers(), res.threshold, res.unique_positions
    );
}
