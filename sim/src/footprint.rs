//! The LMS1xx's beam footprint (docs/footprint.md): the beam is a cone, not a line, so a beam
//! that straddles an edge sees two surfaces at once, and what it reports depends on how the
//! scanner's pulse detection treats the two echoes.
//!
//! Model (scene option `beam`, off by default so earlier scenes give the same bytes):
//! - **Spot.** SICK's LMS1xx operating instructions give the measured spot's diameter as
//!   `range * 0.015 rad + 8 mm`: a cone from an 8 mm aperture diverging at 0.015 rad. Both
//!   numbers are options (`divergence_rad`, `offset_m`).
//! - **Sub-rays.** The spot's disc is cut into a centre cell and `rings` rings of `6 j` cells
//!   (ring j), each cell a sub-ray from its point of the aperture in its direction of the cone,
//!   carrying the share of the beam's power that the intensity `profile` puts on the cell:
//!   `gaussian` (1/e^2 radius at the spot's edge, truncated there) or `top_hat` (uniform).
//! - **Returns.** A sub-ray that hits a surface returns the power
//!   `share * remission * |cos incidence| / range^2` (Lambertian), remission = RSSI / 255 of
//!   the surface. The sub-rays' returns are grouped per surface (object face); each group is
//!   one echo at its power-weighted range. Echoes closer together than one `pulse_length_m`
//!   cannot be told apart by the receiver: they merge (in range order) into one echo at their
//!   power-weighted range. The scanner reports the first (nearest) echo whose power reaches
//!   `trigger_power`; when none does, there is no echo.
//!
//! `trigger_power` is in units of a full beam returned at normal incidence from a white
//! (remission 1) Lambertian surface 1 m away. Its default is the LMS1xx data sheets' "18 m at
//! 10 % remission" detection limit: 0.1 / 18^2 = 3.1e-4.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::error::SimError;
use crate::scene::finite_in;
use crate::world::World;

/// Which beam the simulator casts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Footprint {
    /// A thin beam: one ray, the nearest surface's range (the model of every earlier
    /// release; same bytes).
    #[default]
    None,
    /// The spot model of this module.
    Spot,
}

/// How the beam's power is spread over its spot.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SpotProfile {
    /// Gaussian with its 1/e^2 radius at the spot's edge (the usual definition of a laser
    /// beam's diameter), truncated there.
    #[default]
    Gaussian,
    /// Uniform over the spot.
    TopHat,
}

/// The beam model: scene option `beam`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BeamModel {
    /// `none` (thin beam, default) or `spot`.
    pub footprint: Footprint,
    /// Growth of the spot's diameter with range, radians (LMS1xx: 0.015).
    pub divergence_rad: f64,
    /// The spot's diameter at the scanner, metres (LMS1xx: 0.008).
    pub offset_m: f64,
    /// `gaussian` (default) or `top_hat`.
    pub profile: SpotProfile,
    /// Rings of sub-rays around the centre one: 1 + 3 rings (rings + 1) sub-rays per beam
    /// (3: 37). Cost grows with it; 3 resolves an edge to 1/7 of the spot.
    pub rings: u32,
    /// Two echoes closer than this (metres, in range) merge into one. SICK does not publish
    /// the LMS1xx's pulse duration; 0.3 m is c * 2 ns / 2, a pulse of the few nanoseconds
    /// pulsed 905 nm laser diodes of this class emit (an assumption: set it if you know).
    pub pulse_length_m: f64,
    /// Least power of an echo that triggers the measurement, in units of a full beam from a
    /// white Lambertian surface at normal incidence 1 m away. Default 3.1e-4: the data
    /// sheets' 18 m range at 10 % remission.
    pub trigger_power: f64,
}

impl Default for BeamModel {
    fn default() -> Self {
        BeamModel {
            footprint: Footprint::None,
            divergence_rad: 0.015,
            offset_m: 0.008,
            profile: SpotProfile::Gaussian,
            rings: 3,
            pulse_length_m: 0.3,
            trigger_power: 0.1 / (18.0 * 18.0),
        }
    }
}

