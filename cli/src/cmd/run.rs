//! `bedscan run PIPELINE.yaml [--set k=v]... [--out DIR]`

use std::path::PathBuf;

use bedscan_pipeline::exec::{RunOptions, StageRecord};
use bedscan_pipeline::PortType;

use crate::pipeline_args::PipelineArgs;
use crate::Failure;

pub const ABOUT: &str = "Run a pipeline; writes DIR/report.json and prints a summary";

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub pipeline: PipelineArgs,
    /// Directory for report.json.
    #[arg(long, default_value = "out")]
    pub out: PathBuf,
    /// Worker threads (default: one per core).
    #[arg(long)]
    pub threads: Option<usize>,
}

pub fn run(args: Args) -> Result<(), Failure> {
    let plan = args.pipeline.plan(false)?;
    let options = RunOptions { out_dir: Some(args.out.clone()), progress: true, threads: args.threads };
    let result = plan.run(&options).map_err(Failure::run)?;
    outln!("pipeline `{}`: {} stages", plan.pipeline.name, result.records.len());
    for r in &result.records {
        let dump = r.dump.as_ref().map(|d| format!("  -> {}", d.path.display())).unwrap_or_default();
        outln!(
            "  {:<20} {:<16} {:>9.3} s  {:>9} -> {:>9} pts{}",
            r.id, r.type_name, r.wall_s, r.points_in, r.points_out, dump
        );
        if r.outputs.contains(&PortType::Calibration) {
            print!("{}", calibration_lines(r));
        }
        // A stage's one-line account of what it saw (decode_sick: device, data, drops).
        if let Some(h) = r.summary.get("headline").and_then(|h| h.as_str()) {
            println!("      {h}");
        }
        if let Some(m) = &r.measurement {
            for key in ["length_mm", "width_mm", "height_mm", "omega_deg", "repark"] {
                if let Some(v) = m.get(key) {
                    outln!("      {key}: {v}");
                }
            }
        }
    }
    for w in &result.warnings {
        eprintln!("warning: {w}");
    }
    if let Some(p) = &result.report_path {
        outln!("report: {}", p.display());
    }
    Ok(())
}

/// Where a calibration stage wrote its file and how good the frame is (its own 1-sigma and
/// warnings, as the file's `diagnostics` has them): the two things to check before every
/// truck pipeline relies on it.
fn calibration_lines(r: &StageRecord) -> String {
    let s = &r.summary;
    let mut out = match s["output"].as_str() {
        Some(path) if !path.is_empty() => format!("      calibration file: {path}\n"),
        _ => "      calibration file: not written (the stage's `output` is empty)\n".to_string(),
    };
    let sigma = &s["sigma"];
    let axis = |k: &str| sigma["axes_deg"][k].as_f64();
    match (axis("x"), axis("y"), axis("z"), sigma["origin_total_mm"].as_f64()) {
        (Some(x), Some(y), Some(z), Some(origin)) => out.push_str(&format!(
            "      1-sigma: W's axes x {x:.4} / y {y:.4} / z {z:.4} deg, origin {origin:.2} mm\n"
        )),
        _ => out.push_str(&format!(
            "      1-sigma: {}\n",
            sigma["method"].as_str().unwrap_or("not computed")
        )),
    }
    if let (Some(offset), Some(offset_sigma)) = (
        s["range_offset_mm"].as_f64(),
        s["range_offset_sigma_mm"].as_f64(),
    ) {
        out.push_str(&format!(
            "      range offset: {offset:.2} ± {offset_sigma:.2} mm\n"
        ));
    }
    match r.warnings.len() {
        0 => out.push_str("      warnings: none\n"),
        n => out.push_str(&format!(
            "      warnings: {n} (below; also in the file's diagnostics.warnings)\n"
        )),
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(summary: serde_json::Value, warnings: Vec<String>) -> StageRecord {
        StageRecord {
            id: "calibrate".into(),
            type_name: "calibrate_321".into(),
            inputs: vec![],
            start_s: 0.0,
            end_s: 0.0,
            wall_s: 0.0,
            points_in: 0,
            points_out: 0,
            outputs: vec![PortType::Calibration],
            dump: None,
            summary,
            measurement: None,
            warnings,
        }
    }

    #[test]
    fn calibration_lines_say_where_and_how_good() {
        let summary = serde_json::json!({
            "output": "my-bay/calibration.yaml",
            "range_offset_mm": 10.0412,
            "range_offset_sigma_mm": 0.0493,
            "sigma": {"origin_total_mm": 0.5012, "axes_deg": {"x": 0.00411, "y": 0.00523, "z": 0.0012}},
        });
        let text = calibration_lines(&record(summary.clone(), vec![]));
        assert!(text.contains("calibration file: my-bay/calibration.yaml"), "{text}");
        assert!(text.contains("x 0.0041 / y 0.0052 / z 0.0012 deg, origin 0.50 mm"), "{text}");
        assert!(text.contains("range offset: 10.04 ± 0.05 mm"), "{text}");
        assert!(text.contains("warnings: none"), "{text}");
        let weak = calibration_lines(&record(summary, vec!["W's y axis ...".into()]));
        assert!(weak.contains("warnings: 1 (below"), "{weak}");
        let given = serde_json::json!({"output": "", "sigma": {"method": "unavailable: planes given directly"}});
        let text = calibration_lines(&record(given, vec![]));
        assert!(text.contains("not written") && text.contains("unavailable: planes given directly"), "{text}");
    }
}
