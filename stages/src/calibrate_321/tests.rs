use super::synth::{generate, Generated, Sweep, MODE_025_25HZ, MODE_05_50HZ};
use super::*;

fn stage(options: Value) -> Calibrate321 {
    let config: Calibrate321Config = serde_json::from_value(options).expect("options");
    Calibrate321::new(config, &BuildContext::default()).expect("stage")
}

fn run_cloud(stage: &Calibrate321, cloud: PointCloud) -> Result<Calibration, StageError> {
    let out = stage.run(&Input::single(Output::cloud(cloud)), &RunContext::default())?;
    Ok(out.calibration.expect("calibration port").as_ref().clone())
}

/// (rotation error deg, origin error mm, range offset error mm) against the truth.
fn errors(cal: &Calibration, truth: &Generated, bias_m: f64) -> (f64, f64, f64) {
    let est = cal.rotation_from_world();
    let r_est = est.fixed_view::<3, 3>(0, 0).into_owned();
    let r_true = truth
        .rotation_from_world
        .fixed_view::<3, 3>(0, 0)
        .into_owned();
    let cos = (((r_est.transpose() * r_true).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    let origin =
        (cal.origin_in_rotation() - truth.rotation_from_world.fixed_view::<3, 1>(0, 3)).norm();
    (
        cos.acos().to_degrees(),
        origin * 1e3,
        (cal.range_offset_m - bias_m).abs() * 1e3,
    )
}

fn paper_t_rw() -> Matrix4<f64> {
    Matrix4::new(
        0.017, -0.998, 0.010, 1.745167, -0.999, -0.017, -0.017, 1.180291, 0.017, -0.009, -0.999,
        2.693927, 0.0, 0.0, 0.0, 1.0,
    )
}

#[test]
fn paper_plane_equations_through_the_stage() {
    // Equations (4)-(6), converted from mm to m (d / 1000).
    let s = stage(json!({
        "planes": {
            "ground": [-0.009, 0.017, 0.998, -2.696908],
            "board_x": [0.999, 0.017, 0.042, -1.875577],
            "board_y": [-0.017, 0.999, 0.028, -1.225352],
        }
    }));
    assert!(s.ports().inputs.is_empty());
    let out = s.run(&Input::default(), &RunContext::default()).unwrap();
    let cal = out.calibration.unwrap();
    let o2 = cal.origin_in_rotation() * 1e3;
    assert!(
        (o2 - Vector3::new(1745.17, 1180.29, 2693.93)).norm() < 5.0,
        "o2 {o2:?}"
    );
    let (t, printed) = (cal.rotation_from_world(), paper_t_rw());
    for i in 0..3 {
        for j in 0..3 {
            assert!((t[(i, j)] - printed[(i, j)]).abs() < 0.002, "({i},{j})");
        }
    }
    let angles = &cal.diagnostics["angles_between_planes_deg"];
    for key in ["ground_board_x", "ground_board_y", "board_x_board_y"] {
        let a = angles[key].as_f64().unwrap();
        assert!(
            a > 85.0 && a < 90.0,
            "{key} = {a}: the paper's planes are not quite perpendicular"
        );
    }
    // Swapping the two boards is refused with its own message.
    let swapped = stage(json!({
        "planes": {
            "ground": [-0.009, 0.017, 0.998, -2.696908],
            "board_x": [-0.017, 0.999, 0.028, -1.225352],
            "board_y": [0.999, 0.017, 0.042, -1.875577],
        }
    }));
    let e = swapped
        .run(&Input::default(), &RunContext::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("wrong way round"), "{e}");
}

#[test]
fn paper_point_pairs_through_the_stage() {
    let s = stage(json!({
        "point_pairs": [
            { "name": "o2", "world_m": [0.0, 0.0, 0.0], "rotation_m": [1.74517, 1.18029, 2.69393] },
            { "name": "E", "world_m": [1.16895, 0.0, 0.0], "rotation_m": [1.76464, 0.01168, 2.71434] },
            { "name": "F", "world_m": [0.0, 1.72822, 0.0], "rotation_m": [0.01727, 1.15121221, 2.67768] },
            { "name": "G", "world_m": [0.0, 0.0, 2.66777], "rotation_m": [1.77102, 1.13413, 0.02668] },
        ]
    }));
    let cal = s
        .run(&Input::default(), &RunContext::default())
        .unwrap()
        .calibration
        .unwrap();
    let linear = from_rows_value(&cal.diagnostics["linear_rotation_from_world"]);
    let printed = paper_t_rw();
    for i in 0..3 {
        for j in 0..3 {
            assert!(
                (linear[(i, j)] - printed[(i, j)]).abs() < 0.002,
                "({i},{j})"
            );
            // The orthonormalised pose stays close to the printed matrix too.
            assert!(
                (cal.rotation_from_world()[(i, j)] - printed[(i, j)]).abs() < 0.003,
                "pose ({i},{j})"
            );
        }
        assert!(
            (linear[(i, 3)] - printed[(i, 3)]).abs() < 1e-5,
            "translation {i} within 0.01 mm"
        );
    }
    cal.check().unwrap();
    // Too few pairs and coplanar pairs are refused up front / at run time.
    let few: Result<Calibrate321Config, _> = serde_json::from_value(
        json!({ "point_pairs": [{ "world_m": [0, 0, 0], "rotation_m": [0, 0, 0] }] }),
    );
    let e = Calibrate321::new(few.unwrap(), &BuildContext::default())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("point_pairs") && e.contains("at least 4"), "{e}");
}

fn from_rows_value(v: &Value) -> Matrix4<f64> {
    let rows: bedscan_pipeline::calibration::Rows4 = serde_json::from_value(v.clone()).unwrap();
    bedscan_pipeline::calibration::from_rows(&rows)
}

/// The calibration accuracy targets (rotation 0.02 deg, origin 2 mm, range offset 1 mm) on a few seeds of both modes, with and without a 20 mm bias (the full
/// sweep with more seeds is `accuracy_sweep`, ignored by default).
#[test]
fn synthetic_sweeps_meet_the_accuracy_targets() {
    let s = stage(json!({}));
    for (seed, mode) in [(1, MODE_025_25HZ), (2, MODE_05_50HZ)] {
        for bias in [0.0, 0.02] {
            let truth = generate(&Sweep::new(seed, mode, bias));
            let cal = run_cloud(&s, truth.cloud.clone()).unwrap();
            let (rot, origin, offset) = errors(&cal, &truth, bias);
            assert!(
                rot <= 0.02,
                "seed {seed} bias {bias}: rotation error {rot} deg"
            );
            assert!(
                origin <= 2.0,
                "seed {seed} bias {bias}: origin error {origin} mm"
            );
            assert!(
                offset <= 1.0,
                "seed {seed} bias {bias}: offset error {offset} mm"
            );
            assert!(cal.range_offset_sigma_m > 0.0 && cal.range_offset_sigma_m < 0.001);
            // The reported uncertainty is not wildly optimistic.
            let sigma_origin = cal.diagnostics["sigma"]["origin_total_mm"]
                .as_f64()
                .unwrap();
            assert!(
                sigma_origin > 0.0 && origin <= 6.0 * sigma_origin + 0.3,
                "origin error {origin} mm vs sigma {sigma_origin} mm"
            );
        }
    }
}

#[test]
fn without_offset_estimation_a_bias_moves_the_frame() {
    // The control for the test above: the same 20 mm bias, not estimated, is visible.
    let truth = generate(&Sweep::new(3, MODE_05_50HZ, 0.02));
    let cal = run_cloud(
        &stage(json!({ "estimate_range_offset": false })),
        truth.cloud.clone(),
    )
    .unwrap();
    let (_, origin, _) = errors(&cal, &truth, 0.02);
    assert!(
        origin > 5.0,
        "a 20 mm bias left uncorrected should move o2 by more than 5 mm, got {origin}"
    );
    assert_eq!(cal.range_offset_m, 0.0);
}

/// The true normals in R of board 2 and board 3: board 2 is near the W plane y = 0, board 3
/// near x = 0, so their normals are W's y and x.
fn true_board_normals(truth: &Generated) -> (Vector3<f64>, Vector3<f64>) {
    let r = truth
        .rotation_from_world
        .fixed_view::<3, 3>(0, 0)
        .into_owned();
    (r * Vector3::y(), r * Vector3::x())
}

/// The stage with these board hints (board 2's, then board 3's).
fn hinted(board_x: Vector3<f64>, board_y: Vector3<f64>) -> Calibrate321 {
    stage(json!({
        "board_x_hint": [board_x.x, board_x.y, board_x.z],
        "board_y_hint": [board_y.x, board_y.y, board_y.z],
    }))
}

#[test]
fn board_hints_select_the_boards_and_a_swap_is_refused() {
    let truth = generate(&Sweep::new(4, MODE_05_50HZ, 0.0));
    let (nx, ny) = true_board_normals(&truth);
    let cal = run_cloud(&hinted(nx, ny), truth.cloud.clone()).unwrap();
    let (rot, origin, _) = errors(&cal, &truth, 0.0);
    assert!(rot < 0.02 && origin < 2.0);
    assert_eq!(
        cal.diagnostics["planes"][1]["plane_id"],
        json!(truth.board_ids[0])
    );
    let e = run_cloud(&hinted(ny, nx), truth.cloud.clone())
        .unwrap_err()
        .to_string();
    assert!(e.contains("wrong way round"), "{e}");
}

#[test]
fn a_missing_board_is_named() {
    let mut sweep = Sweep::new(5, MODE_05_50HZ, 0.0);
    sweep.without_board_y = true;
    let truth = generate(&sweep);
    let e = run_cloud(&stage(json!({})), truth.cloud.clone())
        .unwrap_err()
        .to_string();
    // The error lists the candidates and says which options pick the target.
    assert!(
        e.contains("a board is missing") && e.contains("board candidates: #"),
        "{e}"
    );
    assert!(
        e.contains("board_x_hint") && e.contains("crop") && e.contains("max_planes"),
        "{e}"
    );
    let (nx, ny) = true_board_normals(&truth);
    let e = run_cloud(&hinted(nx, ny), truth.cloud)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("a board is missing: no two planes matching board_x_hint and board_y_hint"),
        "{e}"
    );
}

