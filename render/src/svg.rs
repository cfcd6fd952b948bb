//! A minimal SVG writer: a canvas in pixels and panels that map metres to pixels with one
//! scale for both axes (a picture of a bed must not stretch it). Written by hand because the
//! pictures need only dots, lines, text and arcs, and a direct writer keeps the files small.

use std::fmt::Write;

/// Pixel coordinates (SVG: x right, y down).
pub type Px = (f64, f64);

/// Escapes text for an SVG text node or attribute.
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            _ => out.push(c),
        }
    }
    out
}

/// Text anchor (horizontal alignment).
#[derive(Clone, Copy)]
pub enum Anchor {
    Start,
    Middle,
    End,
}

impl Anchor {
    fn name(self) -> &'static str {
        match self {
            Anchor::Start => "start",
            Anchor::Middle => "middle",
            Anchor::End => "end",
        }
    }
}

/// An SVG document being written.
pub struct Canvas {
    pub width: f64,
    pub height: f64,
    body: String,
}

impl Canvas {
    pub fn new(width: f64, height: f64) -> Self {
        Canvas {
            width,
            height,
            body: String::new(),
        }
    }

    /// The finished document.
    pub fn finish(self) -> String {
        let mut out = String::with_capacity(self.body.len() + 512);
        let _ = writeln!(
            out,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w:.0}" height="{h:.0}" viewBox="0 0 {w:.0} {h:.0}" font-family="DejaVu Sans, Helvetica, Arial, sans-serif" font-size="13">"#,
            w = self.width,
            h = self.height
        );
        let _ = writeln!(out, r#"<rect width="100%" height="100%" fill="white"/>"#);
        out.push_str(&self.body);
        out.push_str("</svg>\n");
        out
    }

    pub fn raw(&mut self, element: &str) {
        self.body.push_str(element);
        self.body.push('\n');
    }

    /// Text with a white halo, so labels stay legible over dense points.
    pub fn text(&mut self, at: Px, text: &str, size: f64, anchor: Anchor, style: &str) {
        let _ = writeln!(
            self.body,
            r#"<text x="{:.1}" y="{:.1}" font-size="{size:.0}" text-anchor="{}" paint-order="stroke" stroke="white" stroke-width="3" stroke-linejoin="round" {style}>{}</text>"#,
            at.0,
            at.1,
            anchor.name(),
            escape(text)
        );
    }

    pub fn line(&mut self, a: Px, b: Px, stroke: &str, width: f64, extra: &str) {
        let _ = writeln!(
            self.body,
            r#"<line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="{stroke}" stroke-width="{width}" {extra}/>"#,
            a.0, a.1, b.0, b.1
        );
    }

    pub fn polyline(&mut self, points: &[Px], closed: bool, stroke: &str, width: f64, fill: &str) {
        let mut d = String::new();
        for (i, p) in points.iter().enumerate() {
            let _ = write!(
                d,
                "{}{:.1} {:.1}",
                if i == 0 { "M" } else { " L" },
                p.0,
                p.1
            );
        }
        if closed {
            d.push_str(" Z");
        }
        let _ = writeln!(
            self.body,
            r#"<path d="{d}" stroke="{stroke}" stroke-width="{width}" fill="{fill}" stroke-linejoin="round"/>"#
        );
    }

    /// A line with an arrow head at `b` (and at `a` too when `both`).
    pub fn arrow(&mut self, a: Px, b: Px, stroke: &str, width: f64, both: bool) {
        self.line(a, b, stroke, width, "");
        self.arrow_head(a, b, stroke, width);
        if both {
            self.arrow_head(b, a, stroke, width);
        }
    }

    fn arrow_head(&mut self, from: Px, tip: Px, colour: &str, width: f64) {
        let (dx, dy) = (tip.0 - from.0, tip.1 - from.1);
        let len = (dx * dx + dy * dy).sqrt();
        if len < 1e-9 {
            return;
        }
        let (ux, uy) = (dx / len, dy / len);
        let size = 6.0 + 2.0 * width;
        let back = (tip.0 - ux * size, tip.1 - uy * size);
        let side = (-uy * size * 0.4, ux * size * 0.4);
        self.polyline(
            &[
                tip,
                (back.0 + side.0, back.1 + side.1),
                (back.0 - side.0, back.1 - side.1),
            ],
            true,
            colour,
            0.5,
            colour,
        );
    }

    pub fn circle(&mut self, at: Px, r: f64, stroke: &str, fill: &str) {
        let _ = writeln!(
            self.body,
            r#"<circle cx="{:.1}" cy="{:.1}" r="{r}" stroke="{stroke}" stroke-width="1.5" fill="{fill}"/>"#,
            at.0, at.1
        );
    }

    pub fn rect(&mut self, at: Px, size: Px, stroke: &str, fill: &str) {
        let _ = writeln!(
            self.body,
            r#"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" stroke="{stroke}" fill="{fill}"/>"#,
            at.0, at.1, size.0, size.1
        );
    }