impl BeamModel {
    /// Checks every value; the error names the field.
    pub fn validate(&self) -> Result<(), SimError> {
        finite_in("beam.divergence_rad", self.divergence_rad, 0.0, 0.1)?;
        finite_in("beam.offset_m", self.offset_m, 0.0, 0.1)?;
        finite_in("beam.pulse_length_m", self.pulse_length_m, 0.0, 10.0)?;
        finite_in("beam.trigger_power", self.trigger_power, 0.0, 1.0)?;
        if !(1..=10).contains(&self.rings) {
            return Err(SimError::invalid(
                "beam.rings",
                format!("{} is outside [1, 10]", self.rings),
            ));
        }
        Ok(())
    }
}

/// One sub-ray's return.
#[derive(Clone, Copy, Debug)]
pub struct SubHit {
    range: f64,
    primitive: usize,
    face: u8,
    power: f64,
}

/// An echo: power-weighted range of its sub-rays, their power, and the primitive that gave
/// most of it.
#[derive(Clone, Copy, Debug)]
struct Echo {
    weighted: f64,
    power: f64,
    primitive: usize,
    primitive_power: f64,
}

impl Echo {
    fn range(&self) -> f64 {
        self.weighted / self.power
    }
    fn absorb(&mut self, other: &Echo) {
        self.weighted += other.weighted;
        self.power += other.power;
        if other.primitive_power > self.primitive_power {
            self.primitive = other.primitive;
            self.primitive_power = other.primitive_power;
        }
    }
}

/// The spot model, precomputed from a [`BeamModel`].
#[derive(Clone, Debug)]
pub struct Spot {
    /// Unit-disc position and power share (summing to 1) of every sub-ray: centre first,
    /// outer ring last.
    cells: Vec<([f64; 2], f64)>,
    /// Index of the outer ring's first cell.
    outer: usize,
    half_divergence: f64,
    half_offset: f64,
    pulse_length: f64,
    trigger_power: f64,
}

impl Spot {
    /// The spot of `model`, `None` for the thin beam.
    pub fn new(model: &BeamModel) -> Option<Spot> {
        if model.footprint == Footprint::None {
            return None;
        }
        let m = model.rings as usize;
        // Ring j spans radii [edge(j - 1), edge(j)] of the unit disc; the centre cell
        // [0, edge(0)].
        let edge = |j: usize| (j as f64 + 0.5) / (m as f64 + 0.5);
        let power_within = |r: f64| match model.profile {
            SpotProfile::TopHat => r * r,
            SpotProfile::Gaussian => 1.0 - (-2.0 * r * r).exp(),
        };
        let mut cells = vec![([0.0, 0.0], power_within(edge(0)))];
        let mut outer = 0;
        for j in 1..=m {
            let (a, b) = (edge(j - 1), edge(j));
            // The cell's point: the radius that halves the annulus's area.
            let radius = ((a * a + b * b) / 2.0).sqrt();
            let share = (power_within(b) - power_within(a)) / (6 * j) as f64;
            outer = cells.len();
            // Odd rings turned by half a cell, so neighbouring rings do not line up.
            let turn = if j % 2 == 1 { 0.5 } else { 0.0 };
            for i in 0..6 * j {
                let phi = std::f64::consts::TAU * (i as f64 + turn) / (6 * j) as f64;
                cells.push(([radius * phi.cos(), radius * phi.sin()], share));
            }
        }
        let total: f64 = cells.iter().map(|c| c.1).sum();
        for c in &mut cells {
            c.1 /= total;
        }
        Some(Spot {
            cells,
            outer,
            half_divergence: model.divergence_rad / 2.0,
            half_offset: model.offset_m / 2.0,
            pulse_length: model.pulse_length_m,
            trigger_power: model.trigger_power,
        })
    }

    /// Sub-rays per beam.
    pub fn sub_rays(&self) -> usize {
        self.cells.len()
    }

