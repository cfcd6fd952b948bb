//! `dust_filter`: drops (or labels noise) the lone near returns that dust, rain, insects and
//! spider threads give, beam by beam.
//!
//! A return is lone when it lies at least `jump_m` nearer than the beams on both sides of it
//! in its scan (same scan, same layer, beam index -1 and +1). A neighbouring beam without a
//! return (no echo: the sky, or dropped) counts as infinitely far, so a dust echo in front
//! of the sky is lone too. Beyond either end of the fan there is no beam, so a return at an
//! end is never lone (the fan's last beam: the highest index any scan returns). With
//! several echoes per beam, a beam's range is its nearest echo's.
//!
//! Why beam-wise and not by density: the dust near a scanner is dense, since every beam
//! passes there. A 5 % dust share in a calibration sweep puts 60,000 returns within 3 m of the
//! scanner; `sor` keeps most of them (their neighbours are near), and the returns of each scan
//! lie in that scan's plane, so RANSAC finds "planes" of dust there (thick slabs, which a
//! noise-adaptive band widens to its maximum) that cut the boards apart. No surface, however
//! steep or far, puts one beam in front of both of its neighbours: a steep or grazing
//! surface's ranges change monotonically across the beams, and an edge has a neighbour on the
//! same surface. What a `jump_m` (0.3 m) of the LMS1xx's 12-25 mm noise leaves alone: every
//! surface a beam hits with its neighbours; what it takes: a return that stands alone, such
//! as the edge face of a thin board hit by one beam (no plane fit needs it).
//!
//! Needs the `range_m`, `scan_index` and `beam_index` columns (the deskew output has them).

use bedscan_pipeline::data::{Need, PortType};
use bedscan_pipeline::{
    labels, BuildContext, Input, Output, PointCloud, Ports, RunContext, Stage, StageError,
};
use rayon::prelude::*;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;

/// What to do with lone returns.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum DustMode {
    /// Drop them from the cloud.
    #[default]
    Remove,
    /// Keep every point and set the label of lone returns to 7, noise.
    Label,
}

/// Options of the `dust_filter` stage.
#[derive(Clone, Debug, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct DustFilterConfig {
    /// A return at least this much nearer (metres) than the beams on both sides of it in its
    /// scan is lone. Far above the range noise (25 sigma of the LMS1xx's 12 mm).
    #[serde(default = "default_jump")]
    pub jump_m: f64,
    /// `remove` (drop lone returns) or `label` (keep them, label 7 = noise).
    #[serde(default)]
    pub mode: DustMode,
}

fn default_jump() -> f64 {
    0.3
}

/// What a neighbouring beam without a return counts as.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MissingNeighbour {
    /// Infinitely far: a return with no echo beside it is lone on that side.
    Far,
    /// Unknown: a return with no echo beside it is never lone.
    Unknown,
}

/// One flag per point: lone near return (see the module docs). `None` when the cloud lacks
/// the `range_m`, `scan_index` or `beam_index` column.
pub fn lone_near_returns(
    cloud: &PointCloud,
    jump_m: f64,
    missing: MissingNeighbour,
) -> Option<Vec<bool>> {
    let (range, scan, beam) = (
        cloud.range_m.as_ref()?,
        cloud.scan_index.as_ref()?,
        cloud.beam_index.as_ref()?,
    );
    let layer = |i: usize| cloud.layer.as_ref().map_or(0, |l| l[i]);
    // A beam is (scan, layer, beam index); its range is its nearest echo's.
    let key = |i: usize| (scan[i], layer(i), beam[i]);
    let mut order: Vec<u32> = (0..cloud.len() as u32).collect();
    order.par_sort_unstable_by_key(|&i| key(i as usize));
    let mut beams: Vec<((u32, u8, u16), f32)> = Vec::with_capacity(order.len());
    let mut beam_of = vec![0u32; cloud.len()];
    for &i in &order {
        let (k, r) = (key(i as usize), range[i as usize]);
        match beams.last_mut() {
            Some((last, nearest)) if *last == k => *nearest = nearest.min(r),
            _ => beams.push((k, r)),
        }
        beam_of[i as usize] = (beams.len() - 1) as u32;
    }
    let absent = match missing {
        MissingNeighbour::Far => f32::INFINITY,
        MissingNeighbour::Unknown => f32::NEG_INFINITY,
    };
    // Beyond either end of the fan there is no beam: that side tells nothing. The fan's last
    // beam is the highest index any scan has a return in.
    let last_beam = beams.iter().map(|((_, _, k), _)| *k).max().unwrap_or(0) as i64;
    let neighbour = |b: usize, side: isize| -> f32 {
        let (s, l, k) = beams[b].0;
        let want = k as i64 + side as i64;
        if want < 0 || want > last_beam {
            return f32::NEG_INFINITY;
        }
        let j = b as isize + side;
        match beams.get(j as usize).filter(|_| j >= 0) {
            Some(&((s2, l2, k2), r)) if s2 == s && l2 == l && k2 as i64 == want => r,
            _ => absent,
        }
    };
    let jump = jump_m as f32;
    Some(
        (0..cloud.len())
            .into_par_iter()
            .map(|i| {
                let b = beam_of[i] as usize;
                let r = range[i];
                [-1, 1].iter().all(|&side| neighbour(b, side) - r >= jump)
            })
            .collect(),
    )
}