#[test]
fn a_weak_target_is_named_and_can_fail_the_calibration() {
    let truth = generate(&Sweep::new(7, MODE_05_50HZ, 0.0));
    let cal = run_cloud(&stage(json!({})), truth.cloud.clone()).unwrap();
    let sigma = &cal.diagnostics["sigma"];
    let axis_deg = ["x", "y", "z"]
        .map(|a| sigma["axes_deg"][a].as_f64().unwrap())
        .into_iter()
        .fold(0.0, f64::max);
    let origin_mm = sigma["origin_total_mm"].as_f64().unwrap();
    let warnings = |options: Value| -> Vec<String> {
        let cal = run_cloud(&stage(options), truth.cloud.clone()).unwrap();
        serde_json::from_value(cal.diagnostics["warnings"].clone()).unwrap()
    };
    let loose =
        json!({ "max_axis_sigma_deg": 2.0 * axis_deg, "max_origin_sigma_mm": 2.0 * origin_mm });
    assert!(warnings(loose).is_empty());
    let tight =
        json!({ "max_axis_sigma_deg": 0.5 * axis_deg, "max_origin_sigma_mm": 0.5 * origin_mm });
    let w = warnings(tight.clone());
    assert_eq!(w.len(), 2, "{w:?}");
    // W's yaw rests on board 2 alone, so the worst axis is blamed on it.
    assert!(
        w[0].contains("max_axis_sigma_deg") && w[0].contains("from plane 2 (board over x)"),
        "{w:?}"
    );
    assert!(w[1].contains("max_origin_sigma_mm"), "{w:?}");
    let mut failing = tight;
    failing["weak_target"] = json!("fail");
    let e = run_cloud(&stage(failing), truth.cloud.clone())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("weak_target is `fail`") && e.contains("max_axis_sigma_deg"),
        "{e}"
    );
}

