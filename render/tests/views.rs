//! The pictures of a synthetic, exactly known bed: they parse as SVG, keep one scale for both
//! axes, put the corners where the measurement says, and count every point in the legend.

use bedscan_pipeline::calibration::Calibration;
use bedscan_pipeline::labels;
use bedscan_pipeline::{Frame, PointCloud};
use bedscan_render::{bed_side_view, bed_top_view, calibration_view, RenderOptions};
use nalgebra::{Matrix4, Point3, Vector3};

mod synthetic;

use synthetic::Bed;

type V3 = Vector3<f64>;

fn parse(svg: &str) -> roxmltree::Document<'_> {
    roxmltree::Document::parse(svg).unwrap_or_else(|e| panic!("not well-formed SVG: {e}"))
}

fn texts(doc: &roxmltree::Document) -> Vec<String> {
    doc.descendants()
        .filter(|n| n.has_tag_name("text"))
        .filter_map(|n| n.text().map(str::to_string))
        .collect()
}

fn attr(node: &roxmltree::Node, name: &str) -> f64 {
    node.attribute(name)
        .unwrap_or_else(|| panic!("no {name}"))
        .parse()
        .unwrap()
}

/// Number of dots drawn: each dot is one `M... h0` in a round-capped path.
fn dot_count(doc: &roxmltree::Document) -> usize {
    doc.descendants()
        .filter(|n| n.has_tag_name("path") && n.attribute("stroke-linecap") == Some("round"))
        .map(|n| n.attribute("d").unwrap().matches("h0").count())
        .sum()
}

#[test]
fn top_view_puts_corners_where_the_measurement_says_at_one_scale() {
    let bed = Bed::new(V3::new(2.0, 1.0, 0.0), 3.0);
    let cloud = bed.cloud(7);
    let svg = bed_top_view(&cloud, &bed.measurement(), &RenderOptions::default()).unwrap();
    let doc = parse(&svg);
    assert_eq!(doc.root_element().tag_name().name(), "svg");

    // The four corner markers, in A, B, C, D order.
    let corners: Vec<(f64, f64)> = doc
        .descendants()
        .filter(|n| n.has_tag_name("circle") && n.attribute("fill") == Some("yellow"))
        .map(|n| (attr(&n, "cx"), attr(&n, "cy")))
        .collect();
    assert_eq!(corners.len(), 4);
    let px_per_m = (corners[0].0 - corners[1].0).hypot(corners[0].1 - corners[1].1) / bed.length;
    // Same scale across the bed (no stretch), and y drawn upward.
    let across = (corners[0].0 - corners[3].0).hypot(corners[0].1 - corners[3].1) / bed.width;
    assert!(
        (across / px_per_m - 1.0).abs() < 2e-3,
        "aspect ratio {}",
        across / px_per_m
    );
    let ab = bed.b - bed.a;
    let ab_px = (corners[1].0 - corners[0].0, corners[1].1 - corners[0].1);
    assert!((ab_px.0 / px_per_m - ab.x).abs() < 2e-3 && (ab_px.1 / px_per_m + ab.y).abs() < 2e-3);

    let t = texts(&doc);
    for expected in [
        "A",
        "B",
        "C",
        "D",
        "length 2009.5 mm",
        "width 1812.4 mm",
        "omega = 3.00 deg",
    ] {
        assert!(t.iter().any(|s| s == expected), "missing text {expected:?}");
    }
    // The legend counts every point of each label, not the decimated dots.
    let floor = cloud
        .label
        .as_ref()
        .unwrap()
        .iter()
        .filter(|&&l| l == labels::BED_FLOOR)
        .count();
    assert!(t.contains(&format!("bed floor (64): {floor} pts")), "{t:?}");
    assert!(t.iter().any(|s| s.starts_with("front wall (65)")));
    // Decimation: fewer dots than points, but every label is drawn.
    let dots = dot_count(&doc);
    assert!(
        dots > 1000 && dots < cloud.len(),
        "{dots} dots for {} points",
        cloud.len()
    );
    assert!(svg.len() < 2_000_000, "{} bytes", svg.len());
}

