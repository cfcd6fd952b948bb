//! `bedscan simulate SCENE.yaml --out DIR [--seed N]`: one simulated sweep, written as
//! DIR/capture.cola, DIR/encoder.csv (unless the angle is in the telegrams), DIR/truth.json
//! and DIR/scene.yaml (the scene as simulated).

use std::path::PathBuf;

use bedscan_sim::{simulate, Scene};

use crate::Failure;

pub const ABOUT: &str = "Simulate a sweep of a scene: capture.cola, encoder.csv and truth.json";

#[derive(clap::Args)]
pub struct Args {
    /// The scene file (see pipelines/scenes/).
    pub scene: PathBuf,
    /// Output directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Replace the scene's seed (noise, dropouts, dust).
    #[arg(long)]
    pub seed: Option<u64>,
}

pub fn run(args: Args) -> Result<(), Failure> {
    let mut scene = Scene::load(&args.scene).map_err(Failure::invalid)?;
    if let Some(seed) = args.seed {
        scene.seed = seed;
    }
    let start = std::time::Instant::now();
    let sim = simulate(&scene).map_err(Failure::run)?;
    let wall_s = start.elapsed().as_secs_f64();
    sim.write_dir(&args.out).map_err(Failure::run)?;
    let t = &sim.truth;
    let c = &t.counts;
    outln!(
        "scene `{}` (seed {}): {} telegrams, {} beams, {} echoes ({} out of range, {} dropped, {} dust) in {wall_s:.2} s",
        t.scene, t.seed, c.telegrams, c.beams, c.echoes, c.no_echo_out_of_range, c.no_echo_dropout, c.dust
    );
    if let Some(bed) = &t.bed {
        let f = &bed.figures;
        outln!(
            "  bed ({}): length {:.1} mm, width {:.1} mm, height {:.1} mm, omega {:.3} deg, A = ({:.1}, {:.1}, {:.1}) mm",
            bed.truck_kind, f.length_mm, f.width_mm, f.height_mm, f.omega_deg, f.a_mm[0], f.a_mm[1], f.a_mm[2]
        );
    }
    if let Some(target) = &t.calibration_target {
        let o = target.origin_r_m;
        outln!(
            "  calibration target: o2 in R = ({:.1}, {:.1}, {:.1}) mm, boards at {:.2} deg",
            o[0] * 1e3,
            o[1] * 1e3,
            o[2] * 1e3,
            target.board_angle_deg
        );
    }
    outln!("  -> {}", args.out.display());
    Ok(())
}
