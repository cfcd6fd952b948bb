//! The README's table of the paper's own lab ("Accuracy"), reproduced with exactly the commands
//! it names: `bedscan simulate` of both lab scenes, `bedscan run pipelines/calibrate.yaml` on
//! the calibration sweep and `bedscan run pipelines/trucks/paper-foam-model.yaml` on the foam
//! bed with that calibration. Every figure's error against the simulator's truth must stay
//! within twice the README's.

use std::path::{Path, PathBuf};
use std::process::Command;

use nalgebra::Vector3;

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn bedscan(args: &[&str]) {
    let run = Command::new(env!("CARGO_BIN_EXE_bedscan"))
        .current_dir(workspace_root())
        .args(args)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "bedscan {args:?}\nstdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr)
    );
}

fn read_json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The README's row `| bedscan error | ...`: length, width, height, A (3-D distance) in mm,
/// omega in deg.
fn readme_errors() -> [f64; 5] {
    let readme = std::fs::read_to_string(workspace_root().join("README.md")).unwrap();
    let row = readme
        .lines()
        .find(|l| l.starts_with("| bedscan error |"))
        .expect("README: the paper's lab table's `bedscan error` row");
    let cells: Vec<f64> = row
        .split('|')
        .map(str::trim)
        .filter(|c| !c.is_empty())
        .skip(1)
        .map(|c| c.parse().unwrap_or_else(|e| panic!("README `{c}`: {e}")))
        .collect();
    cells.try_into().expect("five figures")
}

#[test]
fn the_readme_paper_lab_table_holds() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).display().to_string();
    bedscan(&[
        "simulate",
        "pipelines/scenes/paper-lab-calibration.yaml",
        "--out",
        &p("cal"),
    ]);
    bedscan(&[
        "simulate",
        "pipelines/scenes/paper-lab-foam-bed.yaml",
        "--out",
        &p("truck"),
    ]);
    // Each sweep through its pipeline, as "Running on your own recording" does.
    let run = |pipeline: &str, sweep: &str, out: &str| {
        let capture = format!("capture={}", p(&format!("{sweep}/capture.cola")));
        let encoder = format!("encoder={}", p(&format!("{sweep}/encoder.csv")));
        let calibration = format!("calibration={}", p("calibration.yaml"));
        bedscan(&[
            "run",
            pipeline,
            "--set",
            &capture,
            "--set",
            "angle_source=encoder_log",
            "--set",
            &encoder,
            "--set",
            &calibration,
            "--out",
            &p(out),
        ]);
    };
    run("pipelines/calibrate.yaml", "cal", "out-cal");
    run(
        "pipelines/trucks/paper-foam-model.yaml",
        "truck",
        "out-truck",
    );

    let truth = read_json(&dir.path().join("truck/truth.json"))["bed"].clone();
    let report = read_json(&dir.path().join("out-truck/report.json"));
    // The pipeline's measurement: the last stage's that has one.
    let m = report["stages"]
        .as_array()
        .and_then(|stages| stages.iter().rev().find(|s| s["measurement"].is_object()))
        .map(|s| s["measurement"].clone())
        .unwrap_or_else(|| panic!("no measurement in the report: {report}"));
    let number = |v: &serde_json::Value, key: &str| {
        v[key].as_f64().unwrap_or_else(|| panic!("{key} in {v}"))
    };
    let point = |v: &serde_json::Value| {
        let a: Vec<f64> = serde_json::from_value(v["a_mm"].clone()).unwrap();
        Vector3::new(a[0], a[1], a[2])
    };
    let errors = [
        (number(&m, "length_mm") - number(&truth, "length_mm")).abs(),
        (number(&m, "width_mm") - number(&truth, "width_mm")).abs(),
        (number(&m, "height_mm") - number(&truth, "height_mm")).abs(),
        (point(&m) - point(&truth)).norm(),
        (number(&m, "omega_deg") - number(&truth, "omega_deg")).abs(),
    ];
    let readme = readme_errors();
    // The README prints 0.01 mm and 0.001 deg: a figure that rounds to 0 bounds at that digit.
    let last_digit = [0.01, 0.01, 0.01, 0.01, 0.001];
    for (k, figure) in ["length", "width", "height", "A", "omega"]
        .iter()
        .enumerate()
    {
        let bound = (2.0 * readme[k]).max(last_digit[k]);
        assert!(
            errors[k] <= bound,
            "{figure}: error {} against the README's {} (bound {bound}); measured {m}, truth {truth}",
            errors[k],
            readme[k]
        );
    }
}