#[test]
fn boards_that_are_not_at_right_angles_are_not_a_target() {
    let mut sweep = Sweep::new(6, MODE_05_50HZ, 0.0);
    sweep.without_board_y = true;
    sweep.extra_board_deg = Some(8.0);
    let truth = generate(&sweep);
    let e = run_cloud(&stage(json!({})), truth.cloud)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("a board is missing") && e.contains("not at right angles"),
        "{e}"
    );
}

#[test]
fn a_third_board_at_60_deg_is_rejected_with_its_reason() {
    let mut sweep = Sweep::new(7, MODE_05_50HZ, 0.0);
    sweep.extra_board_deg = Some(60.0);
    let truth = generate(&sweep);
    let extra = truth
        .cloud
        .plane_id
        .as_ref()
        .unwrap()
        .iter()
        .filter(|&&id| id == 4)
        .count();
    assert!(extra > 1000, "the extra board is seen ({extra} points)");
    let cal = run_cloud(&stage(json!({})), truth.cloud.clone()).unwrap();
    let (rot, origin, _) = errors(&cal, &truth, 0.0);
    assert!(rot < 0.02 && origin < 2.0, "{rot} deg, {origin} mm");
    let rejected = cal.diagnostics["rejected_planes"].as_array().unwrap();
    assert_eq!(rejected.len(), 1, "{rejected:?}");
    assert_eq!(rejected[0]["plane_id"], json!(4));
    let reason = rejected[0]["reason"].as_str().unwrap();
    assert!(reason.contains("not at right angles"), "{reason}");
}