#[test]
fn omega_arc_turns_the_right_way() {
    // Omega is counter-clockwise from +y: the arc ends left of the +y line for omega > 0
    // and right of it for omega < 0 (x grows to the right in the picture).
    for omega in [4.0, -4.0] {
        let bed = Bed::new(V3::new(0.0, 0.0, 0.0), omega);
        let svg =
            bed_top_view(&bed.cloud(1), &bed.measurement(), &RenderOptions::default()).unwrap();
        let doc = parse(&svg);
        let arc = doc
            .descendants()
            .find(|n| n.has_tag_name("path") && n.attribute("d").is_some_and(|d| d.contains(" A")))
            .expect("an arc");
        let d = arc.attribute("d").unwrap();
        let nums: Vec<f64> = d
            .replace(['M', 'A'], " ")
            .split_whitespace()
            .map(|v| v.parse().unwrap())
            .collect();
        let (start_x, end_x) = (nums[0], nums[nums.len() - 2]);
        assert_eq!(end_x < start_x, omega > 0.0, "omega {omega}: arc {d}");
    }
}

#[test]
fn side_view_shows_the_height_at_the_same_scale_as_the_length() {
    let bed = Bed::new(V3::new(-1.0, 3.0, 0.0), 1.0);
    let svg = bed_side_view(&bed.cloud(3), &bed.measurement(), &RenderOptions::default()).unwrap();
    let doc = parse(&svg);
    let t = texts(&doc);
    assert!(
        t.iter().filter(|s| *s == "height 502.3 mm").count() == 2,
        "{t:?}"
    );
    assert!(t.iter().any(|s| s.contains("front: 502.0 mm")), "{t:?}");
    let floor: Vec<_> = doc
        .descendants()
        .filter(|n| n.has_tag_name("line") && n.attribute("stroke") == Some("#1f78b4"))
        .collect();
    let tops: Vec<_> = doc
        .descendants()
        .filter(|n| n.has_tag_name("line") && n.attribute("stroke-dasharray") == Some("8 4"))
        .collect();
    assert_eq!((floor.len(), tops.len()), (2, 2));
    // The first panel looks at the bed from its side: the floor line spans the length.
    let floor_px = attr(&floor[0], "x2") - attr(&floor[0], "x1");
    let rise_px = attr(&floor[0], "y1") - attr(&tops[0], "y1");
    assert!(
        (rise_px / floor_px - bed.height / bed.length).abs() < 2e-3,
        "{rise_px} / {floor_px}"
    );
    let floor_px = attr(&floor[1], "x2") - attr(&floor[1], "x1");
    let rise_px = attr(&floor[1], "y1") - attr(&tops[1], "y1");
    assert!(
        (rise_px / floor_px - bed.height / bed.width).abs() < 2e-3,
        "{rise_px} / {floor_px}"
    );
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let bed = Bed::new(V3::zeros(), 0.0);
    let mut cloud = bed.cloud(2);
    let mut m = bed.measurement();
    let opts = RenderOptions::default();
    cloud.frame = Frame::Rotation;
    let e = bed_top_view(&cloud, &m, &opts).unwrap_err().to_string();
    assert!(e.contains("frame W") && e.contains("got frame R"), "{e}");
    cloud.frame = Frame::World;
    m.figures.c_mm[1] = f64::NAN;
    let e = bed_side_view(&cloud, &m, &opts).unwrap_err().to_string();
    assert!(e.contains("corner C"), "{e}");
    // An empty cloud still gives a picture of the measurement; so does a NaN point.
    let m = bed.measurement();
    let empty = PointCloud::from_xyz(Frame::World, vec![], vec![], vec![]);
    parse(&bed_top_view(&empty, &m, &opts).unwrap());
    parse(&bed_side_view(&empty, &m, &opts).unwrap());
    let nan = PointCloud::from_xyz(Frame::World, vec![f32::NAN], vec![0.0], vec![0.0]);
    parse(&bed_top_view(&nan, &m, &opts).unwrap());
}

