//! Pictures of a measurement, for a person to check it at a glance: SVG files written
//! directly (no drawing library).
//!
//! - [`bed_top_view`]: the labelled cloud in W seen from above, the corners A-D, length, width
//!   and omega drawn on it, the figures and a legend beside it.
//! - [`bed_side_view`]: the bed seen from its left side and from its rear, with the floor and
//!   the measured board height.
//! - [`calibration_view`]: the calibration sweep in W in three orthographic views and one
//!   axonometric view, points coloured by plane, the frame W and the sensor drawn in.
//!
//! Every view keeps one scale for both axes, decimates points to at most one dot per label
//! and pixel cell (the picture stays small and draws fast; the legend counts every point),
//! and has a scale bar.

pub mod svg;

use std::path::Path;

use bedscan_pipeline::calibration::Calibration;
use bedscan_pipeline::geom::fit_plane;
use bedscan_pipeline::labels;
use bedscan_pipeline::measurement::Measurement;
use bedscan_pipeline::{Frame, PointCloud, StageError};
use nalgebra::{Matrix4, Vector3};
use rayon::prelude::*;

use svg::{nice_length, Anchor, Canvas, Panel, Px, TICKS_BELOW_PX, TICKS_LEFT_PX};

/// Picture options. The defaults suit a screen; nothing in them is specific to a bay or truck.
#[derive(Clone, Debug)]
pub struct RenderOptions {
    /// Largest plot-area width in pixels (one panel).
    pub max_width_px: f64,
    /// Largest plot-area height in pixels (one panel).
    pub max_height_px: f64,
    /// Metres shown around the bed in the bed views.
    pub margin_m: f64,
    /// Decimation cell, pixels: at most one dot per label per cell.
    pub cell_px: f64,
    /// Dot diameter, pixels.
    pub dot_px: f64,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            max_width_px: 1000.0,
            max_height_px: 760.0,
            margin_m: 1.5,
            cell_px: 2.0,
            dot_px: 2.2,
        }
    }
}

/// Writes an SVG document atomically.
pub fn write_svg(path: &Path, svg: &str) -> Result<(), StageError> {
    bedscan_pipeline::atomic::write_bytes_atomic(path, svg.as_bytes())
}

/// The system's fonts for the PNG's labels, loaded once per process: scanning the font
/// directories costs more than rasterising a picture.
fn system_fonts() -> std::sync::Arc<resvg::usvg::fontdb::Database> {
    static FONTS: std::sync::OnceLock<std::sync::Arc<resvg::usvg::fontdb::Database>> =
        std::sync::OnceLock::new();
    FONTS
        .get_or_init(|| {
            let mut db = resvg::usvg::fontdb::Database::new();
            db.load_system_fonts();
            std::sync::Arc::new(db)
        })
        .clone()
}

/// Whether this machine has a font for the PNG's labels ([`svg_to_png`] refuses pictures
/// with text without one).
pub fn png_fonts_installed() -> bool {
    !system_fonts().is_empty()
}

/// Rasterises one of our SVG pictures at its own size (pure Rust, resvg), so that a user
/// needs no converter. Text uses the system's fonts (the SVG asks for DejaVu Sans, then any
/// sans-serif); with no font installed at all the text would be missing, which is an error
/// here rather than a picture without its labels.
pub fn svg_to_png(svg: &str) -> Result<Vec<u8>, StageError> {
    let fonts = system_fonts();
    if fonts.is_empty() && svg.contains("<text") {
        return Err(StageError::failed(
            "no font installed for the PNG's labels (e.g. apt-get install fonts-dejavu-core); the SVG beside it has them",
        ));
    }
    let font_resolver = resvg::usvg::FontdbResolver::new(move || fonts);
    let resolvers = resvg::usvg::Resolvers {
        font: &font_resolver,
        ..Default::default()
    };
    let tree = resvg::usvg::Tree::from_str(svg, &resvg::usvg::Options::default(), &resolvers)
        .map_err(|e| StageError::failed(format!("the SVG does not parse: {e}")))?;
    let size = tree.size().to_int_size();
    let mut pixmap = resvg::tiny_skia::Pixmap::new(size.width(), size.height())
        .ok_or_else(|| StageError::failed("the picture has no area"))?;
    resvg::render(
        &tree,
        resvg::tiny_skia::Transform::identity(),
        &mut pixmap.as_mut(),
    );
    pixmap
        .encode_png()
        .map_err(|e| StageError::failed(format!("PNG encoding: {e}")))
}

/// `svg_to_png`, written atomically.
pub fn write_png(path: &Path, svg: &str) -> Result<(), StageError> {
    let png = svg_to_png(svg).map_err(|e| StageError::file(path, e))?;
    bedscan_pipeline::atomic::write_bytes_atomic(path, &png)
}

/// Colour of a label (colour-blind-friendly where it matters: floor and the four walls).
pub fn label_colour(label: u8) -> &'static str {
    match label {
        labels::NEVER_CLASSIFIED => "#b0b0b0",
        labels::OTHER => "#8c8c8c",
        labels::GROUND => "#d9c9a3",
        labels::NOISE => "#e31a1c",
        labels::BED_FLOOR => "#1f78b4",
        labels::WALL_FRONT => "#ff7f00",
        labels::WALL_REAR => "#6a3d9a",
        labels::WALL_LEFT => "#33a02c",
        labels::WALL_RIGHT => "#00bcd4",
        labels::CAB => "#5d4037",
        _ => "#f781bf",
    }
}

/// Drawing order: big background classes first, the bed's surfaces last (on top).
fn label_rank(label: u8) -> u8 {
    match label {
        labels::GROUND => 0,
        labels::NEVER_CLASSIFIED => 1,
        labels::OTHER => 2,
        labels::NOISE => 3,
        labels::CAB => 4,
        labels::BED_FLOOR => 5,
        _ => 6,
    }
}

/// One colour class of points in a picture.
struct Class {
    name: String,
    colour: String,
    /// Every point of the class in the cloud (not only the drawn ones).
    count: usize,
}

/// The points of a cloud grouped into colour classes, in drawing order.
struct Classified {
    classes: Vec<Class>,
    /// Class index of every point.
    of_point: Vec<u16>,
    /// How many classes at the end are boards of a calibration, which the calibration
    /// view draws over W's axes.
    boards_last: usize,
}