/// A concave corner of two hanging boards is a target; a second one in view is ambiguous
/// (the error lists both pairs and says what picks one: a crop, since both have the same
/// normals).
#[test]
fn a_second_target_is_ambiguous() {
    let truth = generate(&Sweep::new(8, MODE_05_50HZ, 0.0));
    // A copy of the two boards' points, shifted 1 m along W's -x axis (in R), as a second
    // complete target hanging beside the first, over ground the sweep sees.
    let shift = truth
        .rotation_from_world
        .fixed_view::<3, 3>(0, 0)
        .column(0)
        .into_owned()
        * -1.0;
    let mut cloud = truth.cloud.clone();
    let ids = cloud.plane_id.as_ref().unwrap().to_vec();
    let boards: Vec<usize> = (0..cloud.len()).filter(|&i| ids[i] >= 2).collect();
    let mut pts: Vec<Vector3<f64>> = (0..cloud.len()).map(|i| cloud.point(i)).collect();
    pts.extend(boards.iter().map(|&i| cloud.point(i) + shift));
    let mut new_ids = ids.clone();
    new_ids.extend(boards.iter().map(|&i| ids[i] + 2));
    let copy = |col: &Option<std::sync::Arc<[f32]>>| {
        col.as_ref().map(|c| {
            let mut v = c.to_vec();
            v.extend(boards.iter().map(|&i| c[i]));
            v.into()
        })
    };
    let (alpha, theta, range) = (
        copy(&cloud.alpha_deg),
        copy(&cloud.beam_angle_deg),
        copy(&cloud.range_m),
    );
    cloud = PointCloud::from_points(Frame::Rotation, &pts);
    cloud.alpha_deg = alpha;
    cloud.beam_angle_deg = theta;
    cloud.range_m = range;
    cloud.plane_id = Some(new_ids.into());
    let e = match run_cloud(&stage(json!({})), cloud.clone()) {
        Ok(cal) => panic!("{:#}", cal.diagnostics["rejected_planes"]),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("boards ambiguous: 2 pairs"), "{e}");
    assert!(e.contains("board_x_hint") && e.contains("crop"), "{e}");
}

#[test]
fn bad_inputs_and_options_are_clear_errors() {
    let plain = PointCloud::from_points(Frame::Rotation, &[Vector3::zeros(); 3]);
    let e = run_cloud(&stage(json!({})), plain.clone())
        .unwrap_err()
        .to_string();
    assert!(e.contains("plane_id") && e.contains("ransac_planes"), "{e}");
    let e = run_cloud(&stage(json!({})), plain.with_plane_ids(vec![1, 1, 1]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("alpha_deg"), "{e}");
    let mut beams = plain.with_plane_ids(vec![1, 1, 1]);
    beams.alpha_deg = Some(vec![0.0; 3].into());
    beams.beam_angle_deg = Some(vec![90.0; 3].into());
    let e = run_cloud(&stage(json!({})), beams).unwrap_err().to_string();
    assert!(e.contains("plane 1 (ground) missing"), "{e}");
    let mut world = plain.clone();
    world.frame = Frame::World;
    assert!(run_cloud(&stage(json!({})), world)
        .unwrap_err()
        .to_string()
        .contains("frame W"));
    let config: Calibrate321Config =
        serde_json::from_value(json!({ "board_x_hint": [0, 1, 0] })).unwrap();
    let e = Calibrate321::new(config, &BuildContext::default())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("board_y_hint"), "{e}");
    let config: Calibrate321Config =
        serde_json::from_value(json!({ "ground_hint": [0, 0, 0] })).unwrap();
    assert!(Calibrate321::new(config, &BuildContext::default())
        .err()
        .unwrap()
        .to_string()
        .contains("ground_hint"));
    assert!(
        serde_json::from_value::<Calibrate321Config>(json!({ "groud_hint": [0, 0, 1] })).is_err()
    );
}