/// A calibration target in W (ground z = 0, a board on y = 0 leaning 2 deg, a board on
/// x = 0), moved to R by a known pose, with plane ids as RANSAC would give them.
fn calibration_scene() -> (PointCloud, Calibration) {
    // The sensor (R's origin) above the positive octant of W, as the calibration rules make it.
    let world_from_rotation = Matrix4::new_translation(&V3::new(1.5, 1.2, 2.6))
        * Matrix4::new_rotation(V3::new(0.01, -0.02, 0.7));
    let rotation_from_world = world_from_rotation.try_inverse().unwrap();
    let lean = 2f64.to_radians();
    let mut points = Vec::new();
    let mut ids = Vec::new();
    for i in 0..60 {
        for j in 0..60 {
            let (s, t) = (i as f64 * 0.05, j as f64 * 0.05);
            points.push(V3::new(s - 0.5, t - 0.5, 0.0));
            ids.push(1u16);
            points.push(V3::new(s, t * 0.7 * lean.sin(), 0.3 + t * 0.7 * lean.cos()));
            ids.push(2);
            points.push(V3::new(0.0, s, 0.3 + t * 0.7));
            ids.push(3);
        }
    }
    points.push(V3::new(1.0, 1.0, 1.0));
    ids.push(0);
    let in_r: Vec<V3> = points
        .iter()
        .map(|p| {
            rotation_from_world
                .transform_point(&Point3::from(*p))
                .coords
        })
        .collect();
    let cloud = PointCloud::from_points(Frame::Rotation, &in_r).with_plane_ids(ids);
    (
        cloud,
        Calibration::from_world_from_rotation(world_from_rotation),
    )
}

#[test]
fn calibration_view_names_the_planes_by_the_axes_of_w() {
    let (cloud, cal) = calibration_scene();
    let svg = calibration_view(&cloud, &cal, &RenderOptions::default()).unwrap();
    let doc = parse(&svg);
    let t = texts(&doc);
    for expected in [
        "plane 1 (ground): 3600 pts",
        "plane 2 (board over the x axis): 3600 pts",
        "plane 3 (board over the y axis): 3600 pts",
        "on no plane: 1 pts",
    ] {
        assert!(
            t.iter().any(|s| s == expected),
            "missing {expected:?} in {t:?}"
        );
    }
    // The leaning board is reported as leaning.
    let lean = t.iter().find(|s| s.starts_with("plane 2:")).unwrap();
    assert!(lean.contains("normal 2.00 deg from y"), "{lean}");
    assert!(
        t.iter().any(|s| s.starts_with("plane 3: x = 0.0 mm")),
        "{t:?}"
    );
    // Three of the four views draw the W axes as arrows (x_W in the top, front, axonometric).
    assert_eq!(t.iter().filter(|s| *s == "x_W").count(), 3);
    // The same picture from the cloud already in W.
    let w = cal.world_from_rotation();
    let in_w: Vec<V3> = (0..cloud.len())
        .map(|i| w.transform_point(&Point3::from(cloud.point(i))).coords)
        .collect();
    let cloud_w = PointCloud::from_points(Frame::World, &in_w)
        .with_plane_ids(cloud.plane_id.as_ref().unwrap().to_vec());
    let t_w = texts(&parse(
        &calibration_view(&cloud_w, &cal, &RenderOptions::default()).unwrap(),
    ));
    assert_eq!(
        t.iter()
            .filter(|s| s.starts_with("plane"))
            .collect::<Vec<_>>(),
        t_w.iter()
            .filter(|s| s.starts_with("plane"))
            .collect::<Vec<_>>()
    );
    let mut lidar = cloud.clone();
    lidar.frame = Frame::Lidar;
    assert!(calibration_view(&lidar, &cal, &RenderOptions::default())
        .unwrap_err()
        .to_string()
        .contains("frame L"));
}