fn classify_by_label(cloud: &PointCloud) -> Classified {
    let point_labels = cloud.labels_or_default();
    let mut counts = [0usize; 256];
    for &l in point_labels.iter() {
        counts[l as usize] += 1;
    }
    let mut present: Vec<u8> = (0..=255u8).filter(|&l| counts[l as usize] > 0).collect();
    present.sort_by_key(|&l| (label_rank(l), l));
    let mut slot = [0u16; 256];
    let classes = present
        .iter()
        .enumerate()
        .map(|(i, &l)| {
            slot[l as usize] = i as u16;
            let name = labels::name(l)
                .map(str::to_string)
                .unwrap_or_else(|| format!("label {l}"));
            Class {
                name: format!("{name} ({l})"),
                colour: label_colour(l).to_string(),
                count: counts[l as usize],
            }
        })
        .collect();
    Classified {
        classes,
        of_point: point_labels.iter().map(|&l| slot[l as usize]).collect(),
        boards_last: 0,
    }
}

/// Draws the points of `cloud` (projected by `project`, coordinates in metres) into `panel`,
/// at most one dot per class and `cell_px` cell, in class order.
fn draw_points<F>(
    canvas: &mut Canvas,
    panel: &Panel,
    cloud: &PointCloud,
    classified: &Classified,
    opts: &RenderOptions,
    project: F,
) where
    F: Fn(Vector3<f64>) -> Option<(f64, f64)> + Sync,
{
    let dots = dots_by_class(panel, cloud, classified, opts, project);
    draw_classes(canvas, classified, &dots, opts, 0..dots.len());
}

/// Draws the dots of the classes `which` (indices into `classified.classes`).
fn draw_classes(
    canvas: &mut Canvas,
    classified: &Classified,
    dots: &[Vec<Px>],
    opts: &RenderOptions,
    which: std::ops::Range<usize>,
) {
    for k in which {
        canvas.dots(&dots[k], &classified.classes[k].colour, opts.dot_px);
    }
}

/// The dots [`draw_points`] draws, per class.
fn dots_by_class<F>(
    panel: &Panel,
    cloud: &PointCloud,
    classified: &Classified,
    opts: &RenderOptions,
    project: F,
) -> Vec<Vec<Px>>
where
    F: Fn(Vector3<f64>) -> Option<(f64, f64)> + Sync,
{
    let cell = opts.cell_px.max(0.5);
    let cols = (panel.width / cell).ceil() as usize + 1;
    let rows = (panel.height / cell).ceil() as usize + 1;
    let n_classes = classified.classes.len();
    // Project in parallel; keep the first point of each cell and class in index order, so
    // the picture does not depend on the thread count.
    let projected: Vec<Option<(usize, Px)>> = (0..cloud.len())
        .into_par_iter()
        .map(|i| {
            let p = cloud.point(i);
            if !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
                return None;
            }
            let (u, v) = project(p)?;
            let px = panel.px(u, v);
            if !panel.contains(px) {
                return None;
            }
            let col = ((px.0 - panel.left) / cell) as usize;
            let row = ((px.1 - panel.top) / cell) as usize;
            Some((
                (row * cols + col) * n_classes + classified.of_point[i] as usize,
                px,
            ))
        })
        .collect();
    let mut taken = vec![false; cols * rows * n_classes];
    let mut dots: Vec<Vec<Px>> = vec![Vec::new(); n_classes];
    for (key, px) in projected.into_iter().flatten() {
        if !taken[key] {
            taken[key] = true;
            dots[key % n_classes].push(px);
        }
    }
    dots
}

/// A bold heading; returns the y of the first line under it.
fn heading(canvas: &mut Canvas, left: f64, top: f64, title: &str) -> f64 {
    canvas.text(
        (left, top),
        title,
        14.0,
        Anchor::Start,
        r#"font-weight="bold""#,
    );
    top + 20.0
}

/// Legend: one swatch, name and point count a class, from `top` down. Returns the next free y.
fn legend(canvas: &mut Canvas, left: f64, top: f64, title: &str, classes: &[Class]) -> f64 {
    let mut y = heading(canvas, left, top, title);
    for class in classes {
        canvas.rect((left, y - 10.0), (12.0, 12.0), "#333", &class.colour);
        canvas.text(
            (left + 18.0, y),
            &format!("{}: {} pts", class.name, class.count),
            12.0,
            Anchor::Start,
            "",
        );
        y += 18.0;
    }
    y + 8.0
}

/// Lines of text, from `top` down. Returns the next free y.
fn text_block(canvas: &mut Canvas, left: f64, top: f64, title: &str, lines: &[String]) -> f64 {
    let mut y = heading(canvas, left, top, title);
    for line in lines {
        canvas.text((left, y), line, 12.0, Anchor::Start, "");
        y += 17.0;
    }
    y + 8.0
}

/// The bed corners of a measurement in metres, checked to be finite.
struct Corners {
    a: Vector3<f64>,
    b: Vector3<f64>,
    c: Vector3<f64>,
    d: Vector3<f64>,
}

impl Corners {
    fn of(m: &Measurement) -> Result<Self, StageError> {
        let f = &m.figures;
        let corner = |name: &str, mm: [f64; 3]| {
            let v = Vector3::new(mm[0], mm[1], mm[2]) / 1000.0;
            if v.iter().all(|c| c.is_finite()) {
                Ok(v)
            } else {
                Err(StageError::input(format!(
                    "measurement corner {name} is not finite: {mm:?}"
                )))
            }
        };
        Ok(Corners {
            a: corner("A", f.a_mm)?,
            b: corner("B", f.b_mm)?,
            c: corner("C", f.c_mm)?,
            d: corner("D", f.d_mm)?,
        })
    }