    /// What the scanner measures for the beam from `origin` along unit `dir`: the reported
    /// range and the primitive that gave most of the echo's power, or `None` (no echo strong
    /// enough). `across` is a unit vector perpendicular to `dir` (the scan plane's normal);
    /// `hits` is scratch space.
    pub fn echo(
        &self,
        world: &World,
        origin: &Vector3<f64>,
        dir: &Vector3<f64>,
        across: &Vector3<f64>,
        hits: &mut Vec<SubHit>,
    ) -> Option<(f64, usize)> {
        let in_plane = dir.cross(across);
        let ray = |k: usize| {
            let [u, v] = self.cells[k].0;
            let off = across * u + in_plane * v;
            (
                origin + off * self.half_offset,
                (dir + off * self.half_divergence).normalize(),
            )
        };
        hits.clear();
        let mut record =
            |k: usize, o: &Vector3<f64>, d: &Vector3<f64>, hit| -> Option<(u8, bool)> {
                let (range, primitive): (f64, usize) = hit?;
                let prim = &world.primitives[primitive];
                let (normal, face, planar) = prim.shape.surface_at(&(o + d * range));
                let remission = prim.rssi as f64 / 255.0;
                let power = self.cells[k].1 * remission * normal.dot(d).abs() / (range * range);
                hits.push(SubHit {
                    range,
                    primitive,
                    face,
                    power,
                });
                Some((face, planar))
            };
        // The centre and the outer ring through the whole scene. When they all land on one
        // planar face, the spot lies on that face (a face is convex), so the inner sub-rays
        // need only that primitive.
        let mut single: Option<(usize, u8, bool)> = None;
        let mut uniform = true;
        for k in std::iter::once(0).chain(self.outer..self.cells.len()) {
            let (o, d) = ray(k);
            let hit = world.cast(&o, &d);
            match (record(k, &o, &d, hit), hit) {
                (Some((face, planar)), Some((_, p))) => match single {
                    None => single = Some((p, face, planar)),
                    Some((p0, f0, _)) if p0 == p && f0 == face => {}
                    _ => uniform = false,
                },
                _ => uniform = false,
            }
        }
        let shortcut = single.filter(|s| uniform && s.2).map(|s| s.0);
        for k in 1..self.outer {
            let (o, d) = ray(k);
            let hit = shortcut
                .and_then(|p| world.primitives[p].shape.intersect(&o, &d).map(|t| (t, p)))
                .or_else(|| world.cast(&o, &d));
            record(k, &o, &d, hit);
        }
        self.detect(hits)
    }