/// The `dust_filter` stage.
pub struct DustFilter {
    config: DustFilterConfig,
}

impl Stage for DustFilter {
    type Config = DustFilterConfig;
    const TYPE: &'static str = "dust_filter";
    const SUMMARY: &'static str =
        "Drops (or labels noise) lone near returns: dust, rain, insects (a beam nearer than both neighbours)";

    fn new(config: DustFilterConfig, _ctx: &BuildContext) -> Result<Self, StageError> {
        if !(config.jump_m.is_finite() && config.jump_m > 0.0) {
            return Err(StageError::param(
                "jump_m",
                format!("must be a positive number of metres, not {}", config.jump_m),
            ));
        }
        Ok(DustFilter { config })
    }

    fn ports(&self) -> Ports {
        Ports::new(&[(PortType::Cloud, Need::One)], &[PortType::Cloud])
    }

    fn run(&self, input: &Input, _ctx: &RunContext) -> Result<Output, StageError> {
        let cloud = input.cloud()?;
        let lone = lone_near_returns(cloud, self.config.jump_m, MissingNeighbour::Far)
            .ok_or_else(|| {
                StageError::input(
                    "the cloud has no range_m, scan_index or beam_index column, which tell each beam's neighbours: feed the deskew (or decode_sick) output",
                )
            })?;
        let found = lone.iter().filter(|&&l| l).count();
        let out = match self.config.mode {
            DustMode::Remove => {
                let keep: Vec<bool> = lone.par_iter().map(|&l| !l).collect();
                cloud.filter(&keep)
            }
            DustMode::Label => {
                let old = cloud.labels_or_default();
                let label = lone
                    .par_iter()
                    .zip(old.par_iter())
                    .map(|(&l, &old)| if l { labels::NOISE } else { old })
                    .collect();
                cloud.with_labels(label)
            }
        };
        Ok(Output::cloud(out).with_summary(json!({
            "points_in": cloud.len(),
            "lone_returns": found,
            "share_percent": if cloud.is_empty() { 0.0 } else { 100.0 * found as f64 / cloud.len() as f64 },
            "mode": self.config.mode,
            "jump_m": self.config.jump_m,
        })))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bedscan_pipeline::Frame;

    /// Points along +x at the given ranges, one per (scan, beam); `None` is a beam without
    /// a return.
    fn scans(ranges: &[&[Option<f32>]]) -> PointCloud {
        let (mut x, mut r, mut s, mut b) = (vec![], vec![], vec![], vec![]);
        for (scan, beams) in ranges.iter().enumerate() {
            for (beam, range) in beams.iter().enumerate() {
                if let Some(range) = *range {
                    x.push(range);
                    r.push(range);
                    s.push(scan as u32);
                    b.push(beam as u16);
                }
            }
        }
        let n = x.len();
        let mut cloud = PointCloud::from_xyz(Frame::Rotation, x, vec![0.0; n], vec![0.0; n]);
        cloud.range_m = Some(r.into());
        cloud.scan_index = Some(s.into());
        cloud.beam_index = Some(b.into());
        cloud
    }

    fn lone(cloud: &PointCloud, missing: MissingNeighbour) -> Vec<bool> {
        lone_near_returns(cloud, 0.3, missing).unwrap()
    }

    #[test]
    fn a_return_in_front_of_both_neighbours_is_lone_and_a_surface_is_not() {
        // A wall at 8 m with dust at 1.5 m in beam 2; a steep ground whose range grows by
        // 0.5 m a beam; a step (an edge) from 8 m to 4 m.
        let c = scans(&[
            &[Some(8.0), Some(8.01), Some(1.5), Some(7.99), Some(8.0)],
            &[Some(5.0), Some(5.5), Some(6.0), Some(6.5), Some(7.0)],
            &[Some(8.0), Some(8.0), Some(4.0), Some(4.0), Some(4.0)],
        ]);
        let flags = lone(&c, MissingNeighbour::Far);
        let lone_ranges: Vec<f32> = (0..c.len()).filter(|&i| flags[i]).map(|i| c.x[i]).collect();
        assert_eq!(lone_ranges, vec![1.5]);
    }

    #[test]
    fn a_missing_neighbour_counts_as_far_or_unknown() {
        // Dust in front of the sky (beams 2 and 4 have no echo); beam 6 at the fan's end
        // has only one neighbour (beam 7 in another scan ends the fan).
        let c = scans(&[
            &[
                Some(6.0),
                Some(6.0),
                None,
                Some(2.0),
                None,
                Some(6.0),
                Some(2.5),
                None,
            ],
            &[None, None, None, None, None, None, None, Some(6.0)],
        ]);
        let far = lone(&c, MissingNeighbour::Far);
        assert_eq!(far, vec![false, false, true, false, true, false]);
        let unknown = lone(&c, MissingNeighbour::Unknown);
        assert_eq!(unknown, vec![false; 6]);
    }

    #[test]
    fn neighbours_are_found_whatever_the_cloud_order_and_echo_count() {
        // Beam 1 has two echoes (dust at 1 m, then the wall): the dust echo is lone, the wall
        // echo is not; the cloud is shuffled.
        let first = scans(&[&[Some(8.0), Some(1.0), Some(8.0)]]);
        let wall = scans(&[&[None, Some(8.0)]]);
        let c = PointCloud::concat(Frame::Rotation, &[&first, &wall]).select(&[3, 1, 0, 2]);
        let flags = lone(&c, MissingNeighbour::Far);
        let lone_ranges: Vec<f32> = (0..c.len()).filter(|&i| flags[i]).map(|i| c.x[i]).collect();
        assert_eq!(lone_ranges, vec![1.0]);
    }

    #[test]
    fn the_stage_removes_or_labels_and_refuses_what_it_cannot_use() {
        let c = scans(&[&[Some(8.0), Some(1.5), Some(8.0), Some(8.0)]]);
        let ctx = BuildContext::default();
        let build =
            |v: serde_json::Value| DustFilter::new(serde_json::from_value(v).unwrap(), &ctx);
        let run = |stage: &DustFilter, cloud: &PointCloud| {
            stage.run(
                &Input::single(Output::cloud(cloud.clone())),
                &RunContext::default(),
            )
        };
        let out = run(&build(json!({})).unwrap(), &c).unwrap();
        assert_eq!(out.cloud.as_ref().unwrap().len(), 3);
        assert_eq!(out.summary["lone_returns"], 1);
        let out = run(&build(json!({"mode": "label"})).unwrap(), &c).unwrap();
        let labels = out.cloud.as_ref().unwrap().label.clone().unwrap();
        assert_eq!(labels.iter().filter(|&&l| l == labels::NOISE).count(), 1);
        assert_eq!(out.cloud.as_ref().unwrap().len(), 4);
        let err = build(json!({"jump_m": 0.0})).err().unwrap().to_string();
        assert!(err.contains("jump_m"), "{err}");
        let bare = PointCloud::from_xyz(Frame::Rotation, vec![1.0], vec![0.0], vec![0.0]);
        let err = run(&build(json!({})).unwrap(), &bare)
            .unwrap_err()
            .to_string();
        assert!(err.contains("range_m") && err.contains("deskew"), "{err}");
    }
}
