//! The shipped scenes and the truth: every scene loads, the scenes of one bay share the
//! mounting, and truth.json's values equal the geometry by frames.md's definitions.

use std::path::PathBuf;

use bedscan_pipeline::calibration::from_rows;
use bedscan_sim::scene::{Board, Object};
use bedscan_sim::world::World;
use bedscan_sim::{simulate, Scene};
use nalgebra::{Matrix4, Vector3, Vector4};

fn scenes_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../pipelines/scenes")
}

fn load(name: &str) -> Scene {
    Scene::load(&scenes_dir().join(name)).unwrap_or_else(|e| panic!("{e}"))
}

/// A shipped scene cut to a short sweep so the test stays fast.
fn short(name: &str, seconds: f64) -> Scene {
    let mut s = load(name);
    s.platform.end_angle_deg = None;
    s.platform.duration_s = Some(seconds);
    s
}

#[test]
fn every_shipped_scene_loads_and_round_trips() {
    let mut names: Vec<_> = std::fs::read_dir(scenes_dir())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .filter(|n| n.ends_with(".yaml"))
        .collect();
    names.sort();
    assert!(names.len() >= 6, "{names:?}");
    for name in names {
        let scene = load(&name);
        let back =
            Scene::from_yaml_str(&scene.to_yaml_string()).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(back, scene, "{name} round-trips through YAML");
    }
}

#[test]
fn scenes_of_one_site_share_the_mounting_and_the_calibration_target_defines_w_as_designed() {
    for (calibration, trucks) in [
        (
            "paper-lab-calibration.yaml",
            &["paper-lab-foam-bed.yaml"][..],
        ),
        (
            "bay-calibration.yaml",
            &[
                "bay-light-truck.yaml",
                "bay-heavy-truck.yaml",
                "bay-foam-bed.yaml",
                "bench-heavy-truck-25s.yaml",
                "bay-calibration-gantry.yaml",
                "bay-calibration-walls.yaml",
                "bay-calibration-parked-truck.yaml",
                "bay-calibration-second-boards.yaml",
            ][..],
        ),
    ] {
        let cal = load(calibration);
        let cal_world = World::build(&cal).unwrap();
        // The boards' faces pass through W's x and y axes, so the W that frames.md builds
        // from the target is the scene frame: world_from_rotation equals the mounting.
        let w = cal_world.world_from_rotation();
        assert!(
            (w - cal_world.scene_from_rotation).abs().max() < 1e-12,
            "{calibration}"
        );
        assert!(
            (cal_world.world_from_scene - Matrix4::identity())
                .abs()
                .max()
                < 1e-12
        );
        for truck in trucks {
            let t = load(truck);
            assert_eq!(
                t.mounting, cal.mounting,
                "{truck} shares {calibration}'s mounting"
            );
            assert_eq!(t.sensor.r_m, cal.sensor.r_m);
            let tw = World::build(&t).unwrap().world_from_rotation();
            assert!((tw - w).abs().max() < 1e-15, "{truck}");
        }
    }
}

#[test]
fn paper_lab_mounting_matches_the_papers_transform() {
    // The paper's printed T_RW (section 4.1) has o2 = (1745.167, 1180.291, 2693.927) mm and
    // columns close to (0,-1,0), (-1,0,0), (0,0,-1); the lab scene reproduces it to ~1 deg.
    let truth = simulate(&short("paper-lab-calibration.yaml", 0.05))
        .unwrap()
        .truth;
    let rw = from_rows(&truth.rotation_from_world);
    let o2 = rw.fixed_view::<3, 1>(0, 3);
    assert!(
        (o2 - Vector3::new(1.745167, 1.180291, 2.693927)).norm() < 0.002,
        "{o2}"
    );
    let printed = Matrix4::new(
        0.017, -0.998, 0.010, 0.0, -0.999, -0.017, -0.017, 0.0, 0.017, -0.009, -0.999, 0.0, 0.0,
        0.0, 0.0, 1.0,
    );
    let rot_err = (rw.fixed_view::<3, 3>(0, 0) - printed.fixed_view::<3, 3>(0, 0))
        .abs()
        .max();
    assert!(rot_err < 0.002, "{rot_err}");
    let target = truth.calibration_target.unwrap();
    assert!(
        (target.board_angle_deg - 90.0).abs() > 0.3,
        "the target is not quite perpendicular"
    );
    assert!((Vector3::from(target.origin_r_m) - o2).norm() < 1e-12);
    // The planes in W are the ground z = 0 and two planes through the x and y axes.
    let [g, p2, p3] = &target.planes_w;
    assert!((Vector3::from(g.normal) - Vector3::z()).norm() < 1e-12 && g.offset_m.abs() < 1e-12);
    assert!(
        p2.offset_m.abs() < 1e-12 && p2.normal[0].abs() < 1e-12,
        "x axis lies in plane 2"
    );
    assert!(p3.offset_m.abs() < 1e-12);
    // Planes in R agree with planes in W through the true transform.
    for (pr, pw) in target.planes_r.iter().zip(&target.planes_w) {
        let wr = from_rows(&truth.world_from_rotation);
        let (nr, nw) = (Vector3::from(pr.normal), Vector3::from(pw.normal));
        assert!((wr.fixed_view::<3, 3>(0, 0) * nr - nw).norm() < 1e-12);
        // A point of the plane in R maps onto the plane in W.
        let p_r = nr * pr.offset_m;
        let p_w = wr * Vector4::new(p_r.x, p_r.y, p_r.z, 1.0);
        assert!((nw.dot(&p_w.xyz()) - pw.offset_m).abs() < 1e-12);
    }
}

