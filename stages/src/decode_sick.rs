//! `decode_sick`: a SICK capture file -> a cloud in frame L, one point per kept echo, plus
//! the per-telegram [`ScanTable`] that `deskew` needs. docs/sick-data.md describes the
//! formats, devices and conventions; in short:
//!
//! - **Direction** (frames.md "Beam direction in L", "Multi-layer scanners"): beam i of a
//!   channel has SICK angle `theta = start + i * step`; a telegram of a multi-layer device
//!   has elevation `phi` from its layer-angle field (`phi = -value * unit`: MRS1000 1/100 deg,
//!   MRS6000 1/200 deg), and the point is `range * (sin phi, cos phi cos theta,
//!   cos phi sin theta)` (phi = 0 for one plane). Every point keeps its `layer`.
//! - **Echoes**: `DIST1..DIST5` are echoes 1..5 (`RSSIn` their remission). The option `echo`
//!   picks per beam the first, last or strongest valid echo, or keeps all of them; the
//!   `echo` column says which.
//! - **Invalid ranges**: a raw 0 is "no echo"; a range below `min_range_m` is an error code
//!   or a reflection inside the housing (a TiM sends 2 mm for a blinded beam): both are
//!   dropped and counted by reason.
//! - **Beam time**: `t_i = t_scan + i * dt`. One plane: `dt = (step / 360 deg) / f_scan`,
//!   f_scan from the measured median scan period (the LMS111 recording turns at 49.72 Hz
//!   while its telegrams say 50), else the telegram's scan frequency. Several layers: the
//!   telegrams interleave layers, so their spacing says nothing about a layer's sweep;
//!   `dt = 1 / measurement frequency` from each telegram's own field. `time_offset` is
//!   added by `deskew`, not here.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::PathBuf;
use std::sync::Arc;

use bedscan_pipeline::cloud::new_column;
use bedscan_pipeline::{
    BuildContext, Frame, Input, Output, PointCloud, PortType, Ports, RunContext, ScanInfo,
    ScanTable, Stage, StageError,
};
use bedscan_sick::device::{identify, DeviceAnswers, Identification};
use bedscan_sick::{
    Capture, CaptureError, Channel, ChannelKind, DecodeOptions, Family, OnError, ScanRecord,
};
use rayon::prelude::*;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;

mod streaming;

/// What to do with a bad telegram.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum OnErrorOption {
    /// Stop at the first bad telegram, naming its index and byte offset.
    #[default]
    Fail,
    /// Drop bad telegrams, count them in the summary, and fail only past
    /// `max_drop_fraction`.
    Skip,
}

/// Which echo of a beam makes a point.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum EchoOption {
    /// The first valid echo (lowest `DISTn` with a range), the nearest surface.
    #[default]
    First,
    /// The last valid echo (highest `DISTn` with a range): through rain, dust or glass.
    Last,
    /// The valid echo with the highest remission (needs `RSSIn` for every echo).
    Strongest,
    /// Every valid echo, each a point with its `echo` number.
    All,
}

#[derive(Clone, Debug, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct DecodeSickConfig {
    /// Capture file, detected from its bytes: the raw byte stream of the scanner's TCP port
    /// (CoLa-A or CoLa-B, also a CoLa-A text log with line breaks between frames), a
    /// sick_scan_xd `.pcapng.json`, or a pcap / pcapng capture of the scanner's TCP
    /// connection (docs/sick-data.md).
    pub file: String,
    /// `fail` (default): stop at the first bad telegram. `skip`: drop bad telegrams and
    /// garbage, count them, go on.
    #[serde(default)]
    pub on_error: OnErrorOption,
    /// With `on_error: skip`, the largest share (0..1) of bad telegrams tolerated before the
    /// stage fails. Default 0.01.
    #[serde(default = "default_max_drop_fraction")]
    pub max_drop_fraction: f64,
    /// Which echo of a beam makes a point: `first` (default), `last`, `strongest` (highest
    /// remission) or `all` (one point per valid echo).
    #[serde(default)]
    pub echo: EchoOption,
    /// Give points the remission of their echo (`RSSIn` for `DISTn`), where the telegram
    /// sends it with the same beams. Default true.
    #[serde(default = "default_true")]
    pub intensity: bool,
    /// The device family that recorded the capture (`lms1xx`, `lms5xx`, `lms1000`,
    /// `lms4000`, `tim`, `mrs1000`, `mrs6000`), for a capture without the start-up's
    /// `DeviceIdent` answer. Not given: from the capture (DeviceIdent, or the MRS1000's
    /// layer values). It decides the layer-angle unit and the default `min_range_m`; an
    /// option that contradicts the capture's DeviceIdent is an error.
    #[serde(default)]
    pub device: Option<Family>,
    /// Ranges below this are dropped as error codes, metres (0 keeps every non-zero range).
    /// Not given: the device's default, 0.05 m for every family (docs/sick-data.md "Error
    /// codes and the minimum range").
    #[serde(default)]
    pub min_range_m: Option<f64>,
}

fn default_max_drop_fraction() -> f64 {
    0.01
}
fn default_true() -> bool {
    true
}

pub struct DecodeSick {
    config: DecodeSickConfig,
}

/// The scan period between two consecutive scans, per scan-counter step (so dropped scans
/// do not count as long periods), in seconds; `None` when the counter or the stamp does not
/// advance.
pub fn period_between(a: &ScanRecord, b: &ScanRecord) -> Option<f64> {
    let steps = b.scan_counter - a.scan_counter;
    let dt = b.time_us - a.time_us;
    (steps >= 1 && dt > 0).then(|| dt as f64 * 1e-6 / steps as f64)
}

/// Median of the periods between consecutive scans ([`period_between`]), in seconds (of an
/// even count, the upper of the middle two).
/// Median of the periods between consecutive scans ([`period_between`]), in seconds (of an
/// even count, the upper of the middle two).
pub fn median_scan_period_s(scans: &[ScanRecord]) -> Option<f64> {
    let mut periods: Vec<f64> = scans
        .windows(2)
        .filter_map(|w| period_between(&w[0], &w[1]))
        .collect();
    median(&mut periods)
}

fn median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
    Some(*m)
}

/// Unit beam directions (cos theta, sin theta) for one channel geometry.
type Directions = Arc<Vec<(f64, f64)>>;

fn directions(c: &Channel) -> Directions {
    Arc::new(
        (0..c.data.len())
            .map(|i| {
                let (s, co) = c.angle_deg(i).to_radians().sin_cos();
                (co, s)
            })
            .collect(),
    )
}

/// One echo of a telegram: its range channel and the remission channel paired with it.
struct Echo<'a> {
    number: u8,
    dist: &'a Channel,
    rssi: Option<&'a Channel>,
}

/// Echoes that describe the same beams (same start, step and count), lowest echo first.
struct Group<'a> {
    echoes: Vec<Echo<'a>>,
    dirs: Directions,
}

/// Per-telegram plan: where its points go and what they need.
struct ScanPlan<'a> {
    /// `first` / `last` / `strongest`: only the group of the lowest echo.
    groups: Vec<Group<'a>>,
    layer: u8,
    /// sin and cos of the elevation.
    sin_phi: f64,
    cos_phi: f64,
    time_s: f64,
    dt_s: f64,
    counts: Counts,
}

/// What one telegram's beams gave.
#[derive(Clone, Copy, Debug, Default)]
struct Counts {
    beams: u64,
    points: u64,
    /// Beams without any echo (every `DISTn` raw 0).
    no_echo: u64,
    /// Beams whose echoes are all below the minimum range.
    below_min_range: u64,
    /// Echo values below the minimum range, also in beams that kept another echo.
    values_below_min_range: u64,
}