#[test]
fn top_view_has_ticks_and_a_forward_label_clear_of_its_arrow() {
    let bed = Bed::new(V3::new(2.0, 1.0, 0.0), 3.0);
    let svg = bed_top_view(&bed.cloud(7), &bed.measurement(), &RenderOptions::default()).unwrap();
    let doc = parse(&svg);
    let t = texts(&doc);
    assert!(
        t.iter().any(|s| s == "x (m)") && t.iter().any(|s| s == "y (m)"),
        "{t:?}"
    );
    // Ticks every whole metre or half metre: the bed's corner A at x = 2 m is inside.
    assert!(t.iter().any(|s| s == "2" || s == "2.0"), "{t:?}");
    // The forward arrow (grey, 2 px) and its label: the label's anchor is past the tip.
    let arrow = doc
        .descendants()
        .find(|n| n.has_tag_name("line") && n.attribute("stroke") == Some("#555"))
        .unwrap();
    let (x1, y1, x2, y2) = (
        attr(&arrow, "x1"),
        attr(&arrow, "y1"),
        attr(&arrow, "x2"),
        attr(&arrow, "y2"),
    );
    let label = doc
        .descendants()
        .find(|n| n.has_tag_name("text") && n.text() == Some("forward (cab)"))
        .unwrap();
    let (lx, ly) = (attr(&label, "x"), attr(&label, "y"));
    let along = ((lx - x2) * (x2 - x1) + (ly - 4.0 - y2) * (y2 - y1)) / (x2 - x1).hypot(y2 - y1);
    assert!(
        along >= 9.0,
        "the label is {along:.1} px past the arrow's tip"
    );
}

/// The calibration file of `calibration_scene` as calibrate_321 writes it: RANSAC planes 1-3
/// taken, a plane 4 rejected; and a 10 mm range offset.
fn with_roles(mut cal: Calibration) -> Calibration {
    cal.diagnostics = serde_json::json!({
        "planes": [{"plane_id": 1}, {"plane_id": 2}, {"plane_id": 3}],
        "rejected_planes": [{"plane_id": 4, "reason": "not the ground"}],
    });
    cal.range_offset_m = 0.010;
    cal.range_offset_sigma_m = 0.00005;
    cal
}

#[test]
fn calibration_view_names_the_planes_the_calibration_used_and_rejected() {
    let (mut cloud, cal) = calibration_scene();
    let mut ids = cloud.plane_id.as_ref().unwrap().to_vec();
    *ids.last_mut().unwrap() = 4; // the lone point: a plane the calibration rejected
    cloud = cloud.with_plane_ids(ids);
    let svg = calibration_view(&cloud, &with_roles(cal), &RenderOptions::default()).unwrap();
    let t = texts(&parse(&svg));
    for expected in [
        "plane 1: the ground: 3600 pts",
        "plane 2: board 2 (over x_W): 3600 pts",
        "plane 3: board 3 (over y_W): 3600 pts",
        "plane 4: rejected by the calibration: 1 pts",
        "range offset: 10.00 ± 0.05 mm",
        "drawn: the ranges as measured, in W",
    ] {
        assert!(
            t.iter().any(|s| s == expected),
            "missing {expected:?} in {t:?}"
        );
    }
    // Rejected planes get no position line; the boards are drawn after (over) the ground.
    assert!(
        !t.iter()
            .any(|s| s.starts_with("plane 4:") && s.contains(" = ")),
        "{t:?}"
    );
    let legend: Vec<&String> = t.iter().filter(|s| s.ends_with(" pts")).collect();
    assert!(
        legend[0].starts_with("plane 4") && legend[1].starts_with("plane 1"),
        "{legend:?}"
    );
}

#[test]
fn calibration_view_draws_the_ranges_corrected_by_the_offset() {
    // Beams from R's origin (the arm ignored) to the ground z_W = 0 of calibration_scene's
    // W, each measured 10 mm long as the offset says; drawn corrected, the ground is z = 0.
    let (cloud, cal) = calibration_scene();
    let cal = with_roles(cal);
    let ids = cloud.plane_id.as_ref().unwrap();
    let (mut points, mut alpha, mut theta, mut planes) = (vec![], vec![], vec![], vec![]);
    for (i, &id) in ids.iter().enumerate() {
        let p = cloud.point(i);
        let range = p.norm();
        let t = (p.z / range).asin();
        let a = (-p.x).atan2(p.y);
        let dir = V3::new(-a.sin() * t.cos(), a.cos() * t.cos(), t.sin());
        points.push(p + dir * cal.range_offset_m);
        alpha.push(a.to_degrees() as f32);
        theta.push(t.to_degrees() as f32);
        planes.push(id);
    }
    let mut measured = PointCloud::from_points(Frame::Rotation, &points).with_plane_ids(planes);
    measured.alpha_deg = Some(alpha.into());
    measured.beam_angle_deg = Some(theta.into());
    let t = texts(&parse(
        &calibration_view(&measured, &cal, &RenderOptions::default()).unwrap(),
    ));
    assert!(
        t.iter()
            .any(|s| s == "drawn: ranges less the range offset, in W"),
        "{t:?}"
    );
    let ground = t.iter().find(|s| s.starts_with("plane 1: z = ")).unwrap();
    assert!(ground.starts_with("plane 1: z = 0.0 mm"), "{ground}");
    let board = t.iter().find(|s| s.starts_with("plane 3: x = ")).unwrap();
    assert!(board.starts_with("plane 3: x = 0.0 mm"), "{board}");
}