#[test]
fn a_yawed_x_board_moves_w_with_it() {
    // W's x axis is the ground line of the x board: yawing that board by 2 deg about W's
    // origin rotates the W that frames.md builds by 2 deg, and truth follows the geometry.
    let mut scene = short("bay-calibration.yaml", 0.05);
    for o in &mut scene.objects {
        if let Object::CalibrationTarget(t) = o {
            t.x_board = Board {
                yaw_deg: 2.0,
                ..t.x_board.clone()
            };
            t.y_board.yaw_deg = 0.0;
        }
    }
    let world = World::build(&scene).unwrap();
    let ws = world.world_from_scene;
    let expected = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), -2f64.to_radians());
    assert!(
        (ws.fixed_view::<3, 3>(0, 0) - expected.matrix())
            .abs()
            .max()
            < 1e-12
    );
    assert!(
        ws.fixed_view::<3, 1>(0, 3).norm() < 1e-12,
        "the origin stays"
    );
}

#[test]
fn bed_truth_equals_the_geometry() {
    // The paper's foam model: Table 3's true values.
    let truth = simulate(&short("paper-lab-foam-bed.yaml", 0.05))
        .unwrap()
        .truth;
    let bed = truth.bed.expect("a truck scene has a bed");
    let f = &bed.figures;
    assert_eq!(bed.truck_kind, "foam_bed");
    for (got, want) in f.a_mm.iter().zip([2371.2, 1214.3, 0.0]) {
        assert!((got - want).abs() < 1e-9, "A = {:?}", f.a_mm);
    }
    assert!((f.length_mm - 2009.5).abs() < 1e-9, "{}", f.length_mm);
    assert!((f.width_mm - 1812.4).abs() < 1e-9, "{}", f.width_mm);
    assert!((f.height_mm - 502.3).abs() < 1e-9, "{}", f.height_mm);
    assert!((f.omega_deg - 0.02).abs() < 1e-9, "{}", f.omega_deg);
    // A front-left, B rear-left, C rear-right, D front-right: left = z x forward.
    let (a, b, c, d) = (
        Vector3::from(f.a_mm),
        Vector3::from(f.b_mm),
        Vector3::from(f.c_mm),
        Vector3::from(f.d_mm),
    );
    let forward = Vector3::from(bed.forward_w);
    let left = Vector3::z().cross(&forward);
    assert!(
        (a - b).normalize().dot(&forward) > 0.999_999
            && (d - c).normalize().dot(&forward) > 0.999_999
    );
    assert!(
        (a - d).normalize().dot(&left) > 0.999_999 && (b - c).normalize().dot(&left) > 0.999_999
    );

    // Light truck: raised floor, omega from the heading, corners on the floor top.
    let truth = simulate(&short("bay-light-truck.yaml", 0.05))
        .unwrap()
        .truth;
    let f = truth.bed.unwrap().figures;
    assert!((f.omega_deg - 0.7).abs() < 1e-9, "{}", f.omega_deg);
    assert!((f.length_mm - 4200.0).abs() < 1e-9 && (f.width_mm - 2100.0).abs() < 1e-9);
    assert!((f.height_mm - 500.0).abs() < 1e-9);
    for p in [f.a_mm, f.b_mm, f.c_mm, f.d_mm] {
        assert!((p[2] - 1000.0).abs() < 1e-9, "floor top at 1.0 m: {p:?}");
    }
    let truth = simulate(&short("bay-heavy-truck.yaml", 0.05))
        .unwrap()
        .truth;
    let f = truth.bed.unwrap().figures;
    assert!(
        (f.omega_deg + 0.6).abs() < 1e-9
            && (f.length_mm - 9600.0).abs() < 1e-9
            && (f.height_mm - 800.0).abs() < 1e-9
    );
}