impl std::ops::AddAssign for Counts {
    fn add_assign(&mut self, o: Counts) {
        self.beams += o.beams;
        self.points += o.points;
        self.no_echo += o.no_echo;
        self.below_min_range += o.below_min_range;
        self.values_below_min_range += o.values_below_min_range;
    }
}

/// Walks the beams of a plan: calls `emit(group, echo, beam, range)` for every point in
/// beam order, and counts what was dropped.
fn walk(
    plan: &ScanPlan,
    mode: EchoOption,
    min_range: f64,
    mut emit: impl FnMut(usize, usize, usize, f64),
) -> Counts {
    let mut c = Counts::default();
    for (g, group) in plan.groups.iter().enumerate() {
        let n = group.echoes[0].dist.data.len();
        c.beams += n as u64;
        for i in 0..n {
            let (mut any_raw, mut first, mut last, mut strongest) = (false, None, None, None);
            let mut best_rssi = 0u16;
            for (e, echo) in group.echoes.iter().enumerate() {
                if echo.dist.data[i] == 0 {
                    continue;
                }
                any_raw = true;
                let r = echo.dist.range_m(i);
                if r < min_range {
                    c.values_below_min_range += 1;
                    continue;
                }
                if mode == EchoOption::All {
                    emit(g, e, i, r);
                    c.points += 1;
                    first = first.or(Some((e, r)));
                    continue;
                }
                first = first.or(Some((e, r)));
                last = Some((e, r));
                let rssi = echo.rssi.map_or(0, |c| c.data[i]);
                if strongest.is_none() || rssi > best_rssi {
                    (strongest, best_rssi) = (Some((e, r)), rssi);
                }
            }
            let pick = match mode {
                EchoOption::First => first,
                EchoOption::Last => last,
                EchoOption::Strongest => strongest,
                EchoOption::All => None,
            };
            if let Some((e, r)) = pick {
                emit(g, e, i, r);
                c.points += 1;
            } else if first.is_none() {
                if any_raw {
                    c.below_min_range += 1;
                } else {
                    c.no_echo += 1;
                }
            }
        }
    }
    c
}

/// Splits `v` into consecutive pieces of the given lengths.
fn split_mut<T>(mut v: &mut [T], lens: impl Iterator<Item = usize>) -> Vec<&mut [T]> {
    let mut out = Vec::new();
    for n in lens {
        let (head, tail) = v.split_at_mut(n);
        out.push(head);
        v = tail;
    }
    out
}

/// What the whole capture decides for each of its scans ([`DecodeSick::context`]).
#[derive(Clone, Debug, PartialEq)]
pub struct ScanContext {
    channels: BTreeMap<String, ChannelSeen>,
    /// The distinct layer-angle values, highest first.
    distinct: Vec<i16>,
    id: Identification,
    multi_layer: bool,
    min_range: f64,
    min_range_source: String,
    /// The most echoes (`DISTn` channels) a telegram sends.
    max_echoes: usize,
}

impl ScanContext {
    /// Whether scans built with `self` and with `o` are the same rows (the channels' counts
    /// only go into the summary).
    fn builds_like(&self, o: &ScanContext) -> bool {
        self.distinct == o.distinct
            && self.id == o.id
            && self.multi_layer == o.multi_layer
            && self.min_range.to_bits() == o.min_range.to_bits()
            && self.max_echoes == o.max_echoes
            && self.channels.keys().eq(o.channels.keys())
            && self
                .channels
                .values()
                .map(|c| c.bits)
                .eq(o.channels.values().map(|c| c.bits))
    }
}

/// Counts over the scans built; the counts of consecutive runs of scans add up to those of
/// all of them (a streaming decode builds the scans a few at a time).
#[derive(Clone, Debug, Default)]
pub struct BuildCounts {
    total: Counts,
    /// Per layer: its raw layer-angle value, elevation and telegrams.
    layers: BTreeMap<u8, (i16, f64, u64)>,
    without_range: u64,
    intensity_unpaired: u64,
    echo_channels_unpaired: u64,
}

impl std::ops::AddAssign<&BuildCounts> for BuildCounts {
    fn add_assign(&mut self, o: &BuildCounts) {
        self.total += o.total;
        for (&l, &(raw, elevation, telegrams)) in &o.layers {
            self.layers.entry(l).or_insert((raw, elevation, 0)).2 += telegrams;
        }
        self.without_range += o.without_range;
        self.intensity_unpaired += o.intensity_unpaired;
        self.echo_channels_unpaired += o.echo_channels_unpaired;
    }
}

/// Scans turned into rows: the points of every scan in order, their scan-table entries and
/// counts.
pub struct BuiltScans {
    pub cloud: PointCloud,
    pub table: Vec<ScanInfo>,
    pub counts: BuildCounts,
}

/// A channel as the summary lists it: name, width, telegrams carrying it.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
struct ChannelSeen {
    bits: u8,
    telegrams: u64,
}