#[test]
fn writes_a_calibration_file_that_loads_back() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cal").join("calibration.yaml");
    let truth = generate(&Sweep::new(8, MODE_025_25HZ, 0.015));
    let s = stage(json!({ "output": path.to_str().unwrap() }));
    let cal = run_cloud(&s, truth.cloud).unwrap();
    let back = Calibration::load(&path).unwrap();
    assert!(
        (back.world_from_rotation() - cal.world_from_rotation())
            .abs()
            .max()
            < 1e-12
    );
    assert_eq!(back.range_offset_m, cal.range_offset_m);
    for key in [
        "planes",
        "angles_between_planes_deg",
        "special_points",
        "paper_angles",
        "sigma",
        "range_offset",
    ] {
        assert!(
            !back.diagnostics[key].is_null(),
            "diagnostics.{key} missing"
        );
    }
    for name in ["o2", "E", "F", "G"] {
        assert!(back.diagnostics["special_points"][name]["rotation_mm"].is_array());
    }
    // The world special points sit on W's axes at the configured distances.
    assert_eq!(
        back.diagnostics["special_points"]["F"]["world_mm"],
        json!([0.0, 1000.0, 0.0])
    );
}

/// The accuracy runner: `cargo test -p bedscan-stages --release calibrate_321::tests::accuracy_sweep -- --ignored --nocapture`.
/// Full-rate sweeps (12 deg/s), 6 seeds x 2 modes x {0, 20 mm} bias; prints worst cases and
/// the reported uncertainties, and asserts the issue's limits.
#[test]
#[ignore]
fn accuracy_sweep() {
    let s = stage(json!({}));
    let mut worst = [0.0f64; 3];
    for mode in [MODE_025_25HZ, MODE_05_50HZ] {
        for bias in [0.0, 0.02] {
            for seed in 10..16 {
                let mut sweep = Sweep::new(seed, mode, bias);
                sweep.rate_deg_s = 12.0;
                let truth = generate(&sweep);
                let n = truth.cloud.len();
                let start = std::time::Instant::now();
                let cal = run_cloud(&s, truth.cloud.clone()).unwrap();
                let elapsed = start.elapsed();
                let (rot, origin, offset) = errors(&cal, &truth, bias);
                let sigma = &cal.diagnostics["sigma"];
                println!(
                    "mode {:>4} beams bias {:>2} mm seed {seed}: {n} points, {elapsed:.2?}; rotation {rot:.5} deg (sigma axes {}), origin {origin:.3} mm (sigma {} mm), offset error {offset:.3} mm (sigma {:.3} mm)",
                    mode.0,
                    bias * 1e3,
                    sigma["axes_deg"],
                    sigma["origin_total_mm"],
                    cal.range_offset_sigma_m * 1e3
                );
                worst = elementwise_max(worst, [rot, origin, offset]);
            }
        }
    }
    assert_within_issue_limits("worst", worst);
}

/// The shipped `pipelines/paper-table2.yaml` reproduces the paper (params substituted the
/// simple way: the pipeline engine is not needed for two source stages).
#[test]
fn shipped_paper_pipeline_reproduces_section_4_1() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../pipelines/paper-table2.yaml"
    );
    let doc: serde_json::Value =
        serde_yaml_ng::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let stages = doc["stages"].as_object().unwrap();
    assert_eq!(stages.len(), 2);
    for (id, options) in stages {
        let mut options = options.clone();
        let map = options.as_object_mut().unwrap();
        assert_eq!(map.remove("type"), Some(json!("calibrate_321")));
        map.remove("output"); // a ${param}: not written here
        let cal = stage(options)
            .run(&Input::default(), &RunContext::default())
            .unwrap()
            .calibration
            .unwrap();
        let (t, printed) = (cal.rotation_from_world(), paper_t_rw());
        let tolerance_mm = if id == "from_equations" { 5.0 } else { 0.01 };
        let o2_mm = cal.origin_in_rotation() * 1e3;
        assert!(
            (o2_mm - Vector3::new(1745.167, 1180.291, 2693.927)).norm() < tolerance_mm,
            "{id}: o2 {o2_mm:?}"
        );
        for i in 0..3 {
            for j in 0..3 {
                assert!(
                    (t[(i, j)] - printed[(i, j)]).abs() < 0.003,
                    "{id} ({i},{j})"
                );
            }
        }
    }
}