    /// Dots of one colour, as one path of zero-length round-capped segments (about 12 bytes
    /// a dot, far smaller than one `<circle>` each).
    pub fn dots(&mut self, points: &[Px], colour: &str, diameter: f64) {
        if points.is_empty() {
            return;
        }
        let mut d = String::with_capacity(points.len() * 14);
        for p in points {
            d.push('M');
            push_tenths(&mut d, p.0);
            d.push(' ');
            push_tenths(&mut d, p.1);
            d.push_str("h0");
        }
        let _ = writeln!(
            self.body,
            r#"<path d="{d}" stroke="{colour}" stroke-width="{diameter}" stroke-linecap="round" fill="none"/>"#
        );
    }
}

/// Writes `v` with one decimal through integer formatting (float formatting dominates the
/// cost of a picture with 10^5 dots otherwise).
fn push_tenths(out: &mut String, v: f64) {
    let tenths = (v * 10.0).round() as i64;
    if tenths < 0 {
        out.push('-');
    }
    let t = tenths.unsigned_abs();
    let _ = write!(out, "{}.{}", t / 10, t % 10);
}

/// A rectangle of the canvas showing metres (u right, v up) at one scale.
#[derive(Clone, Copy, Debug)]
pub struct Panel {
    /// Top-left pixel of the panel's plot area.
    pub left: f64,
    pub top: f64,
    /// Plot area size in pixels.
    pub width: f64,
    pub height: f64,
    /// Pixels per metre, the same along u and v.
    pub px_per_m: f64,
    /// The metre coordinates at the plot area's left and top edges.
    pub u_min: f64,
    pub v_max: f64,
}

impl Panel {
    /// A panel showing `[u_min, u_max] x [v_min, v_max]` metres in at most `max_w x max_h`
    /// pixels; the plot area takes the aspect ratio of the region.
    pub fn fit(left: f64, top: f64, max_w: f64, max_h: f64, u: (f64, f64), v: (f64, f64)) -> Self {
        let du = (u.1 - u.0).max(1e-3);
        let dv = (v.1 - v.0).max(1e-3);
        let px_per_m = (max_w / du).min(max_h / dv);
        Panel {
            left,
            top,
            width: du * px_per_m,
            height: dv * px_per_m,
            px_per_m,
            u_min: u.0,
            v_max: v.1,
        }
    }

    #[inline]
    pub fn px(&self, u: f64, v: f64) -> Px {
        (
            self.left + (u - self.u_min) * self.px_per_m,
            self.top + (self.v_max - v) * self.px_per_m,
        )
    }

    pub fn contains(&self, p: Px) -> bool {
        p.0 >= self.left
            && p.0 <= self.left + self.width
            && p.1 >= self.top
            && p.1 <= self.top + self.height
    }

    /// Frames the plot area.
    pub fn frame(&self, canvas: &mut Canvas) {
        canvas.rect(
            (self.left, self.top),
            (self.width, self.height),
            "#999",
            "none",
        );
    }

    /// A scale bar of a round length (1, 2 or 5 x 10^k m, about a fifth of the width) in the
    /// lower-left corner.
    pub fn scale_bar(&self, canvas: &mut Canvas) {
        let target_m = self.width / self.px_per_m / 5.0;
        let len_m = nice_length(target_m);
        let len_px = len_m * self.px_per_m;
        let y = self.top + self.height - 14.0;
        let x = self.left + 14.0;
        canvas.rect((x - 4.0, y - 20.0), (len_px + 8.0, 28.0), "none", "white");
        canvas.line((x, y), (x + len_px, y), "black", 3.0, "");
        canvas.line((x, y - 6.0), (x, y + 4.0), "black", 1.5, "");
        canvas.line(
            (x + len_px, y - 6.0),
            (x + len_px, y + 4.0),
            "black",
            1.5,
            "",
        );
        let label = if len_m >= 1.0 {
            format!("{len_m} m")
        } else {
            format!("{:.0} mm", len_m * 1000.0)
        };
        canvas.text(
            (x + len_px / 2.0, y - 7.0),
            &label,
            12.0,
            Anchor::Middle,
            "",
        );
    }
}