/// The channels a capture sends, as the errors that need another channel list them.
fn channels_sent(channels: &BTreeMap<String, ChannelSeen>) -> String {
    if channels.is_empty() {
        "none".into()
    } else {
        channels
            .iter()
            .map(|(n, s)| format!("{n} ({}-bit)", s.bits))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// Where a scan's telegram sits in the capture, as errors name it.
fn at(rec: &ScanRecord) -> String {
    format!(
        "telegram {} at byte offset {}",
        rec.telegram_index, rec.byte_offset
    )
}

impl DecodeSick {
    fn options(&self) -> DecodeOptions {
        DecodeOptions {
            on_error: match self.config.on_error {
                OnErrorOption::Fail => OnError::Fail,
                OnErrorOption::Skip => OnError::Skip,
            },
            max_drop_fraction: self.config.max_drop_fraction,
        }
    }

    fn fail(&self, message: impl std::fmt::Display) -> StageError {
        StageError::file(&self.config.file, message)
    }

    /// The cloud in L, the scan table and the summary of a decoded capture; an error for a
    /// capture whose points could not all be put in their place (unknown layer unit, an
    /// angle-correction channel, an undocumented scale offset...).
    pub fn build(
        &self,
        cap: &Capture,
    ) -> Result<(PointCloud, ScanTable, serde_json::Value), StageError> {
        let ctx = self.context(&cap.scans, &cap.device)?;
        let period = median_scan_period_s(&cap.scans);
        let built = self.build_scans(&cap.scans, 0, period, &ctx)?;
        let table = ScanTable {
            scans: built.table,
            median_period_s: period,
        };
        let summary = self.summary(cap, &ctx, &built.counts, &table, period);
        Ok((built.cloud, table, summary))
    }

    /// What the whole capture decides for every scan: the channels sent, the device and how
    /// its layer field reads, the minimum range, the columns. A streaming decode takes it
    /// from the scans so far and rebuilds at the end what it built with another one.
    pub fn context(
        &self,
        scans: &[ScanRecord],
        device: &DeviceAnswers,
    ) -> Result<ScanContext, StageError> {
        let config = &self.config;
        // The channels every telegram sends (for the summary and for the errors that list
        // them), and the layer-angle values.
        let mut channels: BTreeMap<String, ChannelSeen> = BTreeMap::new();
        let mut layer_values = BTreeSet::new();
        let mut max_echoes = 0usize;
        for rec in scans {
            let echoes: BTreeSet<u8> = rec
                .scan
                .channels()
                .filter_map(|(c, _)| match c.kind() {
                    ChannelKind::Dist(n) => Some(n),
                    _ => None,
                })
                .collect();
            max_echoes = max_echoes.max(echoes.len());
            for (c, bits) in rec.scan.channels() {
                let seen = channels.entry(c.name.clone()).or_default();
                seen.bits = bits;
                seen.telegrams += 1;
                if c.kind() == ChannelKind::Angles {
                    return Err(self.fail(format!(
                        "{}: the telegram carries the per-beam angle channel `{}` (an azimuth correction table or per-beam elevations), which bedscan does not apply, so its points would be off; switch it off in the scanner's LMDscandatacfg",
                        at(rec),
                        c.name
                    )));
                }
                if let ChannelKind::Dist(_) = c.kind() {
                    if !(c.scale_factor.is_finite() && c.scale_factor > 0.0) {
                        return Err(self.fail(format!(
                            "{}: channel {} has scale factor {}; a range scale must be a positive number",
                            at(rec),
                            c.name,
                            c.scale_factor
                        )));
                    }
                    if c.scale_offset != 0.0 {
                        return Err(self.fail(format!(
                            "{}: channel {} has scale offset {}, whose unit (mm before the scale factor, or m after it) SICK does not document; such telegrams are not decoded",
                            at(rec),
                            c.name,
                            c.scale_offset
                        )));
                    }
                }
            }
            layer_values.insert(rec.scan.layer_angle_raw());
        }
        if !channels.keys().any(|n| n.starts_with("DIST")) {
            return Err(self.fail(format!(
                "the telegrams carry no range channel (DIST1..DIST5); channels sent: {}",
                channels_sent(&channels)
            )));
        }
        let distinct: Vec<i16> = layer_values.iter().rev().copied().collect();
        let id: Identification = identify(device, &distinct, config.device).map_err(|e| {
            if config.device.is_some() {
                StageError::param("device", e)
            } else {
                self.fail(e)
            }
        })?;
        let multi_layer = distinct.len() > 1
            || id
                .family
                .and_then(Family::layer_unit_deg)
                .is_some_and(|u| u != 0.0);
        let min_range = config
            .min_range_m
            .unwrap_or_else(|| id.family.map_or(0.05, Family::default_min_range_m));
        let min_range_source = match (config.min_range_m, id.family) {
            (Some(_), _) => "option min_range_m".to_string(),
            (None, Some(f)) => format!("the {} default", f.name()),
            (None, None) => "the default for an unidentified device".to_string(),
        };
        Ok(ScanContext {
            channels,
            distinct,
            id,
            multi_layer,
            min_range,
            min_range_source,
            max_echoes,
        })
    }

    /// The rows and scan-table entries of `scans`, the first of which is scan `first` of the
    /// capture, with the scan period `period` (the capture's median) and the capture's
    /// context. Each scan's rows depend only on the scan, the period and the context, so
    /// building a capture's scans in runs and joining them ([`PointCloud::concat`]) gives
    /// the cloud of building them at once.
    pub fn build_scans(
        &self,
        scans: &[ScanRecord],
        first: u32,
        period: Option<f64>,
        ctx: &ScanContext,
    ) -> Result<BuiltScans, StageError> {
        let config = &self.config;
        let ScanContext {
            channels,
            distinct,
            id,
            multi_layer,
            min_range,
            max_echoes,
            ..
        } = ctx;
        let (multi_layer, min_range, max_echoes) = (*multi_layer, *min_range, *max_echoes);
        let mut geometry: HashMap<(i32, u16, usize), Directions> = HashMap::new();
        let mut dirs_of = |c: &Channel| {
            geometry
                .entry((c.start_angle, c.angle_step, c.data.len()))
                .or_insert_with(|| directions(c))
                .clone()
        };
        let mut without_range = 0u64;
        let mut intensity_unpaired = 0u64;
        let mut echo_channels_unpaired = 0u64;
        let mut table = Vec::with_capacity(scans.len());
        let mut plans: Vec<Option<ScanPlan>> = Vec::with_capacity(scans.len());
        let mut layers: BTreeMap<u8, (i16, f64, u64)> = BTreeMap::new();
        for rec in scans {
            let scan = &rec.scan;
            let raw = scan.layer_angle_raw();
            let (layer, elevation_deg) = id
                .layer(raw, distinct)
                .map_err(|e| self.fail(format!("{}: {e}", at(rec))))?;
            layers.entry(layer).or_insert((raw, elevation_deg, 0)).2 += 1;
            let mut echoes: Vec<Echo> = scan
                .channels()
                .filter_map(|(c, _)| match c.kind() {
                    ChannelKind::Dist(n) => Some(Echo {
                        number: n,
                        dist: c,
                        rssi: None,
                    }),
                    _ => None,
                })
                .collect();
            echoes.sort_by_key(|e| e.number);
            echoes.dedup_by_key(|e| e.number);
            for e in &mut echoes {
                let rssi = scan
                    .channels()
                    .find(|(c, _)| c.kind() == ChannelKind::Rssi(e.number))
                    .map(|(c, _)| c);
                match rssi {
                    Some(r) if r.same_geometry(e.dist) => e.rssi = Some(r),
                    _ if config.echo == EchoOption::Strongest => {
                        return Err(StageError::param(
                            "echo",
                            format!(
                                "`strongest` needs the remission of every echo over the same beams, but {} sends {} without a matching RSSI{}; channels sent: {}",
                                at(rec),
                                e.dist.name,
                                e.number,
                                channels_sent(channels)
                            ),
                        ))
                    }
                    Some(_) => intensity_unpaired += 1,
                    None => {}
                }
            }
            let step_deg = echoes
                .first()
                .map_or(0.0, |e| e.dist.angle_step as f64 * 1e-4);
            let dt_s = if multi_layer {
                // Each telegram is one layer's sweep: its own measurement frequency.
                let f = scan.measurement_frequency_hz();
                if f > 0.0 {
                    1.0 / f
                } else {
                    0.0
                }
            } else {
                let f_scan = match period {
                    Some(p) if p > 0.0 => 1.0 / p,
                    _ => scan.scan_frequency_hz(),
                };
                if f_scan > 0.0 {
                    step_deg / 360.0 / f_scan
                } else {
                    0.0
                }
            };
            let time_s = rec.time_us as f64 * 1e-6;
            table.push(ScanInfo {
                telegram_index: rec.telegram_index,
                byte_offset: rec.byte_offset,
                time_s,
                beam_dt_s: dt_s,
                encoder_ticks: rec.encoder_ticks,
                layer,
                elevation_deg,
            });
            if echoes.is_empty() {
                without_range += 1;
                plans.push(None);
                continue;
            }
            let mut groups: Vec<Group> = vec![];
            for e in echoes {
                match groups
                    .iter_mut()
                    .find(|g| g.echoes[0].dist.same_geometry(e.dist))
                {
                    Some(g) => g.echoes.push(e),
                    None => groups.push(Group {
                        dirs: dirs_of(e.dist),
                        echoes: vec![e],
                    }),
                }
            }
            if config.echo != EchoOption::All && groups.len() > 1 {
                echo_channels_unpaired += groups[1..]
                    .iter()
                    .map(|g| g.echoes.len() as u64)
                    .sum::<u64>();
                groups.truncate(1);
            }
            let (sin_phi, cos_phi) = elevation_deg.to_radians().sin_cos();
            plans.push(Some(ScanPlan {
                groups,
                layer,
                sin_phi,
                cos_phi,
                time_s,
                dt_s,
                counts: Counts::default(),
            }));
        }
        let mode = config.echo;
        plans.par_iter_mut().flatten().for_each(|p| {
            p.counts = walk(p, mode, min_range, |_, _, _, _| {});
        });
        let mut total = Counts::default();
        for p in plans.iter().flatten() {
            total += p.counts;
        }
        let n = total.points as usize;
        let any_intensity = config.intensity
            && plans.iter().flatten().any(|p| {
                p.groups
                    .iter()
                    .any(|g| g.echoes.iter().any(|e| e.rssi.is_some()))
            });
        let with_echo = mode == EchoOption::All || max_echoes > 1;
        let lens = || {
            plans
                .iter()
                .map(|p| p.as_ref().map_or(0, |p| p.counts.points as usize))
        };
        let column_lens = |on: bool| lens().map(move |k| if on { k } else { 0 });
        let mut x = new_column(n, 0f32);
        let mut y = new_column(n, 0f32);
        let mut z = new_column(n, 0f32);
        let mut range = new_column(n, 0f32);
        let mut angle = new_column(n, 0f32);
        let mut time = new_column(n, 0f64);
        let mut scan_index = new_column(n, 0u32);
        let mut beam_index = new_column(n, 0u16);
        let mut intensity = new_column(if any_intensity { n } else { 0 }, 0u16);
        let mut layer = new_column(if multi_layer { n } else { 0 }, 0u8);
        let mut echo = new_column(if with_echo { n } else { 0 }, 0u8);
        let unique = "a new column is unique";
        (
            plans.par_iter().enumerate(),
            (
                split_mut(Arc::get_mut(&mut x).expect(unique), lens()),
                split_mut(Arc::get_mut(&mut y).expect(unique), lens()),
                split_mut(Arc::get_mut(&mut z).expect(unique), lens()),
                split_mut(Arc::get_mut(&mut range).expect(unique), lens()),
            ),
            (
                split_mut(Arc::get_mut(&mut angle).expect(unique), lens()),
                split_mut(Arc::get_mut(&mut time).expect(unique), lens()),
                split_mut(Arc::get_mut(&mut scan_index).expect(unique), lens()),
                split_mut(Arc::get_mut(&mut beam_index).expect(unique), lens()),
            ),
            (
                split_mut(
                    Arc::get_mut(&mut intensity).expect(unique),
                    column_lens(any_intensity),
                ),
                split_mut(
                    Arc::get_mut(&mut layer).expect(unique),
                    column_lens(multi_layer),
                ),
                split_mut(
                    Arc::get_mut(&mut echo).expect(unique),
                    column_lens(with_echo),
                ),
            ),
        )
            .into_par_iter()
            .for_each(
                |((k, plan), (x, y, z, range), (angle, time, si, bi), (inten, lay, ech))| {
                    let Some(p) = plan else { return };
                    let mut j = 0;
                    walk(p, mode, min_range, |g, e, i, r| {
                        let group = &p.groups[g];
                        let echo_k = &group.echoes[e];
                        let (c, s) = group.dirs[i];
                        let horizontal = r * p.cos_phi;
                        x[j] = (r * p.sin_phi) as f32;
                        y[j] = (horizontal * c) as f32;
                        z[j] = (horizontal * s) as f32;
                        range[j] = r as f32;
                        angle[j] = echo_k.dist.angle_deg(i) as f32;
                        time[j] = p.time_s + i as f64 * p.dt_s;
                        si[j] = first + k as u32;
                        bi[j] = i as u16;
                        if let (Some(v), Some(rssi)) = (inten.get_mut(j), echo_k.rssi) {
                            *v = rssi.data[i];
                        }
                        if let Some(v) = lay.get_mut(j) {
                            *v = p.layer;
                        }
                        if let Some(v) = ech.get_mut(j) {
                            *v = echo_k.number;
                        }
                        j += 1;
                    });
                },
            );
        let mut cloud = PointCloud::from_xyz(Frame::Lidar, vec![], vec![], vec![]);
        (cloud.x, cloud.y, cloud.z) = (x, y, z);
        cloud.range_m = Some(range);
        cloud.beam_angle_deg = Some(angle);
        cloud.time_s = Some(time);
        cloud.scan_index = Some(scan_index);
        cloud.beam_index = Some(beam_index);
        cloud.intensity = any_intensity.then_some(intensity);
        cloud.layer = multi_layer.then_some(layer);
        cloud.echo = with_echo.then_some(echo);

        Ok(BuiltScans {
            cloud,
            table,
            counts: BuildCounts {
                total,
                layers,
                without_range,
                intensity_unpaired,
                echo_channels_unpaired,
            },
        })
    }

    /// The stage's summary of a decoded capture, from its context, the counts of its scans
    /// built and its scan table.
    pub fn summary(
        &self,
        cap: &Capture,
        ctx: &ScanContext,
        counts: &BuildCounts,
        table: &ScanTable,
        period: Option<f64>,
    ) -> serde_json::Value {
        let layer_summary: Vec<serde_json::Value> = counts
            .layers
            .iter()
            .map(|(&l, &(raw, elevation_deg, telegrams))| {
                // The time between one telegram of the layer and its next.
                let stamps: Vec<i64> = cap
                    .scans
                    .iter()
                    .zip(&table.scans)
                    .filter(|(_, s)| s.layer == l)
                    .map(|(r, _)| r.time_us)
                    .collect();
                let mut steps: Vec<f64> = stamps
                    .windows(2)
                    .map(|w| (w[1] - w[0]) as f64 * 1e-6)
                    .collect();
                let period = median(&mut steps);
                json!({
                    "layer": l,
                    "layer_angle_raw": raw,
                    "elevation_deg": elevation_deg,
                    "telegrams": telegrams,
                    "median_period_s": period,
                })
            })
            .collect();
        self.summary_of(SummaryParts {
            cap,
            id: &ctx.id,
            channels: &ctx.channels,
            layers: layer_summary,
            total: counts.total,
            min_range: ctx.min_range,
            min_range_source: ctx.min_range_source.clone(),
            period,
            multi_layer: ctx.multi_layer,
            max_echoes: ctx.max_echoes,
            without_range: counts.without_range,
            intensity_unpaired: counts.intensity_unpaired,
            echo_channels_unpaired: counts.echo_channels_unpaired,
            table,
        })
    }

    fn summary_of(&self, p: SummaryParts) -> serde_json::Value {
        let (cap, s) = (p.cap, &p.cap.stats);
        let distinct = |f: &dyn Fn(&ScanRecord) -> Option<f64>| -> Vec<f64> {
            let mut v: Vec<f64> = cap.scans.iter().filter_map(f).collect();
            v.sort_by(f64::total_cmp);
            v.dedup();
            v
        };
        fn first_dist(r: &ScanRecord) -> Option<&Channel> {
            r.scan
                .channels()
                .map(|(c, _)| c)
                .filter(|c| matches!(c.kind(), ChannelKind::Dist(_)))
                .min_by_key(|c| c.name.clone())
        }
        let beams = distinct(&|r| first_dist(r).map(|c| c.data.len() as f64));
        // Divided, not multiplied by 1e-4: the nearest double to the wire's decimal
        // (0.3333, not 0.33330000000000004), as the summary and its headline show it.
        let starts = distinct(&|r| first_dist(r).map(|c| c.start_angle as f64 / 1e4));
        let steps = distinct(&|r| first_dist(r).map(|c| c.angle_step as f64 / 1e4));
        let scan_hz = distinct(&|r| Some(r.scan.scan_frequency_hz()));
        let shot_hz = distinct(&|r| Some(r.scan.measurement_frequency_hz()));
        let dt_us = {
            let mut v: Vec<f64> = p.table.scans.iter().map(|s| s.beam_dt_s * 1e6).collect();
            median(&mut v)
        };
        let encoders = cap
            .scans
            .iter()
            .map(|r| r.scan.encoders.len())
            .max()
            .unwrap_or(0);
        let first = &cap.scans[0].scan;
        let versions = distinct(&|r| Some(r.scan.version as f64));
        let serials = distinct(&|r| Some(r.scan.serial_number as f64));
        let names = cap.scans.iter().find_map(|r| r.scan.name.clone());
        let device = json!({
            "family": p.id.family.map(Family::name),
            "identified_by": p.id.identified_by,
            "device_ident": cap.device.device_ident,
            "device_ident_version": cap.device.device_ident_version,
            "device_type": cap.device.device_type,
            "firmware": cap.device.firmware,
            "serial_number": first.serial_number,
            "serial_number_answer": cap.device.serial_number,
            "location_name": cap.device.location_name,
            "device_name": names,
            "device_number": first.device_number,
            "telegram_version": versions,
            "serial_numbers": serials,
        });
        let channels: serde_json::Value = p
            .channels
            .iter()
            .map(|(n, c)| {
                (
                    n.clone(),
                    json!({ "bits": c.bits, "telegrams": c.telegrams }),
                )
            })
            .collect::<serde_json::Map<_, _>>()
            .into();
        let t = &p.total;
        let headline = format!(
            "{} ({}), {} in a {}{}; {} scans x {} beams from {} deg by {} deg, {} Hz; {}; {}; {} echo(es) ({}); {}; {} points, dropped: {} no echo, {} below {} m",
            p.id.family.map_or("unidentified device", Family::name),
            [
                cap.device.firmware.as_ref().map(|f| format!("firmware {}", f.trim())),
                Some(format!("serial {}", first.serial_number)),
            ]
            .into_iter()
            .flatten()
            .collect::<Vec<_>>()
            .join(", "),
            match cap.dialect() {
                Some(bedscan_sick::Dialect::ColaA) => "CoLa-A",
                Some(bedscan_sick::Dialect::ColaB) => "CoLa-B",
                None => "CoLa-A and CoLa-B",
            },
            cap.container.name(),
            if cap.text_log { " (text log)" } else { "" },
            s.scans,
            list(&beams),
            list(&starts),
            list(&steps),
            list(&scan_hz),
            if p.multi_layer {
                format!("{} layers", p.layers.len())
            } else {
                "one plane".into()
            },
            p.channels
                .iter()
                .map(|(n, c)| format!("{n} {}-bit", c.bits))
                .collect::<Vec<_>>()
                .join(", "),
            p.max_echoes,
            format!("{:?}", self.config.echo).to_lowercase(),
            if encoders > 0 { "encoder" } else { "no encoder" },
            t.points,
            t.no_echo,
            t.below_min_range,
            p.min_range
        );
        let mut summary = json!({
            "file": self.config.file,
            "headline": headline,
            "container": cap.container,
            "text_log": cap.text_log,
            "dialect": cap.dialect(),
            "device": device,
            "channels": channels,
            "echoes": p.max_echoes,
            "echo_selection": self.config.echo,
            "beams_per_scan": beams,
            "start_angle_deg": starts,
            "angle_step_deg": steps,
            "scan_frequency_hz": scan_hz,
            "measurement_frequency_hz": shot_hz,
            "multi_layer": p.multi_layer,
            "layers": p.layers,
            "beam_dt_us": dt_us,
            "encoder": encoders > 0,
            "encoders": encoders,
        });
        let counts = json!({
            "telegrams_by_name": s.telegrams_by_name,
            "scan_telegrams": s.scan_telegrams,
            "scans": s.scans,
            "duplicates": s.duplicates,
            "dropped": s.dropped,
            "bytes_dropped": s.bytes_dropped,
            "separator_bytes": s.separator_bytes,
            "scan_counter_gaps": s.scan_counter_gaps,
            "scans_missing": s.scans_missing,
            "telegram_counter_gaps": s.telegram_counter_gaps,
            "counter_backsteps": s.counter_backsteps,
            "time_wraps": s.time_wraps,
            "beams": t.beams,
            "points": t.points,
            "min_range_m": p.min_range,
            "min_range_source": p.min_range_source,
            "drops": {
                "no_echo": t.no_echo,
                "below_min_range": t.below_min_range,
            },
            "zero_ranges": t.no_echo,
            "echo_values_below_min_range": t.values_below_min_range,
            "scans_without_range": p.without_range,
            "intensity_unpaired_channels": p.intensity_unpaired,
            "echo_channels_unpaired": p.echo_channels_unpaired,
            "median_scan_period_s": p.period,
            "connections": cap.connections,
            "ignored": cap.ignored,
            "errors": cap.errors.iter().take(20).map(|e| e.to_string()).collect::<Vec<_>>(),
        });
        if let (Some(all), serde_json::Value::Object(more)) = (summary.as_object_mut(), counts) {
            all.extend(more);
        }
        summary
    }
}

/// A list of distinct values in words: `541`, or `541, 1081`.
fn list(v: &[f64]) -> String {
    v.iter()
        .map(|x| format!("{x}"))
        .collect::<Vec<_>>()
        .join("/")
}

struct SummaryParts<'a> {
    cap: &'a Capture,
    id: &'a Identification,
    channels: &'a BTreeMap<String, ChannelSeen>,
    layers: Vec<serde_json::Value>,
    total: Counts,
    min_range: f64,
    min_range_source: String,
    period: Option<f64>,
    multi_layer: bool,
    max_echoes: usize,
    without_range: u64,
    intensity_unpaired: u64,
    echo_channels_unpaired: u64,
    table: &'a ScanTable,
}

impl Stage for DecodeSick {
    type Config = DecodeSickConfig;
    const TYPE: &'static str = "decode_sick";
    const SUMMARY: &'static str =
        "SICK capture (CoLa-A/CoLa-B stream or text log, .pcapng.json, pcap, pcapng) -> cloud in L with per-beam range, angle, time, layer, echo";

    fn new(config: DecodeSickConfig, _ctx: &BuildContext) -> Result<Self, StageError> {
        if config.file.is_empty() {
            return Err(StageError::param("file", "no capture file given"));
        }
        if !(0.0..=1.0).contains(&config.max_drop_fraction) {
            return Err(StageError::param(
                "max_drop_fraction",
                format!("{} is not in 0..1", config.max_drop_fraction),
            ));
        }
        if let Some(m) = config.min_range_m {
            if !(m.is_finite() && (0.0..=10.0).contains(&m)) {
                return Err(StageError::param(
                    "min_range_m",
                    format!("{m} is not a range in 0..10 m"),
                ));
            }
        }
        Ok(DecodeSick { config })
    }

    fn ports(&self) -> Ports {
        Ports::source(&[PortType::Cloud])
    }

    fn run(&self, _input: &Input, _ctx: &RunContext) -> Result<Output, StageError> {
        // A FIFO would block and /dev/zero never end: only whole regular files.
        bedscan_pipeline::input::check_regular(&self.path(), "capture")?;
        let cap = bedscan_sick::read_capture_with(&self.path(), &self.options())
            .map_err(|e| self.capture_error(e))?;
        self.check_scans(&cap)?;
        let (cloud, table, summary) = self.build(&cap)?;
        self.output(&cap, cloud, table, summary)
    }

    /// The capture's bytes as they arrive, each telegram decoded once it is complete
    /// (`streaming.rs`); `file` is not read.
    fn streaming(
        self: Arc<Self>,
        _ctx: &RunContext,
    ) -> Option<Box<dyn bedscan_pipeline::stream::StreamingStage>> {
        Some(Box::new(streaming::DecodeStream::new(self)))
    }
}

impl DecodeSick {
    /// The file named by the `file` option.
    fn path(&self) -> PathBuf {
        PathBuf::from(&self.config.file)
    }

    /// A capture that cannot be decoded, as the stage reports it.
    fn capture_error(&self, e: CaptureError) -> StageError {
        match e {
            CaptureError::Io { message, .. }
            | CaptureError::Wrapper { message, .. }
            | CaptureError::Format { message, .. } => StageError::file(self.path(), message),
            e => StageError::file(self.path(), e),
        }
    }

    /// A decoded capture must hold scans.
    fn check_scans(&self, cap: &Capture) -> Result<(), StageError> {
        if cap.scans.is_empty() {
            return Err(StageError::file(
                self.path(),
                format!(
                    "no LMDscandata telegram in {} bytes ({}{}{})",
                    cap.stats.bytes,
                    match cap.stats.telegrams_by_name.get("sSN LMDscandatamon") {
                        // A TiM-S's monitoring output (sick_scan_xd's fieldset recordings):
                        // laid out like scan data, but sick_scan_xd ignores it and no source
                        // here says what its beams mean, so it is refused, not guessed.
                        Some(k) => format!(
                            "its {k} sSN LMDscandatamon telegrams are a TiM-S's monitoring output, which bedscan does not decode (nor does sick_scan_xd): have the scanner send LMDscandata (sEN LMDscandata 1); "
                        ),
                        None => String::new(),
                    },
                    match cap.device.type_name() {
                        Some((answer, name)) => {
                            let why = match Family::from_device_ident(name) {
                                Err(e) => e,
                                Ok(_) => format!("its {answer} answer says {name:?}"),
                            };
                            format!("{why}; ")
                        }
                        None => String::new(),
                    },
                    if cap.stats.telegrams_by_name.is_empty() {
                        "no telegram at all".to_string()
                    } else {
                        format!(
                            "telegrams: {}",
                            cap.stats
                                .telegrams_by_name
                                .iter()
                                .map(|(n, k)| format!("{k} {n}"))
                                .collect::<Vec<_>>()
                                .join(", ")
                        )
                    }
                ),
            ));
        }
        Ok(())
    }

    /// The stage's output from its cloud, or the error of a cloud without points.
    fn output(
        &self,
        cap: &Capture,
        cloud: PointCloud,
        table: ScanTable,
        summary: serde_json::Value,
    ) -> Result<Output, StageError> {
        if cloud.is_empty() {
            return Err(StageError::file(
                self.path(),
                format!(
                    "no beam with a range of at least {} m in {} scans",
                    summary["min_range_m"], summary["scans"]
                ),
            ));
        }
        let mut out = Output::cloud(cloud).with_summary(summary);
        out.warnings = capture_warnings(cap);
        out.scans = Some(Arc::new(table));
        Ok(out)
    }
}

/// What makes a decoded capture doubtful although it decoded: time stamps that go back (the
/// same sweep recorded twice, or two recordings concatenated: the cloud would hold both) and
/// bad pieces skipped under `on_error: skip` (a recording cut short gives part of a sweep).
fn capture_warnings(cap: &Capture) -> Vec<String> {
    let mut warnings = vec![];
    let backwards: Vec<(&bedscan_sick::ScanRecord, &bedscan_sick::ScanRecord)> = cap
        .scans
        .windows(2)
        .filter(|w| w[1].time_us < w[0].time_us)
        .map(|w| (&w[0], &w[1]))
        .collect();
    if let Some((before, at)) = backwards.first() {
        warnings.push(format!(
            "the scanner's time stamps go back {} time(s), first at telegram {} (byte offset {}): from {:.6} s to {:.6} s. \
             Is the capture one sweep recorded twice, or two recordings joined? The cloud holds both; give one sweep per capture",
            backwards.len(),
            at.telegram_index,
            at.byte_offset,
            before.time_us as f64 * 1e-6,
            at.time_us as f64 * 1e-6
        ));
    }
    if let (Some(first), Some(last)) = (cap.errors.first(), cap.errors.last()) {
        let cut = cap
            .scans
            .last()
            .is_none_or(|s| last.byte_offset > s.byte_offset);
        warnings.push(format!(
            "{} bad piece(s) of {} bytes skipped (on_error: skip), first: {first}{}",
            cap.errors.len(),
            cap.stats.bytes_dropped,
            if cut {
                format!(
                    "; the capture ends in a bad piece ({last}): the recording was cut short and the sweep may be incomplete"
                )
            } else {
                String::new()
            }
        ));
    }
    warnings
}

#[cfg(test)]
mod tests {
    use super::*;
    use bedscan_sick::{encode_scan_into, Dialect, ScanData};

    fn config(file: &str) -> DecodeSickConfig {
        serde_json::from_value(json!({ "file": file })).unwrap()
    }

    /// Three scans 20 ms apart (the third one lost in transit), DIST1 + 16-bit RSSI1.
    fn capture_file(dir: &std::path::Path) -> PathBuf {
        let mut bytes = Vec::new();
        for k in [0u16, 1, 3] {
            let mut s = ScanData::lms1xx_template();
            s.scan_counter = 100 + k;
            s.telegram_counter = 100 + k;
            s.time_since_startup_us = 1_000_000 + 20_000 * k as u32;
            s.channels_16bit = vec![
                Channel::new("DIST1", -450000, 5000, vec![1000, 0, 2000, 3000]),
                Channel::new("RSSI1", -450000, 5000, vec![10, 0, 20, 30]),
            ];
            encode_scan_into(&s, Dialect::ColaB, &mut bytes).unwrap();
        }
        let p = dir.join("scan.cola");
        std::fs::write(&p, bytes).unwrap();
        p
    }

    #[test]
    fn beams_land_in_l_with_time_and_zero_ranges_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let p = capture_file(dir.path());
        let stage = DecodeSick::new(config(p.to_str().unwrap()), &BuildContext::default()).unwrap();
        let out = stage
            .run(&Input::default(), &RunContext::default())
            .unwrap();
        let c = out.cloud.unwrap();
        assert_eq!(c.frame, Frame::Lidar);
        assert_eq!(c.len(), 9);
        assert_eq!(out.summary["zero_ranges"], 3);
        assert_eq!(out.summary["scan_counter_gaps"], 1);
        // Beam 2 of scan 0: SICK angle -45 + 2 * 0.5 = -44 deg, 2 m.
        let (y, z) = (c.y[1] as f64, c.z[1] as f64);
        let th = (-44f64).to_radians();
        assert!((y - 2.0 * th.cos()).abs() < 1e-6 && (z - 2.0 * th.sin()).abs() < 1e-6);
        assert_eq!(c.x[1], 0.0);
        assert_eq!(c.beam_index.as_ref().unwrap()[1], 2);
        assert_eq!(c.intensity.as_ref().unwrap()[1], 20);
        // Median period over counter steps: 20 ms even across the gap, so
        // dt = (0.5/360) * 0.02 s and beam 2 is 2 dt after the stamp.
        let t = c.time_s.as_ref().unwrap();
        let dt = 0.5 / 360.0 * 0.02;
        assert!((t[1] - (1.0 + 2.0 * dt)).abs() < 1e-12, "{}", t[1]);
        let last = c.len() - 1;
        assert_eq!(c.scan_index.as_ref().unwrap()[last], 2);
        assert!((t[last] - (1.06 + 3.0 * dt)).abs() < 1e-12);
        let table = out.scans.unwrap();
        assert_eq!(table.scans.len(), 3);
        assert!((table.median_period_s.unwrap() - 0.02).abs() < 1e-12);
        assert_eq!(table.scans[2].telegram_index, 2);
    }

    #[test]
    fn bad_file_and_options_are_named() {
        let e = DecodeSick::new(config(""), &BuildContext::default())
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("`file`"), "{e}");
        let mut c = config("x");
        c.max_drop_fraction = 2.0;
        assert!(DecodeSick::new(c, &BuildContext::default())
            .err()
            .unwrap()
            .to_string()
            .contains("max_drop_fraction"));
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("junk.cola");
        std::fs::write(&p, b"\x02\x02\x02\x02\x00\x00\x00\x03sSN\x01").unwrap();
        let stage = DecodeSick::new(config(p.to_str().unwrap()), &BuildContext::default()).unwrap();
        let e = stage
            .run(&Input::default(), &RunContext::default())
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("junk.cola")
                && e.contains("telegram 0 at byte offset 11")
                && e.contains("checksum"),
            "{e}"
        );
    }

    fn run_on(bytes: &[u8], options: serde_json::Value) -> Result<Output, StageError> {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("capture.cola");
        std::fs::write(&p, bytes).unwrap();
        let mut o = options;
        o["file"] = json!(p);
        let stage = DecodeSick::new(serde_json::from_value(o).unwrap(), &BuildContext::default())?;
        stage.run(&Input::default(), &RunContext::default())
    }

    /// An MRS1000-like sweep: four telegrams (layer values 250, -500, 0, -250), 18 kHz,
    /// beams of 2 m and 3 m, after the start-up's DeviceIdent answer when `ident`.
    fn mrs_capture(ident: bool) -> Vec<u8> {
        let mut bytes = Vec::new();
        if ident {
            let mut answer = b"sRA DeviceIdent ".to_vec();
            for s in ["MRS1xxxx", "1.0.0.0R"] {
                answer.extend((s.len() as u16).to_be_bytes());
                answer.extend(s.as_bytes());
            }
            bytes.extend(bedscan_sick::frame_payload(&answer, Dialect::ColaB));
        }
        for (k, layer) in [250i16, -500, 0, -250].into_iter().enumerate() {
            let mut s = ScanData::lms1xx_template();
            s.scan_counter = k as u16;
            s.telegram_counter = k as u16;
            s.time_since_startup_us = 5_000_000 + 20_000 * k as u32;
            s.reserved_a = layer as u16;
            s.measurement_frequency = 180;
            s.channels_16bit = vec![Channel::new("DIST1", -475000, 2500, vec![2000, 3000, 0])];
            encode_scan_into(&s, Dialect::ColaB, &mut bytes).unwrap();
        }
        bytes
    }

    #[test]
    fn multi_layer_points_get_their_elevation_layer_and_own_beam_time() {
        let out = run_on(&mrs_capture(true), json!({})).unwrap();
        let c = out.cloud.unwrap();
        assert_eq!(c.len(), 8);
        let layer = c.layer.as_ref().expect("a layer column");
        let summary = &out.summary;
        assert_eq!(summary["device"]["family"], "MRS1000");
        assert_eq!(summary["device"]["device_ident"], "MRS1xxxx");
        assert_eq!(summary["multi_layer"], true);
        assert_eq!(summary["layers"].as_array().unwrap().len(), 4);
        assert_eq!(summary["drops"]["no_echo"], 4);
        let t = c.time_s.as_ref().unwrap();
        for j in 0..c.len() {
            let k = c.scan_index.as_ref().unwrap()[j] as usize;
            let raw = [250.0, -500.0, 0.0, -250.0][k];
            let phi = (-raw / 100.0f64).to_radians();
            let i = c.beam_index.as_ref().unwrap()[j] as usize;
            let r = [2.0, 3.0][i];
            let theta = (-47.5f64 + 0.25 * i as f64).to_radians();
            let want = [
                r * phi.sin(),
                r * phi.cos() * theta.cos(),
                r * phi.cos() * theta.sin(),
            ];
            for (got, want) in [c.x[j], c.y[j], c.z[j]].iter().zip(want) {
                assert!(
                    (*got as f64 - want).abs() < 1e-6,
                    "point {j}: {got} vs {want}"
                );
            }
            // Layers ascend with elevation: 250 (-2.5 deg) is 0, -500 (+5 deg) is 3.
            assert_eq!(layer[j], [0, 3, 1, 2][k]);
            // Beam time from the telegram's own stamp and 18 kHz, not the 20 ms spacing.
            let want_t = 5.0 + 0.02 * k as f64 + i as f64 / 18_000.0;
            assert!((t[j] - want_t).abs() < 1e-9, "{} vs {want_t}", t[j]);
        }
        let table = out.scans.unwrap();
        assert_eq!(table.scans[1].layer, 3);
        assert!((table.scans[1].elevation_deg - 5.0).abs() < 1e-12);
    }

    #[test]
    fn a_multi_layer_device_is_recognised_or_refused_by_name() {
        // Without DeviceIdent the MRS1000's layer values name it.
        let out = run_on(&mrs_capture(false), json!({})).unwrap();
        assert_eq!(out.summary["device"]["family"], "MRS1000");
        assert!(out.summary["device"]["identified_by"]
            .as_str()
            .unwrap()
            .contains("layer-angle values"));
        // Values of no known device: refused, naming the telegram and the way out.
        let mut bytes = Vec::new();
        for (k, layer) in [0u16, 100].into_iter().enumerate() {
            let mut s = ScanData::lms1xx_template();
            s.scan_counter = k as u16;
            s.reserved_a = layer;
            s.channels_16bit = vec![Channel::new("DIST1", 0, 5000, vec![1000])];
            encode_scan_into(&s, Dialect::ColaB, &mut bytes).unwrap();
        }
        let e = run_on(&bytes, json!({})).err().unwrap().to_string();
        assert!(
            e.contains("telegram 1 at byte offset")
                && e.contains("layer-angle field is 100")
                && e.contains("`device`"),
            "{e}"
        );
        // The option names it; an option that contradicts DeviceIdent is an error.
        let out = run_on(&bytes, json!({ "device": "mrs6000" }))
            .err()
            .unwrap()
            .to_string();
        assert!(out.contains("not one of the MRS6000 layers"), "{out}");
        let e = run_on(&mrs_capture(true), json!({ "device": "lms1xx" }))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("`device`") && e.contains("contradicts"), "{e}");
    }

    #[test]
    fn a_ditype_answer_names_the_device_through_the_capture() {
        // An RMS radar answers DItype (CoLa-A string: hex length 0xF, then the name) and
        // sends no LMDscandata: the error says what the device is.
        let answer = bedscan_sick::frame_payload(b"sRA DItype F RMS2731C-636111", Dialect::ColaA);
        let e = run_on(&answer, json!({})).err().unwrap().to_string();
        assert!(
            e.contains("no LMDscandata telegram")
                && e.contains("RMS2731C")
                && e.contains("RMS radar"),
            "{e}"
        );
        // With scans after it, the RMS is still refused by name, never decoded.
        let mut bytes = answer.clone();
        let mut s = ScanData::lms1xx_template();
        s.channels_16bit = vec![Channel::new("DIST1", 0, 5000, vec![1000])];
        encode_scan_into(&s, Dialect::ColaA, &mut bytes).unwrap();
        let e = run_on(&bytes, json!({})).err().unwrap().to_string();
        assert!(
            e.contains("RMS radar") && e.contains("not supported"),
            "{e}"
        );
        // A TiM that answers only DItype is named by it in the summary.
        let mut bytes = bedscan_sick::frame_payload(b"sRA DItype E TiM561-2050101", Dialect::ColaA);
        encode_scan_into(&s, Dialect::ColaA, &mut bytes).unwrap();
        let out = run_on(&bytes, json!({})).unwrap();
        assert_eq!(out.summary["device"]["family"], "TiM");
        assert_eq!(out.summary["device"]["device_type"], "TiM561-2050101");
        assert_eq!(
            out.summary["device"]["identified_by"],
            "DItype answer \"TiM561-2050101\""
        );
    }

    #[test]
    fn monitoring_data_alone_is_refused_by_name() {
        // sick_scan_xd's TiM781S fieldset recording sends only sSN LMDscandatamon.
        let mut bytes = Vec::new();
        for _ in 0..2 {
            bytes.extend(bedscan_sick::frame_payload(
                b"sSN LMDscandatamon \x00\x01",
                Dialect::ColaB,
            ));
        }
        let e = run_on(&bytes, json!({})).err().unwrap().to_string();
        assert!(
            e.contains("its 2 sSN LMDscandatamon telegrams") && e.contains("sEN LMDscandata 1"),
            "{e}"
        );
    }

    /// Two echoes with remissions: beam 0 (1 m weak, 4 m strong), beam 1 (only a 2 mm
    /// error code), beam 2 (no echo), beam 3 (3 m only).
    fn echo_capture(with_rssi2: bool) -> Vec<u8> {
        let mut s = ScanData::lms1xx_template();
        s.channels_16bit = vec![
            Channel::new("DIST1", 0, 10000, vec![1000, 2, 0, 3000]),
            Channel::new("DIST2", 0, 10000, vec![4000, 0, 0, 0]),
            Channel::new("RSSI1", 0, 10000, vec![10, 0, 0, 50]),
        ];
        if with_rssi2 {
            s.channels_16bit
                .push(Channel::new("RSSI2", 0, 10000, vec![90, 0, 0, 0]));
        }
        let mut bytes = Vec::new();
        encode_scan_into(&s, Dialect::ColaA, &mut bytes).unwrap();
        bytes
    }

    #[test]
    fn echo_selection_picks_per_beam_and_drops_error_codes() {
        let ranges = |out: &Output| -> Vec<(f32, u8, u16)> {
            let c = out.cloud.as_ref().unwrap();
            (0..c.len())
                .map(|j| {
                    (
                        c.range_m.as_ref().unwrap()[j],
                        c.echo.as_ref().unwrap()[j],
                        c.intensity.as_ref().unwrap()[j],
                    )
                })
                .collect()
        };
        let bytes = echo_capture(true);
        for (mode, want) in [
            ("first", vec![(1.0, 1, 10), (3.0, 1, 50)]),
            ("last", vec![(4.0, 2, 90), (3.0, 1, 50)]),
            ("strongest", vec![(4.0, 2, 90), (3.0, 1, 50)]),
            ("all", vec![(1.0, 1, 10), (4.0, 2, 90), (3.0, 1, 50)]),
        ] {
            let out = run_on(&bytes, json!({ "echo": mode })).unwrap();
            assert_eq!(ranges(&out), want, "{mode}");
            assert_eq!(out.summary["echoes"], 2);
            // Beam 1's 2 mm is an error code: below the 0.05 m default, not a point.
            assert_eq!(out.summary["drops"]["below_min_range"], 1, "{mode}");
            assert_eq!(out.summary["drops"]["no_echo"], 1, "{mode}");
        }
        // min_range_m 0 keeps it.
        let out = run_on(&bytes, json!({ "min_range_m": 0.0 })).unwrap();
        assert_eq!(out.cloud.unwrap().len(), 3);
        // `strongest` without every echo's remission lists the channels sent.
        let e = run_on(&echo_capture(false), json!({ "echo": "strongest" }))
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("`echo`") && e.contains("DIST2 (16-bit), RSSI1 (16-bit)"),
            "{e}"
        );
    }

    #[test]
    fn what_would_misplace_points_is_refused() {
        let refuse = |c: Channel, says: &str| {
            let mut s = ScanData::lms1xx_template();
            s.channels_16bit = vec![Channel::new("DIST1", 0, 5000, vec![1000, 1000]), c];
            let mut bytes = Vec::new();
            encode_scan_into(&s, Dialect::ColaB, &mut bytes).unwrap();
            let e = run_on(&bytes, json!({})).err().unwrap().to_string();
            assert!(
                e.contains("telegram 0 at byte offset 0") && e.contains(says),
                "{e}"
            );
        };
        refuse(Channel::new("ANGL1", 0, 5000, vec![3, 4]), "`ANGL1`");
        let mut offset = Channel::new("DIST2", 0, 5000, vec![5, 6]);
        offset.scale_offset = 10.0;
        refuse(offset, "scale offset 10");
        let mut s = ScanData::lms1xx_template();
        s.channels_16bit = vec![Channel::new("RSSI1", 0, 5000, vec![1])];
        let mut bytes = Vec::new();
        encode_scan_into(&s, Dialect::ColaB, &mut bytes).unwrap();
        let e = run_on(&bytes, json!({})).err().unwrap().to_string();
        assert!(
            e.contains("no range channel") && e.contains("RSSI1 (16-bit)"),
            "{e}"
        );
    }

    fn decode_file(path: &std::path::Path, on_error: &str) -> Result<Output, StageError> {
        let mut c = config(path.to_str().unwrap());
        c.on_error = serde_json::from_value(json!(on_error)).unwrap();
        c.max_drop_fraction = 0.5;
        DecodeSick::new(c, &BuildContext::default())?.run(&Input::default(), &RunContext::default())
    }

    #[test]
    fn a_capture_that_repeats_itself_is_a_warning() {
        let dir = tempfile::tempdir().unwrap();
        let p = capture_file(dir.path());
        let once = decode_file(&p, "fail").unwrap();
        assert!(once.warnings.is_empty(), "{:?}", once.warnings);
        // A second recording of the same time span joined on (other counters, so no
        // retransmission that the decoder would drop).
        let mut bytes = std::fs::read(&p).unwrap();
        for k in [0u16, 1] {
            let mut s = ScanData::lms1xx_template();
            s.scan_counter = 500 + k;
            s.telegram_counter = 500 + k;
            s.time_since_startup_us = 1_000_000 + 20_000 * k as u32;
            s.channels_16bit = vec![Channel::new("DIST1", -450000, 5000, vec![1500, 2500])];
            encode_scan_into(&s, Dialect::ColaB, &mut bytes).unwrap();
        }
        let twice = dir.path().join("twice.cola");
        std::fs::write(&twice, bytes).unwrap();
        let out = decode_file(&twice, "fail").unwrap();
        assert!(
            out.warnings
                .iter()
                .any(|w| w.contains("go back 1 time") && w.contains("telegram 3")),
            "{:?}",
            out.warnings
        );
    }

    #[test]
    fn a_capture_cut_short_under_skip_is_a_warning() {
        let dir = tempfile::tempdir().unwrap();
        let p = capture_file(dir.path());
        let bytes = std::fs::read(&p).unwrap();
        let cut = dir.path().join("cut.cola");
        std::fs::write(&cut, &bytes[..bytes.len() - 40]).unwrap();
        assert!(
            decode_file(&cut, "fail").is_err(),
            "fail refuses the cut telegram"
        );
        let out = decode_file(&cut, "skip").unwrap();
        assert!(
            out.warnings
                .iter()
                .any(|w| w.contains("on_error: skip") && w.contains("cut short")),
            "{:?}",
            out.warnings
        );
    }

    #[test]
    fn a_non_regular_capture_is_refused_without_blocking() {
        let e = decode_file(std::path::Path::new("/dev/zero"), "fail")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/dev/zero") && e.contains("character device"),
            "{e}"
        );
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("fifo.cola");
        if std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .is_ok_and(|s| s.success())
        {
            let e = decode_file(&fifo, "fail").unwrap_err().to_string();
            assert!(e.contains("FIFO"), "{e}");
        } else {
            eprintln!("SKIPPED the FIFO case: mkfifo is not available");
        }
    }
}