#[test]
fn omega_is_a_line_angle_in_the_half_open_interval() {
    use bedscan_sim::simulate::omega_deg;
    assert!((omega_deg(&Vector3::new(0.0, 1.0, 0.0))).abs() < 1e-12);
    assert!(
        (omega_deg(&Vector3::new(0.0, -1.0, 0.0))).abs() < 1e-12,
        "a line: AB and BA agree"
    );
    assert!(
        (omega_deg(&Vector3::new(-1.0, 0.0, 0.0)) - 90.0).abs() < 1e-12,
        "+90 is in, -90 is not"
    );
    assert!((omega_deg(&Vector3::new(1.0, 0.0, 0.0)) - 90.0).abs() < 1e-12);
    let w = 10f64.to_radians();
    assert!((omega_deg(&Vector3::new(-w.sin(), w.cos(), 0.3)) - 10.0).abs() < 1e-12);
    assert!((omega_deg(&Vector3::new(w.sin(), -w.cos(), 0.0)) - 10.0).abs() < 1e-12);
}

#[test]
fn bad_scenes_get_errors_that_name_the_place() {
    let good = std::fs::read_to_string(scenes_dir().join("bay-light-truck.yaml")).unwrap();
    // Unknown field, with file line:column.
    let text = good.replace("  r_m: 0.0168", "  r_m: 0.0168\n  rm: 1");
    let e = Scene::from_yaml_str_named(&text, "bay.yaml")
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("bay.yaml:") && e.contains("unknown field `rm`"),
        "{e}"
    );
    let line: usize = e.split(':').nth(1).unwrap().parse().unwrap();
    assert_eq!(text.lines().nth(line - 1).unwrap().trim(), "rm: 1", "{e}");
    // A value out of range names the field.
    let text = good.replace("sigma_m: 0.012", "sigma_m: -0.012");
    let e = Scene::from_yaml_str_named(&text, "bay.yaml")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("bay.yaml: range.sigma_m") && e.contains("outside"),
        "{e}"
    );
    // A truck dimension override that does not exist (after the truck's heading line,
    // whatever the heading is).
    let heading = good
        .lines()
        .find(|l| l.trim_start().starts_with("heading_deg:"))
        .unwrap();
    let text = good.replace(
        heading,
        &format!("{heading}\n    dims: {{ board_hieght_m: 0.6 }}"),
    );
    let e = Scene::from_yaml_str_named(&text, "bay.yaml")
        .unwrap_err()
        .to_string();
    assert!(e.contains("board_hieght_m"), "{e}");
    // Overrides change only what they name.
    let text = good.replace(
        heading,
        &format!("{heading}\n    dims: {{ board_height_m: 0.6 }}"),
    );
    let scene = Scene::from_yaml_str(&text).unwrap();
    let Object::Truck(t) = &scene.objects[1] else {
        panic!()
    };
    assert_eq!(t.dims.board_height_m, 0.6);
    assert_eq!(t.dims.inner_length_m, 4.2);
    // A scanner inside an object.
    let text = good.replace(
        "position_m: [3.2, 6.5, 6.0]",
        "position_m: [3.28, 2.21, 1.5]",
    );
    let e = Scene::from_yaml_str(&text).unwrap_err().to_string();
    assert!(e.contains("objects[1]") && e.contains("inside"), "{e}");
    // Encoder counts whose first reading is not a u32.
    let text = good.replace("zero_ticks: 4294990000", "zero_ticks: -5");
    let e = Scene::from_yaml_str(&text).unwrap_err().to_string();
    assert!(e.contains("platform.encoder.telegram.zero_ticks"), "{e}");
}

#[test]
fn scenes_built_in_code_equal_scene_files() {
    use bedscan_sim::scene::{CsvEncoder, EncoderSpec, Mounting, Platform, RangeModel, Sensor};
    use bedscan_sim::{Truck, TruckKind};
    let mut foam = Truck::preset(TruckKind::FoamBed, [0.0, 0.0], -89.98);
    foam.centre_m = None;
    foam.corner_a_m = Some([2.3712, 1.2143]);
    let built = Scene::new(
        "paper-lab-foam-bed",
        Platform::sweep(12.0, 0.0, 180.0).with_encoder(EncoderSpec {
            csv: Some(CsvEncoder {
                sample_rate_hz: 200.0,
                tick_deg: 0.001,
            }),
            telegram: None,
        }),
        Mounting::hanging([1.1043, 1.7903, 2.6966], -89.03, 0.97, -0.55),
    )
    .with_description("The paper's foam bed model on the lab floor.")
    .with_seed(2020)
    .with_sensor(Sensor {
        first_stamp_us: 97_000_000,
        ..Sensor::default()
    })
    .with_range(RangeModel {
        dropout_fraction: 0.005,
        ..RangeModel::default()
    })
    .with_object(Object::Ground(bedscan_sim::scene::Ground { rssi: 70 }))
    .with_object(Object::Truck(foam));
    built.validate().unwrap();
    assert_eq!(built, load("paper-lab-foam-bed.yaml"));
}