impl Panel {
    /// Coordinate ticks outside the plot area: along the bottom edge for u and the left
    /// edge for v, every round step (1, 2 or 5 x 10^k m, about eight along the longer
    /// side), labelled in metres, with the axes' names (`names`) after the last labels.
    /// Needs [`TICKS_LEFT_PX`] free left of the panel and [`TICKS_BELOW_PX`] below it.
    pub fn ticks(&self, canvas: &mut Canvas, names: (&str, &str)) {
        let span_u = self.width / self.px_per_m;
        let span_v = self.height / self.px_per_m;
        let step = nice_length(span_u.max(span_v) / 8.0);
        let decimals = if step >= 1.0 {
            0
        } else {
            (-step.log10()).ceil() as usize
        };
        let label = |value: f64| {
            let text = format!("{value:.decimals$}");
            // No "-0" for a tick at zero.
            if text.trim_start_matches(['-', '0', '.']).is_empty() {
                text.trim_start_matches('-').to_string()
            } else {
                text
            }
        };
        let steps = |from: f64, span: f64| {
            ((from / step).ceil() as i64)..=(((from + span) / step).floor() as i64)
        };
        let bottom = self.top + self.height;
        for k in steps(self.u_min, span_u) {
            let u = k as f64 * step;
            let x = self.left + (u - self.u_min) * self.px_per_m;
            canvas.line((x, bottom), (x, bottom + 5.0), "#666", 1.0, "");
            canvas.text((x, bottom + 17.0), &label(u), 11.0, Anchor::Middle, "");
        }
        canvas.text(
            (self.left + self.width, bottom + 31.0),
            &format!("{} (m)", names.0),
            11.0,
            Anchor::End,
            "",
        );
        let v_min = self.v_max - span_v;
        for k in steps(v_min, span_v) {
            let v = k as f64 * step;
            let y = self.top + (self.v_max - v) * self.px_per_m;
            canvas.line((self.left - 5.0, y), (self.left, y), "#666", 1.0, "");
            canvas.text((self.left - 7.0, y + 4.0), &label(v), 11.0, Anchor::End, "");
        }
        canvas.text(
            (self.left - 7.0, self.top - 6.0),
            &format!("{} (m)", names.1),
            11.0,
            Anchor::End,
            "",
        );
    }
}

/// Room [`Panel::ticks`] needs left of a panel (labels of up to four characters).
pub const TICKS_LEFT_PX: f64 = 36.0;
/// Room [`Panel::ticks`] needs below a panel (labels and the axis name).
pub const TICKS_BELOW_PX: f64 = 36.0;

/// The largest of 1, 2, 5 x 10^k not above `target` (and at least 1 mm).
pub fn nice_length(target: f64) -> f64 {
    let target = target.max(1e-3);
    let decade = 10f64.powf(target.log10().floor());
    [5.0, 2.0, 1.0]
        .into_iter()
        .map(|m| m * decade)
        .find(|&l| l <= target * (1.0 + 1e-9))
        .unwrap_or(decade)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn panel_keeps_one_scale_and_flips_v() {
        let p = Panel::fit(10.0, 20.0, 800.0, 800.0, (0.0, 4.0), (0.0, 2.0));
        assert_eq!(p.px_per_m, 200.0);
        assert_eq!((p.width, p.height), (800.0, 400.0));
        assert_eq!(p.px(0.0, 2.0), (10.0, 20.0));
        assert_eq!(p.px(4.0, 0.0), (810.0, 420.0));
    }

    #[test]
    fn nice_lengths() {
        assert_eq!(nice_length(0.9), 0.5);
        assert_eq!(nice_length(1.0), 1.0);
        assert_eq!(nice_length(3.7), 2.0);
        assert_eq!(nice_length(7.0), 5.0);
        assert_eq!(nice_length(12.0), 10.0);
    }

    #[test]
    fn tenths_match_float_formatting() {
        for v in [0.0, 0.04, 0.05, 1.25, 12.349, 999.96, -3.26] {
            let mut s = String::new();
            push_tenths(&mut s, v);
            assert_eq!(s, format!("{:.1}", (v * 10.0f64).round() / 10.0), "{v}");
        }
    }

    #[test]
    fn ticks_sit_on_round_metres_with_their_labels() {
        // 0..4 m across 800 px: a tick every 0.5 m, labelled 0.0 .. 4.0.
        let p = Panel::fit(50.0, 20.0, 800.0, 800.0, (-0.1, 3.9), (-1.3, 0.7));
        let mut canvas = Canvas::new(900.0, 900.0);
        p.ticks(&mut canvas, ("x", "y"));
        let svg = canvas.finish();
        assert!(
            svg.contains(">0.0</text>") && svg.contains(">3.5</text>"),
            "{svg}"
        );
        assert!(!svg.contains(">-0.0<") && !svg.contains(">4.0<"), "{svg}");
        assert!(
            svg.contains(">-1.0</text>") && svg.contains(">0.5</text>"),
            "{svg}"
        );
        assert!(svg.contains(">x (m)<") && svg.contains(">y (m)<"), "{svg}");
        // The tick at u = 0 is 0.1 m right of the left edge.
        assert!(
            svg.contains(r#"<line x1="70.0" y1="420.0" x2="70.0" y2="425.0""#),
            "{svg}"
        );
    }

    #[test]
    fn text_is_escaped() {
        assert_eq!(escape("a<b & \"c\""), "a&lt;b &amp; &quot;c&quot;");
    }
}