    /// Groups the sub-rays' returns per surface, merges echoes within a pulse length and
    /// picks the first that triggers.
    fn detect(&self, hits: &[SubHit]) -> Option<(f64, usize)> {
        let mut groups: Vec<(usize, u8, Echo)> = Vec::with_capacity(4);
        for h in hits.iter().filter(|h| h.power > 0.0) {
            let echo = Echo {
                weighted: h.power * h.range,
                power: h.power,
                primitive: h.primitive,
                primitive_power: h.power,
            };
            match groups
                .iter_mut()
                .find(|g| g.0 == h.primitive && g.1 == h.face)
            {
                Some(g) => {
                    g.2.weighted += echo.weighted;
                    g.2.power += echo.power;
                    g.2.primitive_power += echo.power;
                }
                None => groups.push((h.primitive, h.face, echo)),
            }
        }
        let mut echoes: Vec<Echo> = groups.into_iter().map(|g| g.2).collect();
        echoes.sort_by(|a, b| a.range().total_cmp(&b.range()));
        let mut merged: Vec<Echo> = Vec::with_capacity(echoes.len());
        for e in echoes {
            match merged.last_mut() {
                Some(last) if e.range() - last.range() <= self.pulse_length => last.absorb(&e),
                _ => merged.push(e),
            }
        }
        merged
            .iter()
            .find(|e| e.power >= self.trigger_power)
            .map(|e| (e.range(), e.primitive))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::Scene;

    /// A scanner 6 m above the ground looking down, a 2 m wide board (0.3 m high, 2 cm
    /// thick) standing on the ground across y = 0 and, when `wall` is set, a wall 0.1 m
    /// behind it instead of open ground beyond.
    fn world(board_top_m: f64, behind: &str) -> World {
        let yaml = format!(
            r#"
name: footprint-test
platform: {{ rate_deg_s: 10.0, duration_s: 0.1 }}
mounting: {{ position_m: [0.0, -3.0, 6.0], axis: down }}
objects:
  - type: ground
  - {{ type: box, centre_m: [0.0, 0.01, {}], size_m: [2.0, 0.02, {board_top_m}], rssi: 150 }}
  {behind}
"#,
            board_top_m / 2.0
        );
        World::build(&Scene::from_yaml_str(&yaml).unwrap()).unwrap()
    }

    fn spot(model: BeamModel) -> Spot {
        Spot::new(&BeamModel {
            footprint: Footprint::Spot,
            ..model
        })
        .unwrap()
    }

    /// The beam from the scanner at (0, -3, 6) toward `target`.
    fn beam(target: Vector3<f64>) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        let o = Vector3::new(0.0, -3.0, 6.0);
        let d = (target - o).normalize();
        (o, d, d.cross(&Vector3::x()).normalize())
    }

    #[test]
    fn shares_sum_to_one_and_the_centre_is_brightest_under_a_gaussian() {
        for profile in [SpotProfile::Gaussian, SpotProfile::TopHat] {
            let s = spot(BeamModel {
                profile,
                ..BeamModel::default()
            });
            assert_eq!(s.sub_rays(), 37);
            let total: f64 = s.cells.iter().map(|c| c.1).sum();
            assert!((total - 1.0).abs() < 1e-12);
            let centre = s.cells[0].1;
            let edge = s.cells[s.outer].1;
            match profile {
                SpotProfile::Gaussian => assert!(centre > 3.0 * edge),
                // Nearly equal-area cells: the centre disc is 3/4 of a ring cell.
                SpotProfile::TopHat => assert!((centre / edge - 0.75).abs() < 0.01),
            }
        }
    }

    #[test]
    fn a_flat_surface_far_from_edges_gives_the_thin_beam_range() {
        let w = world(0.3, "");
        let s = spot(BeamModel::default());
        let mut hits = vec![];
        // Ground points from straight below to 65 deg incidence, well away from the board.
        for target in [
            Vector3::new(0.0, -3.0, 0.0),
            Vector3::new(1.0, -5.0, 0.0),
            Vector3::new(4.0, -10.0, 0.0),
            Vector3::new(-2.0, -15.0, 0.0),
        ] {
            let (o, d, across) = beam(target);
            let thin = w.cast(&o, &d).unwrap();
            let (range, p) = s.echo(&w, &o, &d, &across, &mut hits).unwrap();
            assert_eq!(p, thin.1);
            // Obliquely the spot spans up to 0.2 m of range; 1/r^2 and the incidence favour
            // its near side, which moves the centroid by about a millimetre at 13 m, 60 deg.
            let tolerance = if d.z.abs() > 0.99 { 2e-4 } else { 1.5e-3 };
            assert!(
                (range - thin.0).abs() < tolerance,
                "{target:?}: spot {range} thin {}",
                thin.0
            );
        }
    }

    /// (centre ray's distance above the board's top edge along the board's face, reported
    /// range, thin range) for beams stepped across the top edge of the board.
    fn across_the_top(w: &World, s: &Spot) -> Vec<(f64, f64, f64)> {
        let mut hits = vec![];
        (-60..=60)
            .map(|i| {
                // Aim at the board's far face line y = 0 at heights around its top.
                let z = 0.3 + i as f64 * 0.002;
                let (o, d, across) = beam(Vector3::new(0.0, 0.0, z));
                let thin = w.cast(&o, &d).unwrap().0;
                let range = s
                    .echo(w, &o, &d, &across, &mut hits)
                    .map_or(f64::NAN, |e| e.0);
                (z - 0.3, range, thin)
            })
            .collect()
    }