/// End to end on the simulator (`bedscan-sim`): the paper's lab scene is simulated to a
/// CoLa-B capture + encoder log, decoded and deskewed by the real stages, and the points get
/// the plane of the nearest true plane within 40 mm of it (as a RANSAC would label them; the
/// `ransac_planes` stage is another engineer's). Returns (rotation deg, origin mm, offset mm,
/// reported origin sigma mm).
fn simulated_errors(
    mode: bedscan_sim::Mode,
    seed: u64,
    bias_m: f64,
    rate_deg_s: f64,
) -> (f64, f64, f64, f64) {
    use crate::decode_sick::DecodeSick;
    use crate::deskew::Deskew;
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../pipelines/scenes/paper-lab-calibration.yaml"
    );
    let mut scene = bedscan_sim::Scene::load(std::path::Path::new(path)).unwrap();
    scene.sensor.mode = mode;
    scene.seed = seed;
    scene.range.bias_m = bias_m;
    scene.range.dust_fraction = 0.01;
    scene.platform.rate_deg_s = rate_deg_s;
    let sim = bedscan_sim::simulate(&scene).unwrap();
    let dir = tempfile::tempdir().unwrap();
    sim.write_dir(dir.path()).unwrap();
    let ctx = BuildContext::default();
    let decode = DecodeSick::new(
        serde_json::from_value(json!({ "file": dir.path().join("capture.cola") })).unwrap(),
        &ctx,
    )
    .unwrap();
    let decoded = decode
        .run(&Input::default(), &RunContext::default())
        .unwrap();
    let deskew_options = json!({ "encoder_log": dir.path().join("encoder.csv"), "r_m": scene.sensor.r_m, "range_offset_m": 0.0 });
    let deskew = Deskew::new(serde_json::from_value(deskew_options).unwrap(), &ctx).unwrap();
    let cloud = deskew
        .run(&Input::single(decoded), &RunContext::default())
        .unwrap()
        .cloud
        .unwrap();
    let target = sim.truth.calibration_target.clone().unwrap();
    let planes: Vec<Plane> = target
        .planes_r
        .iter()
        .map(|p| Plane {
            normal: Vector3::from(p.normal),
            offset: p.offset_m,
        })
        .collect();
    let ids: Vec<u16> = (0..cloud.len())
        .map(|i| {
            let p = cloud.point(i);
            let (k, d) = planes
                .iter()
                .enumerate()
                .map(|(k, pl)| (k, pl.distance(&p).abs()))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap();
            if d < 0.04 + bias_m {
                k as u16 + 1
            } else {
                0
            }
        })
        .collect();
    let cal = run_cloud(&stage(json!({})), cloud.with_plane_ids(ids)).unwrap();
    let truth = Generated {
        cloud: PointCloud::from_points(Frame::Rotation, &[]),
        rotation_from_world: bedscan_pipeline::calibration::from_rows(
            &sim.truth.rotation_from_world,
        ),
        board_ids: [2, 3],
    };
    let (rot, origin, offset) = errors(&cal, &truth, bias_m);
    (
        rot,
        origin,
        offset,
        cal.diagnostics["sigma"]["origin_total_mm"]
            .as_f64()
            .unwrap(),
    )
}

#[test]
fn simulated_paper_lab_sweep_meets_the_targets() {
    let (rot, origin, offset, sigma) =
        simulated_errors(bedscan_sim::Mode::Hz50Step05, 2019, 0.02, 12.0);
    assert!(
        rot <= 0.02 && origin <= 2.0 && offset <= 1.0,
        "rotation {rot} deg, origin {origin} mm (sigma {sigma}), offset {offset} mm"
    );
}

/// `cargo test -p bedscan-stages --release simulated_accuracy_sweep -- --ignored --nocapture`
#[test]
#[ignore]
fn simulated_accuracy_sweep() {
    let mut worst = [0.0f64; 3];
    for mode in [
        bedscan_sim::Mode::Hz25Step025,
        bedscan_sim::Mode::Hz50Step05,
    ] {
        for bias in [0.0, 0.02] {
            for seed in 1..6 {
                let (rot, origin, offset, sigma) = simulated_errors(mode, seed, bias, 12.0);
                println!("sim {mode:?} bias {} mm seed {seed}: rotation {rot:.5} deg, origin {origin:.3} mm (sigma {sigma} mm), offset error {offset:.3} mm", bias * 1e3);
                worst = elementwise_max(worst, [rot, origin, offset]);
            }
        }
    }
    assert_within_issue_limits("sim worst", worst);
}