    fn all(&self) -> [(&'static str, Vector3<f64>); 4] {
        [("A", self.a), ("B", self.b), ("C", self.c), ("D", self.d)]
    }

    fn centre(&self) -> Vector3<f64> {
        (self.a + self.b + self.c + self.d) / 4.0
    }

    /// The truck's forward direction (rear to front, toward the cab), horizontal, unit.
    fn forward(&self) -> Vector3<f64> {
        let f = (self.a - self.b) + (self.d - self.c);
        let f = Vector3::new(f.x, f.y, 0.0);
        if f.norm() > 1e-9 {
            f.normalize()
        } else {
            Vector3::y()
        }
    }
}

fn require_world(cloud: &PointCloud, view: &str) -> Result<(), StageError> {
    match cloud.frame {
        Frame::World | Frame::Unknown => Ok(()),
        other => Err(StageError::input(format!(
            "the {view} needs the cloud in frame W (the transform stage's output), got frame {}",
            other.letter()
        ))),
    }
}

/// Metres as millimetres with one decimal, without a "-0.0".
fn fmt_mm(metres: f64) -> String {
    let mm = (metres * 10_000.0).round() / 10.0;
    format!("{:.1} mm", if mm == 0.0 { 0.0 } else { mm })
}

/// A value and its 1-sigma in millimetres, with as many decimals as the sigma's first
/// significant digit needs (at least one, at most three): 9.92 ± 0.05 mm, not 9.9 ± 0.0.
fn fmt_with_sigma_mm(metres: f64, sigma_m: f64) -> String {
    let sigma_mm = sigma_m * 1000.0;
    let decimals = if sigma_mm > 0.0 && sigma_mm.is_finite() {
        (-sigma_mm.log10().floor()).clamp(1.0, 3.0) as usize
    } else {
        1
    };
    format!("{:.decimals$} ± {sigma_mm:.decimals$} mm", metres * 1000.0)
}

fn fmt_point_mm(p: &[f64; 3]) -> String {
    format!("({:.1}, {:.1}, {:.1}) mm", p[0], p[1], p[2])
}

/// The figures of a measurement as text lines (with 1-sigma).
fn figure_lines(m: &Measurement) -> Vec<String> {
    let (f, s) = (&m.figures, &m.sigma);
    vec![
        format!("length  {:.1} ± {:.1} mm", f.length_mm, s.length_mm),
        format!("width   {:.1} ± {:.1} mm", f.width_mm, s.width_mm),
        format!("height  {:.1} ± {:.1} mm", f.height_mm, s.height_mm),
        format!("omega   {:.3} ± {:.3} deg", f.omega_deg, s.omega_deg),
        format!("A {}", fmt_point_mm(&f.a_mm)),
        format!("B {}", fmt_point_mm(&f.b_mm)),
        format!("C {}", fmt_point_mm(&f.c_mm)),
        format!("D {}", fmt_point_mm(&f.d_mm)),
        format!(
            "repark: {}",
            if m.repark {
                "YES (|omega| over the threshold)"
            } else {
                "no"
            }
        ),
    ]
}

const SIDEBAR_PX: f64 = 330.0;
const PAD_PX: f64 = 20.0;
const TITLE_PX: f64 = 44.0;

/// Top view (x right, y up) of the labelled cloud in W around the bed, with the corners A-D,
/// the length and width, omega against +y, a scale bar, a legend and the figures.
pub fn bed_top_view(
    cloud: &PointCloud,
    m: &Measurement,
    opts: &RenderOptions,
) -> Result<String, StageError> {
    require_world(cloud, "top view")?;
    let corners = Corners::of(m)?;
    let xs = corners.all().map(|(_, p)| p.x);
    let ys = corners.all().map(|(_, p)| p.y);
    let lo = |v: [f64; 4]| v.iter().copied().fold(f64::INFINITY, f64::min) - opts.margin_m;
    let hi = |v: [f64; 4]| v.iter().copied().fold(f64::NEG_INFINITY, f64::max) + opts.margin_m;
    let panel = Panel::fit(
        PAD_PX + TICKS_LEFT_PX,
        TITLE_PX + 14.0,
        opts.max_width_px,
        opts.max_height_px,
        (lo(xs), hi(xs)),
        (lo(ys), hi(ys)),
    );
    let mut canvas = Canvas::new(
        panel.left + panel.width + SIDEBAR_PX + 2.0 * PAD_PX,
        (panel.top + panel.height + TICKS_BELOW_PX).max(560.0 + TITLE_PX) + PAD_PX,
    );
    canvas.text(
        (PAD_PX, 28.0),
        "bedscan - bed, top view (frame W, looking down -z)",
        18.0,
        Anchor::Start,
        r#"font-weight="bold""#,
    );

    let classified = classify_by_label(cloud);
    draw_points(&mut canvas, &panel, cloud, &classified, opts, |p| {
        Some((p.x, p.y))
    });
    let px = |p: Vector3<f64>| panel.px(p.x, p.y);

    // The bed outline and its corners, labelled outward from the centre.
    let outline: Vec<Px> = corners.all().iter().map(|(_, p)| px(*p)).collect();
    canvas.polyline(&outline, true, "black", 2.0, "none");
    let centre = px(corners.centre());
    for (name, p) in corners.all() {
        let at = px(p);
        canvas.circle(at, 5.0, "black", "yellow");
        let (dx, dy) = (at.0 - centre.0, at.1 - centre.1);
        let len = (dx * dx + dy * dy).sqrt().max(1e-9);
        let label_at = (at.0 + dx / len * 22.0, at.1 + dy / len * 22.0 + 6.0);
        canvas.text(
            label_at,
            name,
            18.0,
            Anchor::Middle,
            r#"font-weight="bold""#,
        );
    }

    // Dimensions, drawn just outside the bed: length along the left side (A-B), width along
    // the rear (B-C), away from the cab.
    let fwd = corners.forward();
    let left = Vector3::z().cross(&fwd);
    let gap = 0.25 * opts.margin_m.min(1.5) + 0.1;
    let length_a = px(corners.b + left * gap);
    let length_b = px(corners.a + left * gap);
    canvas.arrow(length_a, length_b, "#222", 1.2, true);
    let label_gap = gap + 0.12 + 12.0 / panel.px_per_m;
    let length_at = px((corners.a + corners.b) / 2.0 + left * label_gap);
    canvas.text(
        length_at,
        &format!("length {:.1} mm", m.figures.length_mm),
        13.0,
        Anchor::Middle,
        "",
    );
    let width_a = px(corners.c - fwd * gap);
    let width_b = px(corners.b - fwd * gap);
    canvas.arrow(width_a, width_b, "#222", 1.2, true);
    let width_at = px((corners.b + corners.c) / 2.0 - fwd * (label_gap + 6.0 / panel.px_per_m));
    canvas.text(
        width_at,
        &format!("width {:.1} mm", m.figures.width_mm),
        13.0,
        Anchor::Middle,
        "",
    );

    // Omega: the angle from +y to the line AB, drawn at whichever of A and B is further -y,
    // with the line taken toward +y (omega is an angle between lines).
    let (start, toward) = if corners.a.y <= corners.b.y {
        (corners.a, corners.b)
    } else {
        (corners.b, corners.a)
    };
    let ab = toward - start;
    let reach = ab.norm() * 0.75;
    canvas.line(
        px(start),
        px(start + Vector3::y() * reach),
        "#d00",
        1.2,
        r#"stroke-dasharray="6 4""#,
    );
    canvas.text(
        px(start + Vector3::y() * (reach + 0.08)),
        "+y",
        12.0,
        Anchor::Middle,
        r##"fill="#d00""##,
    );
    let radius = reach * 0.8;
    let angle_ab = ab.y.atan2(ab.x);
    let arc_end = px(start + Vector3::new(angle_ab.cos(), angle_ab.sin(), 0.0) * radius);
    let arc_start = px(start + Vector3::y() * radius);
    let r_px = radius * panel.px_per_m;
    // The picture has W's y up, so a counter-clockwise turn in W looks counter-clockwise,
    // which is SVG's sweep-flag 0 (SVG's positive direction is clockwise on screen).
    let sweep = if m.figures.omega_deg >= 0.0 { 0 } else { 1 };
    canvas.raw(&format!(
        r##"<path d="M{:.1} {:.1} A{r_px:.1} {r_px:.1} 0 0 {sweep} {:.1} {:.1}" stroke="#d00" stroke-width="2" fill="none"/>"##,
        arc_start.0, arc_start.1, arc_end.0, arc_end.1
    ));
    let label_at = px(start + Vector3::new(angle_ab.cos(), angle_ab.sin(), 0.0) * radius * 0.55);
    canvas.text(
        (label_at.0 + 10.0, label_at.1),
        &format!("omega = {:.2} deg", m.figures.omega_deg),
        13.0,
        Anchor::Start,
        r##"fill="#d00""##,
    );

    // Front marker: the truck drives toward its cab. Its label goes beyond the arrowhead,
    // on the arrow's line, so that it covers neither the head nor the shaft.
    let front_at = px(corners.centre());
    let front_to = px(corners.centre() + fwd * (corners.a.metric_distance(&corners.b) * 0.25));
    canvas.arrow(front_at, front_to, "#555", 2.0, false);
    let (label_at, anchor) = beyond_tip(front_at, front_to, 10.0);
    canvas.text(label_at, "forward (cab)", 12.0, anchor, r##"fill="#555""##);

    axis_glyph(&mut canvas, &panel, ("x", "y"));
    panel.scale_bar(&mut canvas);
    panel.ticks(&mut canvas, ("x", "y"));
    panel.frame(&mut canvas);

    let side = panel.left + panel.width + 2.0 * PAD_PX;
    let y = legend(
        &mut canvas,
        side,
        TITLE_PX + 10.0,
        "Labels",
        &classified.classes,
    );
    let mut lines = figure_lines(m);
    if !m.source.is_empty() {
        lines.push(format!("by: {}", m.source));
    }
    lines.extend(sweep_lines(cloud));
    text_block(&mut canvas, side, y, "Measurement", &lines);
    Ok(canvas.finish())
}

/// Where a label of 12 px text goes past the tip of the arrow `from -> tip`, `gap` pixels
/// clear of it, and how it is anchored: its near end (or, for an arrow up or down, its
/// middle) toward the tip.
fn beyond_tip(from: Px, tip: Px, gap: f64) -> (Px, Anchor) {
    let (dx, dy) = (tip.0 - from.0, tip.1 - from.1);
    let len = dx.hypot(dy).max(1e-9);
    let (ux, uy) = (dx / len, dy / len);
    let anchor = if ux > 0.5 {
        Anchor::Start
    } else if ux < -0.5 {
        Anchor::End
    } else {
        Anchor::Middle
    };
    // The baseline is 4 px under the text's middle; text is about 9 px tall above it.
    let x = tip.0 + ux * gap;
    let y = tip.1 + uy * (gap + 6.0) + 4.0;
    ((x, y), anchor)
}

/// The platform angles the cloud's beams cover, and, for a sweep a little short of a half
/// or a whole turn, that the thin white wedge from under the scanner is the part not swept
/// (deskew keeps no beam past the last angle sample): lines for a sidebar.
fn sweep_lines(cloud: &PointCloud) -> Vec<String> {
    let Some(alpha) = cloud.alpha_deg.as_ref() else {
        return vec![];
    };
    let (lo, hi) = alpha
        .iter()
        .filter(|a| a.is_finite())
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &a| {
            (lo.min(a), hi.max(a))
        });
    if lo > hi {
        return vec![];
    }
    let span = (hi - lo) as f64;
    let mut lines = vec![format!(
        "sweep: alpha {lo:.1} .. {hi:.1} deg ({span:.1} deg)"
    )];
    for turn in [180.0, 360.0] {
        let short = turn - span;
        if short > 0.05 && short < 5.0 {
            lines.push(format!(
                "  {short:.1} deg short of {}: the thin",
                if turn == 180.0 {
                    "a half turn"
                } else {
                    "a turn"
                }
            ));
            lines.push("  white wedge from the scanner is unswept".to_string());
        }
    }
    lines
}

/// Two small arrows in the top-right corner naming the panel's axes.
fn axis_glyph(canvas: &mut Canvas, panel: &Panel, names: (&str, &str)) {
    let o = (panel.left + panel.width - 60.0, panel.top + 60.0);
    canvas.rect((o.0 - 14.0, o.1 - 50.0), (70.0, 64.0), "none", "white");
    canvas.arrow(o, (o.0 + 40.0, o.1), "black", 1.5, false);
    canvas.arrow(o, (o.0, o.1 - 40.0), "black", 1.5, false);
    canvas.text((o.0 + 44.0, o.1 + 12.0), names.0, 13.0, Anchor::End, "");
    canvas.text((o.0 - 6.0, o.1 - 34.0), names.1, 13.0, Anchor::End, "");
}

/// The `q`-quantile of `values` (sampled to at most 100k values; NaNs ignored).
fn quantile(mut v: Vec<f64>, q: f64) -> Option<f64> {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return None;
    }
    let step = v.len().div_ceil(100_000);
    if step > 1 {
        v = v.into_iter().step_by(step).collect();
    }
    let k = ((v.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
    let (_, x, _) = v.select_nth_unstable_by(k, f64::total_cmp);
    Some(*x)
}

/// Side views of the bed: from its left side (forward to the right) and from its rear
/// (looking toward the cab, the truck's left on the left), each with the floor, the measured
/// board top (floor + height) and the height dimension.
pub fn bed_side_view(
    cloud: &PointCloud,
    m: &Measurement,
    opts: &RenderOptions,
) -> Result<String, StageError> {
    require_world(cloud, "side view")?;
    let corners = Corners::of(m)?;
    let centre = corners.centre();
    let fwd = corners.forward();
    let left = Vector3::z().cross(&fwd);
    let half_len = m.figures.length_mm / 2000.0;
    let half_wid = m.figures.width_mm / 2000.0;
    if !(half_len.is_finite() && half_wid.is_finite() && m.figures.height_mm.is_finite()) {
        return Err(StageError::input(
            "measurement length, width or height is not finite",
        ));
    }
    let height = m.figures.height_mm / 1000.0;
    let floor_z = corners.all().iter().map(|(_, p)| p.z).sum::<f64>() / 4.0;
    // The band of points each view shows: the bed and a little around it sideways, so
    // distant objects do not hide it.
    let band = 0.3_f64.min(opts.margin_m);
    let along = |p: Vector3<f64>| (p - centre).dot(&fwd);
    let across = |p: Vector3<f64>| -(p - centre).dot(&left);
    let in_side_band = |p: Vector3<f64>| (p - centre).dot(&left).abs() <= half_wid + band;
    let in_rear_band = |p: Vector3<f64>| along(p).abs() <= half_len + band;
    // The top of what each view shows: the 99.5 % quantile of z over the points not
    // labelled noise, so that floating dust does not make the picture tall and the bed small.
    let point_labels = cloud.labels_or_default();
    let top_of = |view: &(dyn Fn(Vector3<f64>) -> bool + Sync)| {
        let z: Vec<f64> = (0..cloud.len())
            .into_par_iter()
            .filter(|&i| point_labels[i] != labels::NOISE)
            .map(|i| cloud.point(i))
            .filter(|p| view(*p))
            .map(|p| p.z)
            .collect();
        quantile(z, 0.995)
    };
    let side_span = half_len + opts.margin_m;
    let rear_span = half_wid + opts.margin_m;
    let v_lo = floor_z.min(0.0) - 0.3;
    let v_hi_side = top_of(&|p| in_side_band(p) && along(p).abs() <= side_span)
        .unwrap_or(floor_z + height)
        .max(floor_z + height)
        + 0.3;
    let v_hi_rear = top_of(&|p| in_rear_band(p) && across(p).abs() <= rear_span)
        .unwrap_or(floor_z + height)
        .max(floor_z + height)
        + 0.3;
    let max_h = opts.max_height_px * 0.5;
    let side = Panel::fit(
        PAD_PX,
        TITLE_PX + 22.0,
        opts.max_width_px,
        max_h,
        (-half_len - opts.margin_m, half_len + opts.margin_m),
        (v_lo, v_hi_side),
    );
    let rear_top = side.top + side.height + 60.0;
    let rear = Panel::fit(
        PAD_PX,
        rear_top,
        opts.max_width_px,
        max_h,
        (-half_wid - opts.margin_m, half_wid + opts.margin_m),
        (v_lo, v_hi_rear),
    );
    let plot_w = side.width.max(rear.width);
    let mut canvas = Canvas::new(
        plot_w + SIDEBAR_PX + 3.0 * PAD_PX,
        (rear.top + rear.height + PAD_PX).max(560.0),
    );
    canvas.text(
        (PAD_PX, 28.0),
        "bedscan - bed, side views (frame W; heights along z)",
        18.0,
        Anchor::Start,
        r#"font-weight="bold""#,
    );
    canvas.text(
        (side.left, side.top - 8.0),
        "from the left side (forward to the right)",
        13.0,
        Anchor::Start,
        "",
    );
    canvas.text(
        (rear.left, rear.top - 8.0),
        "from the rear, looking forward (truck's left on the left)",
        13.0,
        Anchor::Start,
        "",
    );

    let classified = classify_by_label(cloud);
    draw_points(&mut canvas, &side, cloud, &classified, opts, |p| {
        in_side_band(p).then(|| (along(p), p.z))
    });
    draw_points(&mut canvas, &rear, cloud, &classified, opts, |p| {
        in_rear_band(p).then(|| (across(p), p.z))
    });

    for (panel, project, span, names) in [
        (
            &side,
            &along as &dyn Fn(Vector3<f64>) -> f64,
            half_len,
            ("rear (B, C)", "front (A, D)"),
        ),
        (
            &rear,
            &across as &dyn Fn(Vector3<f64>) -> f64,
            half_wid,
            ("left (A, B)", "right (C, D)"),
        ),
    ] {
        // Floor: through the corners as they project; board top: the floor raised by height.
        let mut ends: Vec<(f64, f64)> = corners
            .all()
            .iter()
            .map(|(_, p)| (project(*p), p.z))
            .collect();
        ends.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (lo, hi) = (ends[0], ends[3]);
        canvas.line(
            panel.px(lo.0, lo.1),
            panel.px(hi.0, hi.1),
            "#1f78b4",
            2.5,
            "",
        );
        canvas.line(
            panel.px(lo.0, lo.1 + height),
            panel.px(hi.0, hi.1 + height),
            "#000",
            1.5,
            r#"stroke-dasharray="8 4""#,
        );
        // The dimension right of the bed, moved in as far as its label needs to stay inside
        // the panel (about 7.2 px a character at 13 px), but never onto the bed.
        let label = format!("height {:.1} mm", m.figures.height_mm);
        let label_m = (7.2 * label.len() as f64 + 16.0) / panel.px_per_m;
        let x_dim = (span + opts.margin_m * 0.45)
            .min(span + opts.margin_m - label_m)
            .max(span + 0.05);
        let base = panel.px(x_dim, floor_z);
        let top = panel.px(x_dim, floor_z + height);
        canvas.arrow(base, top, "#222", 1.2, true);
        canvas.line(
            panel.px(hi.0, hi.1),
            (base.0 + 8.0, base.1),
            "#888",
            0.8,
            r#"stroke-dasharray="2 3""#,
        );
        canvas.line(
            panel.px(hi.0, hi.1 + height),
            (top.0 + 8.0, top.1),
            "#888",
            0.8,
            r#"stroke-dasharray="2 3""#,
        );
        canvas.text(
            (base.0 + 8.0, (base.1 + top.1) / 2.0 + 4.0),
            &label,
            13.0,
            Anchor::Start,
            "",
        );
        canvas.text(
            panel.px(lo.0, v_lo + 0.08),
            names.0,
            12.0,
            Anchor::Middle,
            "",
        );
        canvas.text(
            panel.px(hi.0, v_lo + 0.08),
            names.1,
            12.0,
            Anchor::Middle,
            "",
        );
        canvas.text(
            panel.px(-span - opts.margin_m * 0.9, floor_z + 0.05),
            &format!("floor z = {:.1} mm", floor_z * 1000.0),
            12.0,
            Anchor::Start,
            r##"fill="#1f78b4""##,
        );
        panel.scale_bar(&mut canvas);
        panel.frame(&mut canvas);
    }

    let sidebar = plot_w + 2.0 * PAD_PX;
    let y = legend(
        &mut canvas,
        sidebar,
        TITLE_PX + 10.0,
        "Labels",
        &classified.classes,
    );
    let mut lines = figure_lines(m);
    lines.extend(wall_height_lines(m));
    lines.push("dashed: floor + measured height".to_string());
    text_block(&mut canvas, sidebar, y, "Measurement", &lines);
    Ok(canvas.finish())
}

/// Per-wall heights if the measurement's quality block has them: any object under a key
/// with "height" in its name whose values are numbers (mm) or objects with a `height_mm`.
fn wall_height_lines(m: &Measurement) -> Vec<String> {
    let mut out = Vec::new();
    let Some(quality) = m.quality.as_object() else {
        return out;
    };
    for (key, value) in quality {
        let Some(walls) = value.as_object().filter(|_| key.contains("height")) else {
            continue;
        };
        for (wall, v) in walls {
            let mm = v
                .as_f64()
                .or_else(|| v.get("height_mm").and_then(|h| h.as_f64()));
            if let Some(mm) = mm {
                if out.is_empty() {
                    out.push("board height per wall:".to_string());
                }
                out.push(format!("  {wall}: {mm:.1} mm"));
            }
        }
    }
    out
}

/// Colour of the k-th plane (1-based; 0 = on no plane).
fn plane_colour(k: u16) -> &'static str {
    const PALETTE: [&str; 8] = [
        "#1b9e77", "#d95f02", "#7570b3", "#e7298a", "#66a61e", "#e6ab02", "#a6761d", "#1f78b4",
    ];
    if k == 0 {
        "#c8c8c8"
    } else {
        PALETTE[(k as usize - 1) % PALETTE.len()]
    }
}

/// What a calibration file says of the RANSAC planes (`diagnostics.planes` and
/// `diagnostics.rejected_planes`, as `calibrate_321` writes them): which plane id it took for
/// each of its three planes, and which it rejected.
#[derive(Default)]
struct PlaneRoles {
    /// (plane id, role name) of the ground, board 2 and board 3, in that order.
    used: Vec<(u16, &'static str)>,
    rejected: Vec<u16>,
}

impl PlaneRoles {
    const NAMES: [&'static str; 3] = ["the ground", "board 2 (over x_W)", "board 3 (over y_W)"];

    fn of(cal: &Calibration) -> Self {
        let id = |v: &serde_json::Value| {
            v.get("plane_id")
                .and_then(|i| i.as_u64())
                .and_then(|i| u16::try_from(i).ok())
        };
        let list = |key: &str| {
            cal.diagnostics
                .get(key)
                .and_then(|p| p.as_array())
                .map(|a| a.iter().map(id).collect::<Vec<_>>())
                .unwrap_or_default()
        };
        let used: Vec<Option<u16>> = list("planes");
        PlaneRoles {
            // All three or none: a file written otherwise (planes given in the options)
            // names no RANSAC planes.
            used: if used.len() == 3 && used.iter().all(Option::is_some) {
                used.iter().flatten().copied().zip(Self::NAMES).collect()
            } else {
                vec![]
            },
            rejected: list("rejected_planes").into_iter().flatten().collect(),
        }
    }

    fn role(&self, k: u16) -> Option<&'static str> {
        self.used.iter().find(|(id, _)| *id == k).map(|(_, r)| *r)
    }
}

/// Groups calibration points by plane id, naming each plane by its role in the calibration
/// (`roles`) or, for a file that names none, by the axis of W its normal is closest to. That
/// is how a person checks the calibration: the ground must come out as z = 0, the board over
/// the x axis as y = 0, the other as x = 0. Drawn underneath: points on no plane, then the
/// planes the calibration rejected (grey), then the ground, then the boards, so that a board
/// seen edge-on from above stays visible over the ground.
fn classify_by_plane(cloud_w: &PointCloud, roles: &PlaneRoles) -> (Classified, Vec<String>) {
    let Some(ids) = cloud_w.plane_id.as_ref() else {
        return (classify_by_label(cloud_w), Vec::new());
    };
    let max_id = ids.iter().copied().max().unwrap_or(0) as usize;
    let mut counts = vec![0usize; max_id + 1];
    for &k in ids.iter() {
        counts[k as usize] += 1;
    }
    let rank = |k: u16| {
        if k == 0 {
            (0, k)
        } else if roles.rejected.contains(&k) {
            (1, k)
        } else {
            match roles.used.iter().position(|(id, _)| *id == k) {
                Some(i) => (3 + i, k),
                None => (2, k),
            }
        }
    };
    let mut present: Vec<u16> = (0..=max_id as u16)
        .filter(|&k| counts[k as usize] > 0)
        .collect();
    present.sort_by_key(|&k| rank(k));
    let mut notes = Vec::new();
    let mut slot = vec![0u16; max_id + 1];
    let mut classes = Vec::new();
    for k in present {
        let count = counts[k as usize];
        slot[k as usize] = classes.len() as u16;
        let rejected = roles.rejected.contains(&k);
        let name = if k == 0 {
            "on no plane".to_string()
        } else if rejected {
            format!("plane {k}: rejected by the calibration")
        } else {
            // A fit on at most ~20k of the plane's points is plenty for naming it.
            let step = count.div_ceil(20_000);
            let fit = fit_plane(
                (0..cloud_w.len())
                    .filter(|&i| ids[i] == k)
                    .step_by(step)
                    .map(|i| cloud_w.point(i))
                    .collect::<Vec<_>>(),
            );
            match fit {
                Some(fit) => {
                    let n = fit.normal;
                    let (axis, which) = [(n.x.abs(), "x"), (n.y.abs(), "y"), (n.z.abs(), "z")]
                        .into_iter()
                        .max_by(|a, b| a.0.total_cmp(&b.0))
                        .unwrap_or((1.0, "z"));
                    let tilt = axis.clamp(-1.0, 1.0).acos().to_degrees();
                    let by_axis = match which {
                        "z" => "ground",
                        "y" => "board over the x axis",
                        _ => "board over the y axis",
                    };
                    notes.push(format!(
                        "plane {k}: {which} = {}, normal {tilt:.2} deg from {which}",
                        fmt_mm(fit.offset / axis.max(1e-12) * n_sign(n, which))
                    ));
                    match roles.role(k) {
                        Some(role) => format!("plane {k}: {role}"),
                        None => format!("plane {k} ({by_axis})"),
                    }
                }
                None => format!("plane {k}"),
            }
        };
        classes.push(Class {
            name,
            colour: if rejected { "#9e9e9e" } else { plane_colour(k) }.to_string(),
            count,
        });
    }
    let of_point = ids.iter().map(|&k| slot[k as usize]).collect();
    // The boards sort last (rank 4 and 5) when both have points.
    let boards_last = if roles.used.len() == 3
        && roles.used[1..]
            .iter()
            .all(|(id, _)| counts.get(*id as usize).is_some_and(|&c| c > 0))
    {
        2
    } else {
        0
    };
    (
        Classified {
            classes,
            of_point,
            boards_last,
        },
        notes,
    )
}

/// The cloud in R with every range corrected as the calibration says (measured = true +
/// offset + slope x (theta - 90 deg)): each point moved back along its beam, whose direction
/// in R is Rz(alpha) (0, cos theta, sin theta) (docs/frames.md). `None` when there is
/// nothing to correct or the cloud lacks the beams' angles (or is multi-layer, whose
/// elevations are not in the cloud).
fn ranges_corrected(cloud: &PointCloud, cal: &Calibration) -> Option<PointCloud> {
    let (offset, slope) = (cal.range_offset_m, cal.range_offset_slope_m_per_deg);
    if (offset == 0.0 && slope == 0.0) || cloud.layer.is_some() {
        return None;
    }
    let (alpha, theta) = (cloud.alpha_deg.as_ref()?, cloud.beam_angle_deg.as_ref()?);
    let moved: Vec<[f32; 3]> = (0..cloud.len())
        .into_par_iter()
        .map(|i| {
            let (a, t) = ((alpha[i] as f64).to_radians(), theta[i] as f64);
            let b = offset + slope * (t - 90.0);
            let t = t.to_radians();
            let dir = Vector3::new(-a.sin() * t.cos(), a.cos() * t.cos(), t.sin());
            let p = cloud.point(i) - dir * b;
            [p.x as f32, p.y as f32, p.z as f32]
        })
        .collect();
    Some(cloud.with_xyz(
        cloud.frame,
        moved.iter().map(|p| p[0]).collect(),
        moved.iter().map(|p| p[1]).collect(),
        moved.iter().map(|p| p[2]).collect(),
    ))
}

/// The sign of the normal's component along `axis` (so a plane's position reads as `x = ...`).
fn n_sign(n: Vector3<f64>, axis: &str) -> f64 {
    let c = match axis {
        "x" => n.x,
        "y" => n.y,
        _ => n.z,
    };
    if c < 0.0 {
        -1.0
    } else {
        1.0
    }
}

/// The calibration sweep in W: top, front and side orthographic views and an axonometric
/// view from the sensor's octant; points coloured by RANSAC plane (or by label when the
/// cloud has no plane ids); the axes of W from o2 and the sensor (the rotation centre o1).
/// `cloud` may be in R (it is moved to W with the calibration) or already in W.
pub fn calibration_view(
    cloud: &PointCloud,
    cal: &Calibration,
    opts: &RenderOptions,
) -> Result<String, StageError> {
    cal.check()
        .map_err(|e| StageError::input(format!("calibration: {e}")))?;
    let world_from_rotation = cal.world_from_rotation();
    // What the calibration believes: in R the ranges are corrected by its offset before the
    // move to W, so the ground comes out at z = 0 (uncorrected, a 10 mm range bias puts it
    // at about -7 mm, which reads as an error of W).
    let (cloud_w, drawn) = match cloud.frame {
        Frame::Rotation => match ranges_corrected(cloud, cal) {
            Some(corrected) => (
                to_world(&corrected, &world_from_rotation),
                "drawn: ranges less the range offset, in W",
            ),
            None => (
                to_world(cloud, &world_from_rotation),
                "drawn: the ranges as measured, in W",
            ),
        },
        Frame::World | Frame::Unknown => (cloud.clone(), "drawn: the cloud as given, in W"),
        Frame::Lidar => return Err(StageError::input(
            "the calibration view needs the cloud in frame R or W, got frame L (deskew it first)",
        )),
    };
    let sensor = world_from_rotation
        .transform_point(&nalgebra::Point3::origin())
        .coords;
    let roles = PlaneRoles::of(cal);
    let (classified, notes) = classify_by_plane(&cloud_w, &roles);

    // Region: the bulk of the points on planes (2..98 % quantiles: the ground reaches far),
    // the origin and the sensor, plus a margin.
    let on_plane = |i: usize| cloud_w.plane_id.as_ref().is_none_or(|ids| ids[i] > 0);
    let range = |axis: usize| {
        let vals = || -> Vec<f64> {
            (0..cloud_w.len())
                .into_par_iter()
                .filter(|&i| on_plane(i))
                .map(|i| cloud_w.point(i)[axis])
                .collect()
        };
        let lo = quantile(vals(), 0.02)
            .unwrap_or(0.0)
            .min(0.0)
            .min(sensor[axis]);
        let hi = quantile(vals(), 0.98)
            .unwrap_or(1.0)
            .max(0.0)
            .max(sensor[axis]);
        (lo - 0.5, hi + 0.5)
    };
    let (rx, ry, rz) = (range(0), range(1), range(2));
    let axis_len = nice_length(((rx.1 - rx.0).max(ry.1 - ry.0).max(rz.1 - rz.0)) / 4.0);

    let pw = opts.max_width_px * 0.55;
    let ph = opts.max_height_px * 0.55;
    let iso_u = |p: Vector3<f64>| (p.y - p.x) / 2f64.sqrt();
    let iso_v = |p: Vector3<f64>| (2.0 * p.z - p.x - p.y) / 6f64.sqrt();
    let corners_box: Vec<Vector3<f64>> = (0..8)
        .map(|b| {
            Vector3::new(
                [rx.0, rx.1][b & 1],
                [ry.0, ry.1][(b >> 1) & 1],
                [rz.0, rz.1][(b >> 2) & 1],
            )
        })
        .collect();
    let iso_range = |f: &dyn Fn(Vector3<f64>) -> f64| {
        let vals: Vec<f64> = corners_box.iter().map(|p| f(*p)).collect();
        (
            vals.iter().copied().fold(f64::INFINITY, f64::min),
            vals.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        )
    };
    let top = Panel::fit(PAD_PX, TITLE_PX + 22.0, pw, ph, rx, ry);
    let front = Panel::fit(PAD_PX, top.top + top.height + 44.0, pw, ph, rx, rz);
    let right_x = PAD_PX * 3.0 + top.width.max(front.width);
    let side = Panel::fit(right_x, TITLE_PX + 22.0, pw, ph, ry, rz);
    let iso = Panel::fit(
        right_x,
        side.top + side.height + 44.0,
        pw,
        ph,
        iso_range(&iso_u),
        iso_range(&iso_v),
    );
    let width = (right_x + side.width.max(iso.width)) + 2.0 * PAD_PX + SIDEBAR_PX;
    let height = (front.top + front.height)
        .max(iso.top + iso.height)
        .max(560.0)
        + PAD_PX;
    let mut canvas = Canvas::new(width, height);
    canvas.text(
        (PAD_PX, 28.0),
        "bedscan - calibration: the three planes and the frame W",
        18.0,
        Anchor::Start,
        r#"font-weight="bold""#,
    );

    type Proj<'a> = &'a (dyn Fn(Vector3<f64>) -> (f64, f64) + Sync);
    let views: [(&Panel, &str, Proj, (&str, &str)); 4] = [
        (&top, "top (looking down -z)", &|p| (p.x, p.y), ("x", "y")),
        (
            &front,
            "front (looking along +y)",
            &|p| (p.x, p.z),
            ("x", "z"),
        ),
        (
            &side,
            "side (looking along -x)",
            &|p| (p.y, p.z),
            ("y", "z"),
        ),
        (
            &iso,
            "axonometric, from the sensor's octant",
            &|p| (iso_u(p), iso_v(p)),
            ("", ""),
        ),
    ];
    let o1_note = "sensor o1";
    for (panel, title, project, names) in views {
        canvas.text(
            (panel.left, panel.top - 8.0),
            title,
            13.0,
            Anchor::Start,
            "",
        );
        // The boards last, over W's axes: seen from above a board is a line along an axis.
        let dots = dots_by_class(panel, &cloud_w, &classified, opts, |p| Some(project(p)));
        let boards = dots.len() - classified.boards_last;
        draw_classes(&mut canvas, &classified, &dots, opts, 0..boards);
        let o = project(Vector3::zeros());
        let o_px = panel.px(o.0, o.1);
        for (axis, name, colour) in [
            (Vector3::x(), "x", "#d00"),
            (Vector3::y(), "y", "#080"),
            (Vector3::z(), "z", "#00d"),
        ] {
            let tip = project(axis * axis_len);
            let tip_px = panel.px(tip.0, tip.1);
            if (tip_px.0 - o_px.0).hypot(tip_px.1 - o_px.1) < 4.0 {
                canvas.circle(o_px, 6.0, colour, "none"); // the axis points at the viewer
                continue;
            }
            canvas.arrow(o_px, tip_px, colour, 2.5, false);
            canvas.text(
                (tip_px.0 + 6.0, tip_px.1 - 4.0),
                &format!("{name}_W"),
                13.0,
                Anchor::Start,
                &format!(r#"fill="{colour}" font-weight="bold""#),
            );
        }
        draw_classes(&mut canvas, &classified, &dots, opts, boards..dots.len());
        canvas.circle(o_px, 3.5, "black", "black");
        canvas.text((o_px.0 - 6.0, o_px.1 + 16.0), "o2", 12.0, Anchor::End, "");
        let s = project(sensor);
        let s_px = panel.px(s.0, s.1);
        canvas.rect(
            (s_px.0 - 5.0, s_px.1 - 5.0),
            (10.0, 10.0),
            "black",
            "#ffeb3b",
        );
        canvas.text(
            (s_px.0 + 8.0, s_px.1 + 4.0),
            o1_note,
            12.0,
            Anchor::Start,
            "",
        );
        if !names.0.is_empty() {
            panel.scale_bar(&mut canvas);
        }
        panel.frame(&mut canvas);
    }

    let sidebar = width - SIDEBAR_PX - PAD_PX;
    let y = legend(
        &mut canvas,
        sidebar,
        TITLE_PX + 10.0,
        "Points",
        &classified.classes,
    );
    let mut lines = vec![drawn.to_string()];
    lines.extend(notes);
    lines.extend(sweep_lines(&cloud_w));
    if !roles.rejected.is_empty() {
        lines.push("rejected planes: see rejected_planes in the file".to_string());
    }
    let o2_r = cal.origin_in_rotation() * 1000.0;
    lines.push(format!(
        "o2 in R: ({:.1}, {:.1}, {:.1}) mm",
        o2_r.x, o2_r.y, o2_r.z
    ));
    lines.push(format!(
        "sensor o1 in W: ({:.1}, {:.1}, {:.1}) mm",
        sensor.x * 1000.0,
        sensor.y * 1000.0,
        sensor.z * 1000.0
    ));
    lines.push(format!(
        "range offset: {}",
        fmt_with_sigma_mm(cal.range_offset_m, cal.range_offset_sigma_m)
    ));
    lines.push("world_from_rotation:".to_string());
    for row in cal.world_from_rotation.iter().take(3) {
        lines.push(format!(
            "  [{:+.5} {:+.5} {:+.5} {:+.4}]",
            row[0], row[1], row[2], row[3]
        ));
    }
    lines.push(format!("axes: {} m arrows from o2", axis_len));
    text_block(&mut canvas, sidebar, y, "Calibration", &lines);
    Ok(canvas.finish())
}

/// The cloud moved from R to W (attributes shared).
fn to_world(cloud: &PointCloud, world_from_rotation: &Matrix4<f64>) -> PointCloud {
    let n = cloud.len();
    let (mut x, mut y, mut z) = (
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    );
    for i in 0..n {
        let p = world_from_rotation.transform_point(&nalgebra::Point3::from(cloud.point(i)));
        x.push(p.x as f32);
        y.push(p.y as f32);
        z.push(p.z as f32);
    }
    cloud.with_xyz(Frame::World, x, y, z)
}