    #[test]
    fn an_edge_in_front_of_a_close_wall_merges_into_a_range_between_the_two() {
        // A wall 2 cm behind the board's back: its echo and the board's are well within one
        // pulse length.
        let w = world(
            0.3,
            "- { type: box, centre_m: [0.0, 0.2, 1.0], size_m: [2.0, 0.3, 2.0], rssi: 150 }",
        );
        let s = spot(BeamModel::default());
        let rows = across_the_top(&w, &s);
        // For the same beam: its range to the board's face plane (y = 0) and to the wall's
        // (y = 0.05).
        let planes = |lift: f64| {
            let (_, d, _) = beam(Vector3::new(0.0, 0.0, 0.3 + lift));
            (3.0 / d.y, 3.05 / d.y)
        };
        let mixed = |r: &(f64, f64, f64)| {
            let (board, wall) = planes(r.0);
            r.1 > board + 0.005 && r.1 < wall - 0.005
        };
        // The beam aimed at the edge itself reports neither surface, but a range between.
        let at = rows.iter().find(|r| r.0.abs() < 1e-9).unwrap();
        assert!(mixed(at), "{at:?}, planes at {:?}", planes(0.0));
        // And so do its neighbours: the range moves from the board's to the wall's through
        // the values between, over several beams.
        let between = rows.iter().filter(|r| mixed(r)).count();
        assert!(between >= 5, "only {between} mixed beams");
    }

    #[test]
    fn an_edge_over_open_ground_reaches_further_than_it_is() {
        // The ground 0.3 m+ behind the board's top: two echoes; the board's, first, triggers
        // as soon as enough of the spot is on it, so the edge seems to reach beyond its top.
        let w = world(0.3, "");
        let s = spot(BeamModel::default());
        let rows = across_the_top(&w, &s);
        // Beams whose centre passes over the board but which still report the board.
        let extended: Vec<f64> = rows
            .iter()
            .filter(|r| r.0 > 0.0 && (r.1 - r.2).abs() > 0.1)
            .map(|r| r.0)
            .collect();
        let reach = extended.iter().copied().fold(0.0, f64::max);
        // Spot diameter there: about 6.7 m * 0.015 + 8 mm = 108 mm. Along the board's face the
        // reach is the board-side part of the spot that triggers; a low threshold lets a
        // small sliver trigger, so nearly half the spot's diameter (seen obliquely, more).
        assert!(reach > 0.03 && reach < 0.15, "reach {reach} m");
        // A threshold the board can only pass with most of the spot on it shortens it.
        let strict = spot(BeamModel {
            trigger_power: 0.0030,
            ..BeamModel::default()
        });
        let rows = across_the_top(&w, &strict);
        let strict_reach = rows
            .iter()
            .filter(|r| r.0 > 0.0 && (r.1 - r.2).abs() > 0.1)
            .map(|r| r.0)
            .fold(0.0, f64::max);
        assert!(strict_reach < reach, "{strict_reach} vs {reach}");
    }

    #[test]
    fn nothing_triggers_below_the_threshold() {
        let w = world(0.3, "");
        let s = spot(BeamModel {
            trigger_power: 1.0,
            ..BeamModel::default()
        });
        let (o, d, across) = beam(Vector3::new(0.0, -3.0, 0.0));
        assert!(s.echo(&w, &o, &d, &across, &mut vec![]).is_none());
    }

    #[test]
    fn bad_options_name_the_field() {
        let bad = BeamModel {
            rings: 0,
            ..BeamModel::default()
        };
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("beam.rings"));
        let bad = BeamModel {
            divergence_rad: -1.0,
            ..BeamModel::default()
        };
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("beam.divergence_rad"));
    }
}