fn elementwise_max(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| a[i].max(b[i]))
}

/// Prints the worst rotation (deg), origin (mm) and offset (mm) errors and checks them against
/// the accuracy limits of the calibration issue (0.02 deg, 2 mm, 1 mm).
fn assert_within_issue_limits(label: &str, worst: [f64; 3]) {
    println!(
        "{label}: rotation {:.5} deg, origin {:.3} mm, offset {:.3} mm",
        worst[0], worst[1], worst[2]
    );
    assert!(worst[0] <= 0.02 && worst[1] <= 2.0 && worst[2] <= 1.0);
}

/// A 20 mm thick board 4 m wide, 3 m from the scanner: the beams that hit its edge faces are
/// dropped, the face's inner points are kept, and the cut does not select range errors of one
/// sign (each point is placed where its beam meets the plane).
#[test]
fn a_boards_edge_faces_are_left_out_without_biasing_the_face() {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let noise = Normal::new(0.0, 0.012).unwrap();
    // The face is the plane y = 3 (seen from R's origin), the board behind it to y = 3.02.
    let (mut points, mut truth_error, mut on_edge) = (vec![], vec![], vec![]);
    let mut push = |p: Vector3<f64>, edge: bool, rng: &mut rand_chacha::ChaCha8Rng| {
        let e = noise.sample(rng);
        points.push(p + p.normalize() * e);
        truth_error.push(e);
        on_edge.push(edge);
    };
    for i in 0..=200 {
        for j in 0..=100 {
            let (x, z) = (-2.0 + 0.02 * i as f64, 0.02 * j as f64 - 1.0);
            push(Vector3::new(x, 3.0, z), false, &mut rng);
        }
        // The top edge face (the side face at x = 2 follows).
        for t in [0.004, 0.01, 0.016] {
            push(
                Vector3::new(-2.0 + 0.02 * i as f64, 3.0 + t, 1.0),
                true,
                &mut rng,
            );
        }
    }
    for j in 0..=100 {
        for t in [0.004, 0.01, 0.016] {
            push(
                Vector3::new(2.0, 3.0 + t, 0.02 * j as f64 - 1.0),
                true,
                &mut rng,
            );
        }
    }
    let f32s = |axis: usize| points.iter().map(|p| p[axis] as f32).collect::<Vec<_>>();
    let (x, y, z) = (f32s(0), f32s(1), f32s(2));
    // Beam angles of each direction d = Rz(alpha) (0, cos theta, sin theta).
    let alpha: Vec<f32> = points
        .iter()
        .map(|p| (-p.x).atan2(p.y).to_degrees() as f32)
        .collect();
    let theta: Vec<f32> = points
        .iter()
        .map(|p| (p.z / p.norm()).asin().to_degrees() as f32)
        .collect();
    let beams = Beams {
        x: &x,
        y: &y,
        z: &z,
        directions: Some((&alpha, &theta)),
    };
    let board = Candidate {
        plane_id: 2,
        indices: (0..points.len() as u32).collect(),
        normal: Vector3::y(),
        offset: 3.0,
        centroid: Vector3::new(0.0, 3.0, 0.0),
        extent_m: [4.0, 2.0],
    };
    let kept = away_from_outline(&beams, &board, &Vector3::z(), 0.03);
    assert!(kept.iter().all(|&i| !on_edge[i as usize]));
    let kept_set: std::collections::HashSet<u32> = kept.iter().copied().collect();
    for (i, p) in points.iter().enumerate() {
        let inner = !on_edge[i] && p.x.abs() < 1.8 && p.z.abs() < 0.8;
        assert!(
            !inner || kept_set.contains(&(i as u32)),
            "inner point {i} dropped"
        );
    }
    let mean_error = kept.iter().map(|&i| truth_error[i as usize]).sum::<f64>() / kept.len() as f64;
    // 1-sigma of the mean of ~19,000 errors of 12 mm is 0.09 mm.
    assert!(
        mean_error.abs() < 0.3e-3,
        "mean range error of kept points {mean_error}"
    );
    // No margin, no cut.
    assert_eq!(
        away_from_outline(&beams, &board, &Vector3::z(), 0.0).len(),
        points.len()
    );
}