/// `write_svg` replaces a picture atomically: the new picture is a new file renamed over the
/// old one (a reader holding the old file keeps reading it whole, never a mix), a write that
/// fails leaves what was there and no temporary file beside it.
#[test]
fn pictures_write_atomically() {
    use std::io::Read;
    use std::os::unix::fs::MetadataExt;

    let dir = tempfile::tempdir().unwrap();
    let out = dir.path();
    let bed = Bed::new(V3::new(2.0, 1.0, 0.0), 3.0);
    let cloud = bed.cloud(7);
    let opts = RenderOptions::default();
    let top = bed_top_view(&cloud, &bed.measurement(), &opts).unwrap();
    let side = bed_side_view(&cloud, &bed.measurement(), &opts).unwrap();
    let (cal_cloud, cal) = calibration_scene();
    let calibration = calibration_view(&cal_cloud, &cal, &opts).unwrap();
    let old = "<svg xmlns=\"http://www.w3.org/2000/svg\"/>";
    for (name, svg) in [
        ("top.svg", &top),
        ("side.svg", &side),
        ("calibration.svg", &calibration),
    ] {
        let path = out.join(name);
        std::fs::write(&path, old).unwrap();
        let mut reader = std::fs::File::open(&path).unwrap();
        let old_inode = std::fs::metadata(&path).unwrap().ino();
        bedscan_render::write_svg(&path, svg).unwrap();
        assert_ne!(
            std::fs::metadata(&path).unwrap().ino(),
            old_inode,
            "{name}: written in place, not renamed over the old file"
        );
        let mut seen = String::new();
        reader.read_to_string(&mut seen).unwrap();
        assert_eq!(
            seen, old,
            "{name}: the open old picture changed under its reader"
        );
        assert_eq!(&std::fs::read_to_string(&path).unwrap(), svg);
        parse(svg);
    }
    // A target that cannot be replaced (a directory of that name): an error naming it, the
    // directory untouched, no temporary file left.
    let blocked = out.join("blocked.svg");
    std::fs::create_dir(&blocked).unwrap();
    std::fs::write(blocked.join("inside"), "kept").unwrap();
    let e = bedscan_render::write_svg(&blocked, &top)
        .unwrap_err()
        .to_string();
    assert!(e.contains("blocked.svg"), "{e}");
    assert_eq!(
        std::fs::read_to_string(blocked.join("inside")).unwrap(),
        "kept"
    );
    let mut names: Vec<String> = std::fs::read_dir(out)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    assert_eq!(
        names,
        ["blocked.svg", "calibration.svg", "side.svg", "top.svg"]
    );
}

#[test]
fn png_is_the_svg_rasterised_at_its_size() {
    let svg = r##"<svg xmlns="http://www.w3.org/2000/svg" width="40" height="20"><rect x="0" y="0" width="20" height="20" fill="#ff0000"/><rect x="20" y="0" width="20" height="20" fill="#0000ff"/></svg>"##;
    let png = bedscan_render::svg_to_png(svg).unwrap();
    let pixmap = resvg::tiny_skia::Pixmap::decode_png(&png).unwrap();
    assert_eq!((pixmap.width(), pixmap.height()), (40, 20));
    let at = |x, y| pixmap.pixel(x, y).unwrap();
    assert_eq!((at(5, 10).red(), at(5, 10).blue()), (255, 0));
    assert_eq!((at(35, 10).red(), at(35, 10).blue()), (0, 255));
    assert!(bedscan_render::svg_to_png("<svg").is_err());
}
