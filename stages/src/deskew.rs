//! `deskew`: cloud in L -> cloud in R with the platform angle of every single beam
//! (frames.md "The platform angle alpha and deskew", paper eq. (1)):
//!
//! `p_R = Rz(alpha(t_i)) * (p_L + (r, 0, 0))`, `t_i = beam time + time_offset`.
//!
//! alpha(t) comes from, in this order of precedence: an encoder log CSV, the telegram
//! encoder block (encoder 0), or a constant rate. Sampled sources are interpolated linearly
//! and never extrapolated: beams outside the samples are dropped and counted, and past
//! `max_drop_share` the stage fails naming the first telegram affected. The range offset
//! (measured = true + offset) is subtracted from every range before the point is placed.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use bedscan_pipeline::calibration::Calibration;
use bedscan_pipeline::cloud::{new_column, Column};
use bedscan_pipeline::{
    BuildContext, Frame, Input, Need, Output, PointCloud, PortType, Ports, RunContext, ScanTable,
    Stage, StageError,
};
use rayon::prelude::*;
use schemars::JsonSchema;
use serde::Deserialize;
use serde_json::json;

mod streaming;
/// How the platform angle of a beam is known (docs/angle-source.md has an example of each).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum AngleSource {
    /// The first of `encoder_log`, `ticks_per_rev`, `rate_deg_s` that is given.
    #[default]
    Auto,
    /// An encoder log CSV (`encoder_log`).
    EncoderLog,
    /// The telegrams' encoder block (`ticks_per_rev` and `zero_ticks`).
    EncoderBlock,
    /// A constant rate (`rate_deg_s`; 0 for a standing scanner).
    Rate,
}

impl AngleSource {
    fn name(self) -> &'static str {
        match self {
            AngleSource::Auto => "auto",
            AngleSource::EncoderLog => "encoder_log",
            AngleSource::EncoderBlock => "encoder_block",
            AngleSource::Rate => "rate",
        }
    }
}

/// What to say when no angle source is chosen. The options are named in backticks so that
/// the plan's help names the pipeline params that set them (`--set encoder=... (option
/// `encoder_log`)`, ...), which is what a user of a shipped pipeline gives.
const NO_ANGLE_SOURCE: &str =
    "no platform angle source: choose `angle_source`: `encoder_log` with \
`encoder_log` (a CSV time_us,alpha_deg), `encoder_block` with `ticks_per_rev` and `zero_ticks` \
(the telegrams' encoder block), or `rate` with `rate_deg_s` (0 for a standing scanner); \
docs/angle-source.md has an example of each";

#[derive(Clone, Debug, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct DeskewConfig {
    /// Where the platform angle comes from: `encoder_log`, `encoder_block`, `rate`, or
    /// `auto` (the first given of `encoder_log`, `ticks_per_rev`, `rate_deg_s`). An explicit
    /// choice needs its options and refuses those of the other sources.
    #[serde(default)]
    pub angle_source: AngleSource,
    /// Encoder log CSV with header `time_us,alpha_deg`: time on the scanner's unwrapped
    /// microsecond time line, platform angle in degrees, continuous (no wrap at 360).
    /// Empty string: not given. Takes precedence over the other sources.
    #[serde(default)]
    pub encoder_log: String,
    /// Use the telegrams' encoder block (encoder 0): ticks per platform revolution.
    /// `alpha = sign * (ticks - zero_ticks) * 360 / ticks_per_rev`, sampled at each
    /// telegram's stamp. Used when `encoder_log` is not given.
    #[serde(default)]
    pub ticks_per_rev: Option<f64>,
    /// Encoder-block tick count (unwrapped) at alpha = 0: a number of the bay's mount,
    /// needed with `ticks_per_rev` (no default: a wrong zero turns the whole cloud).
    #[serde(default)]
    pub zero_ticks: Option<i64>,
    /// Encoder-block direction: 1 when ticks grow with alpha (counter-clockwise about
    /// +z1), -1 otherwise.
    #[serde(default = "default_sign")]
    pub sign: i8,
    /// Constant platform rate, degrees per second: `alpha = alpha0_deg + rate * (t - t_first)`
    /// with t_first the time of beam 0 of the first telegram (stamp + `time_offset_s`; the
    /// earliest beam when the cloud does not come straight from `decode_sick`). Used when neither `encoder_log` nor
    /// `ticks_per_rev` is given.
    #[serde(default)]
    pub rate_deg_s: Option<f64>,
    /// Platform angle at t_first for `rate_deg_s`, degrees.
    #[serde(default)]
    pub alpha0_deg: f64,
    /// Offset between a telegram's stamp and its beam 0, seconds (frames.md "Beam time").
    #[serde(default, alias = "time_offset")]
    pub time_offset_s: f64,
    /// Distance from the optical centre to the rotation axis along x0, metres (paper:
    /// 16.8 mm).
    #[serde(default = "default_r", alias = "r")]
    pub r_m: f64,
    /// Range offset to subtract from every range, metres (measured = true + offset).
    /// Give this or `calibration`, not both.
    #[serde(default)]
    pub range_offset_m: Option<f64>,
    /// Calibration file whose `range_offset_m` is subtracted from every range. Empty
    /// string: not given.
    #[serde(default)]
    pub calibration: String,
    /// Largest share (0..1) of beams outside the platform-angle samples that may be
    /// dropped before the stage fails (any dropped beam is a warning).
    #[serde(default = "default_max_drop_share")]
    pub max_drop_share: f64,
    /// Fastest plausible platform speed, degrees per second. A sampled angle (encoder log or
    /// block) that moves faster between two samples is an error: a spike, a wrap at 360
    /// (the log must be continuous) or a wrong unit. Also bounds `rate_deg_s`.
    #[serde(default = "default_max_rate")]
    pub max_rate_deg_s: f64,
    /// Largest change of the platform speed between one pair of samples and the median of
    /// its neighbours, degrees per second: above it the stage warns (a glitch in the log).
    #[serde(default = "default_max_rate_change")]
    pub max_rate_change_deg_s: f64,
}

fn default_sign() -> i8 {
    1
}
fn default_r() -> f64 {
    0.0168
}
fn default_max_drop_share() -> f64 {
    0.01
}
fn default_max_rate() -> f64 {
    180.0
}
fn default_max_rate_change() -> f64 {
    10.0
}

/// Where alpha comes from.
#[derive(Clone, Debug)]
enum AlphaSource {
    /// Increasing sample times (s) and angles (deg), interpolated linearly.
    Samples {
        t: Vec<f64>,
        alpha: Vec<f64>,
    },
    Rate {
        alpha0: f64,
        rate: f64,
        t0: f64,
    },
}

impl AlphaSource {
    /// alpha at `t`, `None` outside the samples. `segment` is a hint: the sample index the
    /// previous call interpolated towards. Beam times mostly increase, so the hint is almost
    /// always right and the binary search is skipped; the result does not depend on it.
    #[inline]
    fn at(&self, t: f64, segment: &mut usize) -> Option<f64> {
        match self {
            AlphaSource::Rate { alpha0, rate, t0 } => Some(alpha0 + rate * (t - t0)),
            AlphaSource::Samples { t: ts, alpha } => {
                let last = ts.len() - 1;
                if t.is_nan() || t < ts[0] || t > ts[last] {
                    return None;
                }
                // k: the first sample after t (the last one for t == ts[last]).
                let k = *segment;
                let k = if (1..=last).contains(&k) && ts[k - 1] <= t && (t < ts[k] || k == last) {
                    k
                } else {
                    ts.partition_point(|&s| s <= t).clamp(1, last)
                };
                *segment = k;
                let w = (t - ts[k - 1]) / (ts[k] - ts[k - 1]);
                Some(alpha[k - 1] + w * (alpha[k] - alpha[k - 1]))
            }
        }
    }
}

/// sin and cos of angles that change little from one call to the next (the platform angle of
/// consecutive beams): from the sine and cosine of the nearest multiple of `STEP_RAD` (kept
/// while consecutive angles share it) and a Taylor series of the small difference, a few
/// multiplications instead of a `sin_cos` per beam. The difference is at most 0.025 rad, so
/// the truncation error is below 1e-19. The result depends only on the angle, never on the
/// calls before, so any split of the beams into runs gives the same bits.
struct NearbySinCos {
    /// The multiple of `STEP_RAD` of the last call, its sine and cosine.
    step: f64,
    sin: f64,
    cos: f64,
}

impl NearbySinCos {
    const STEP_RAD: f64 = 0.05;

    fn new() -> Self {
        NearbySinCos {
            step: 0.0,
            sin: 0.0,
            cos: 1.0,
        }
    }

    #[inline]
    fn sin_cos(&mut self, angle: f64) -> (f64, f64) {
        let step = (angle / Self::STEP_RAD).round();
        let reference = step * Self::STEP_RAD;
        if step != self.step {
            (self.sin, self.cos) = reference.sin_cos();
            self.step = step;
        }
        let d = angle - reference;
        let d2 = d * d;
        let sin_d = d * (1.0 - d2 / 6.0 * (1.0 - d2 / 20.0 * (1.0 - d2 / 42.0)));
        let cos_d = 1.0 - d2 / 2.0 * (1.0 - d2 / 12.0 * (1.0 - d2 / 30.0 * (1.0 - d2 / 56.0)));
        (
            self.sin * cos_d + self.cos * sin_d,
            self.cos * cos_d - self.sin * sin_d,
        )
    }
}

/// Checks a sampled platform angle against the scanner's time line: between two samples the
/// platform turns at most `max_rate` deg/s (faster is an error: a spike, a wrap at 360, a
/// wrong unit), and its speed differs from the median of its 8 neighbouring intervals by at
/// most `max_change` deg/s (more is a warning). `place(k)` names sample k in messages.
fn check_samples(
    t: &[f64],
    alpha: &[f64],
    (max_rate, max_change): (f64, f64),
    place: &dyn Fn(usize) -> String,
) -> Result<Vec<String>, StageError> {
    let speed: Vec<f64> = (1..t.len())
        .map(|k| (alpha[k] - alpha[k - 1]) / (t[k] - t[k - 1]))
        .collect();
    if let Some(k) = speed.iter().position(|v| v.abs() > max_rate) {
        return Err(StageError::failed(format!(
            "{}: the platform angle moves {:+.3} deg in {:.3} ms since the sample before, {:.0} deg/s (limit \
             max_rate_deg_s {max_rate}): a spike, an angle wrapped at 360 (it must be continuous) or a wrong unit; \
             fix the angle, or raise max_rate_deg_s if the platform really turns that fast",
            place(k + 1),
            alpha[k + 1] - alpha[k],
            (t[k + 1] - t[k]) * 1e3,
            speed[k]
        )));
    }
    const HALF_WINDOW: usize = 4;
    let mut jumps = (0..speed.len()).filter_map(|k| {
        let window = &speed[k.saturating_sub(HALF_WINDOW)..(k + HALF_WINDOW + 1).min(speed.len())];
        let mut sorted = window.to_vec();
        sorted.sort_by(f64::total_cmp);
        let median = sorted[sorted.len() / 2];
        ((speed[k] - median).abs() > max_change).then_some((k, median))
    });
    let Some((first, median)) = jumps.next() else {
        return Ok(vec![]);
    };
    Ok(vec![format!(
        "{}: the platform speed jumps to {:.2} deg/s where its neighbours turn at {:.2} deg/s (limit \
         max_rate_change_deg_s {max_change}; {} such place(s)): a glitch of the angle, the beams near it may be misplaced",
        place(first + 1),
        speed[first],
        median,
        1 + jumps.count()
    )])
}

/// Reads an encoder log: header `time_us,alpha_deg`, then strictly increasing times.
/// Errors name `file:line:column`.
pub fn read_encoder_log(path: &Path) -> Result<(Vec<f64>, Vec<f64>), StageError> {
    read_encoder_log_lines(path).map(|(t, alpha, _)| (t, alpha))
}

/// Sample times (s), angles (deg) and the 1-based line of each sample.
type EncoderLog = (Vec<f64>, Vec<f64>, Vec<usize>);

/// [`read_encoder_log`], with the line of each sample.
fn read_encoder_log_lines(path: &Path) -> Result<EncoderLog, StageError> {
    let text = bedscan_pipeline::input::read_to_string(path, "encoder log")?;
    let at = |line: usize, col: usize, msg: String| {
        StageError::file(path, format!("line {line}:{col}: {msg}"))
    };
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    match lines.next() {
        Some((_, h)) if h.split(',').map(str::trim).eq(["time_us", "alpha_deg"]) => {}
        Some((i, h)) => {
            return Err(at(
                i + 1,
                1,
                format!("header must be `time_us,alpha_deg`, found {:?}", h.trim()),
            ))
        }
        None => return Err(StageError::file(path, "encoder log is empty")),
    }
    let (mut t, mut a, mut line_numbers) = (Vec::new(), Vec::new(), Vec::new());
    for (i, line) in lines {
        let mut col = 1;
        let mut vals = [0.0; 2];
        let fields: Vec<&str> = line.split(',').collect();
        if fields.len() != 2 {
            return Err(at(
                i + 1,
                1,
                format!("expected 2 comma-separated values, found {}", fields.len()),
            ));
        }
        for (k, f) in fields.iter().enumerate() {
            let v: f64 = f
                .trim()
                .parse()
                .map_err(|_| at(i + 1, col, format!("{:?} is not a number", f.trim())))?;
            if !v.is_finite() {
                return Err(at(i + 1, col, format!("{v} is not finite")));
            }
            vals[k] = v;
            col += f.len() + 1;
        }
        let ts = vals[0] * 1e-6;
        if let Some(&prev) = t.last() {
            if ts <= prev {
                return Err(at(
                    i + 1,
                    1,
                    format!(
                        "time_us {} does not increase (previous {})",
                        vals[0],
                        prev * 1e6
                    ),
                ));
            }
        }
        t.push(ts);
        a.push(vals[1]);
        line_numbers.push(i + 1);
    }
    if t.len() < 2 {
        return Err(StageError::file(
            path,
            format!(
                "encoder log has {} sample(s), at least 2 are needed",
                t.len()
            ),
        ));
    }
    Ok((t, a, line_numbers))
}

/// Beams per unit of parallel work (each carries an interpolation hint and a sin/cos
/// reference from one beam to the next).
const CHUNK: usize = 4096;

/// A column of `n` values `f(0)..f(n - 1)`, computed in parallel straight into the column.
fn column_from_fn<T: Copy + Default + Send + Sync>(
    n: usize,
    f: impl Fn(usize) -> T + Sync,
) -> Column<T> {
    let mut out = new_column(n, T::default());
    Arc::get_mut(&mut out)
        .expect("a new column is unique")
        .par_iter_mut()
        .enumerate()
        .for_each(|(j, v)| *v = f(j));
    out
}

/// The angle source the options choose, or why they choose none or several.
fn choose_source(c: &DeskewConfig) -> Result<AngleSource, StageError> {
    let given = [
        (
            AngleSource::EncoderLog,
            "encoder_log",
            !c.encoder_log.is_empty(),
        ),
        (
            AngleSource::EncoderBlock,
            "ticks_per_rev",
            c.ticks_per_rev.is_some(),
        ),
        (AngleSource::Rate, "rate_deg_s", c.rate_deg_s.is_some()),
    ];
    let source = match c.angle_source {
        AngleSource::Auto => match given.iter().find(|g| g.2) {
            Some(g) => g.0,
            None => return Err(StageError::param("angle_source", NO_ANGLE_SOURCE)),
        },
        chosen => {
            let (_, option, is_given) = given.iter().find(|g| g.0 == chosen).expect("listed");
            if !is_given {
                return Err(StageError::param(
                    *option,
                    format!(
                        "`angle_source` is {}, which needs `{option}`",
                        chosen.name()
                    ),
                ));
            }
            if let Some((_, other, _)) = given.iter().find(|g| g.0 != chosen && g.2) {
                return Err(StageError::param(
                    "angle_source",
                    format!(
                        "`angle_source` is {}, but `{other}` (another source) is given too: leave it empty or choose that source",
                        chosen.name()
                    ),
                ));
            }
            chosen
        }
    };
    if source == AngleSource::EncoderBlock && c.zero_ticks.is_none() {
        return Err(StageError::param(
            "zero_ticks",
            "the telegram encoder block needs `zero_ticks`, the tick count at alpha = 0 (a number of the bay's mount)",
        ));
    }
    Ok(source)
}

pub struct Deskew {
    config: DeskewConfig,
    /// The chosen angle source (never `Auto` once built for a run).
    source: AngleSource,
    range_offset_m: f64,
    /// From the calibration: the range error's part per degree of SICK angle from 90 deg.
    range_slope_m_per_deg: f64,
    range_offset_source: &'static str,
}

impl Deskew {
    /// The angle source and its name, and the warnings of its checks ([`check_samples`]).
    fn alpha_source(
        &self,
        times: &[f64],
        scans: Option<&ScanTable>,
    ) -> Result<(AlphaSource, String, Vec<String>), StageError> {
        let c = &self.config;
        let limits = (c.max_rate_deg_s, c.max_rate_change_deg_s);
        if self.source == AngleSource::EncoderLog {
            let path = Path::new(&c.encoder_log);
            let (t, alpha, lines) = read_encoder_log_lines(path)?;
            let place = |k: usize| {
                format!(
                    "encoder log {} line {} (time_us {})",
                    path.display(),
                    lines[k],
                    t[k] * 1e6
                )
            };
            let mut warnings = check_samples(&t, &alpha, limits, &place)?;
            let (lo, hi) = alpha
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &a| {
                    (lo.min(a), hi.max(a))
                });
            if lo >= -std::f64::consts::TAU - 1e-9
                && hi <= std::f64::consts::TAU + 1e-9
                && hi - lo > 0.1
            {
                warnings.push(format!(
                    "encoder log {}: every angle lies within +-2 pi ({lo:.3} .. {hi:.3}) yet it moves by {:.3}: are they radians? alpha_deg must be degrees",
                    path.display(),
                    hi - lo
                ));
            }
            return Ok((
                AlphaSource::Samples { t, alpha },
                "encoder_log".into(),
                warnings,
            ));
        }
        if let (AngleSource::EncoderBlock, Some(tpr)) = (self.source, c.ticks_per_rev) {
            let zero_ticks = c.zero_ticks.unwrap_or_default(); // checked by `new`
            let table = scans.ok_or_else(|| {
                StageError::input("ticks_per_rev needs the telegram encoder block: put deskew directly after decode_sick")
            })?;
            let (mut t, mut alpha, mut telegrams) = (Vec::new(), Vec::new(), Vec::new());
            for s in &table.scans {
                let Some(ticks) = s.encoder_ticks else {
                    continue;
                };
                telegrams.push((s.telegram_index, s.byte_offset));
                if let Some(&prev) = t.last() {
                    if s.time_s <= prev {
                        return Err(StageError::failed(format!(
                            "telegram {}: stamp {} s does not increase; cannot interpolate the encoder block",
                            s.telegram_index, s.time_s
                        )));
                    }
                }
                t.push(s.time_s);
                alpha.push(c.sign as f64 * (ticks - zero_ticks) as f64 * 360.0 / tpr);
            }
            if t.len() < 2 {
                return Err(StageError::input(format!(
                    "ticks_per_rev given, but only {} telegram(s) carry an encoder block (LMS1xx: enable it in LMDscandatacfg)",
                    t.len()
                )));
            }
            let place = |k: usize| {
                let (index, offset) = telegrams[k];
                format!("encoder block of telegram {index} (byte offset {offset})")
            };
            let warnings = check_samples(&t, &alpha, limits, &place)?;
            return Ok((
                AlphaSource::Samples { t, alpha },
                "encoder_block".into(),
                warnings,
            ));
        }
        if let (AngleSource::Rate, Some(rate)) = (self.source, c.rate_deg_s) {
            // Beam 0 of the first telegram; without the decoder's table, the earliest beam.
            let t0 = match scans.and_then(|t| t.scans.first()) {
                Some(first) => first.time_s + c.time_offset_s,
                None => {
                    times.par_iter().copied().reduce(|| f64::INFINITY, f64::min) + c.time_offset_s
                }
            };
            return Ok((
                AlphaSource::Rate {
                    alpha0: c.alpha0_deg,
                    rate,
                    t0,
                },
                "constant_rate".into(),
                vec![], // the rate's limit is checked by `new`
            ));
        }
        Err(StageError::param("angle_source", NO_ANGLE_SOURCE))
    }

    /// The columns deskew reads, checked in a cloud in L.
    fn columns<'c>(
        &self,
        cloud: &'c PointCloud,
    ) -> Result<(&'c Column<f64>, &'c Column<f32>), StageError> {
        if cloud.frame != Frame::Lidar {
            return Err(StageError::input(format!(
                "deskew takes a cloud in frame L, got {}",
                cloud.frame.letter()
            )));
        }
        let times = cloud
            .time_s
            .as_ref()
            .ok_or_else(|| StageError::input("the cloud has no beam times (time_s)"))?;
        let ranges = cloud
            .range_m
            .as_ref()
            .ok_or_else(|| StageError::input("the cloud has no ranges (range_m)"))?;
        Ok((times, ranges))
    }

    /// The calibration's range error is a constant, plus a part per degree of beam angle
    /// when the calibration estimated one: then the cloud must have the beam angles.
    fn check_beam_angles(&self, cloud: &PointCloud) -> Result<(), StageError> {
        if self.range_slope_m_per_deg != 0.0 && cloud.beam_angle_deg.is_none() {
            return Err(StageError::input(
                "the calibration has a range slope per beam angle, but the cloud has no beam angles (beam_angle_deg)",
            ));
        }
        Ok(())
    }

    /// Deskews a cloud in L. `scans` is the decoder's table (telegram names in errors; the
    /// encoder block).
    pub fn apply(
        &self,
        cloud: &PointCloud,
        scans: Option<&ScanTable>,
    ) -> Result<(PointCloud, serde_json::Value), StageError> {
        let (times, _) = self.columns(cloud)?;
        let (source, source_name, warnings) = self.alpha_source(times, scans)?;
        self.check_beam_angles(cloud)?;
        let all = self.deskew_rows(cloud, 0, &source);
        self.assemble(cloud, scans, &source, &source_name, warnings, vec![all])
    }

    /// Deskews every row of `rows` (rows `base..` of the whole input; checked with
    /// [`Deskew::columns`] and [`Deskew::check_beam_angles`]). Every beam's result depends only
    /// on the beam and `source`, so deskewing a cloud in runs of rows and joining the runs
    /// gives the cloud of deskewing it at once.
    fn deskew_rows(&self, rows: &PointCloud, base: usize, source: &AlphaSource) -> Deskewed {
        let (times, ranges) = match (&rows.time_s, &rows.range_m) {
            (Some(t), Some(r)) => (t, r),
            _ => unreachable!("checked by Deskew::columns"),
        };
        let c = &self.config;
        let offset = c.time_offset_s;
        let n = rows.len();
        // alpha per beam, NaN outside the samples; everything else is derived on the fly.
        // In chunks of consecutive beams, each with its own interpolation hint.
        let mut alpha = vec![0.0f64; n];
        alpha
            .par_chunks_mut(CHUNK)
            .zip(times.par_chunks(CHUNK))
            .for_each(|(alpha, times)| {
                let mut segment = 0;
                for (a, &t) in alpha.iter_mut().zip(times) {
                    *a = source.at(t + offset, &mut segment).unwrap_or(f64::NAN);
                }
            });
        let beam_angle = rows
            .beam_angle_deg
            .as_ref()
            .filter(|_| self.range_slope_m_per_deg != 0.0);
        let range_error = |i: usize| {
            self.range_offset_m
                + beam_angle.map_or(0.0, |a| self.range_slope_m_per_deg * (a[i] as f64 - 90.0))
        };
        let keep = |i: usize| !alpha[i].is_nan() && ranges[i] as f64 - range_error(i) > 0.0;
        // One pass: beams outside the samples (and the first of them), beams kept.
        let (outside, first_outside, m) = (0..n)
            .into_par_iter()
            .fold(
                || (0, None, 0),
                |(outside, first, kept): (usize, Option<usize>, usize), i| {
                    if alpha[i].is_nan() {
                        (outside + 1, first.or(Some(i)), kept)
                    } else {
                        (outside, first, kept + keep(i) as usize)
                    }
                },
            )
            .reduce(
                || (0, None, 0),
                // Folds are in index order: the left one's first beam comes first.
                |a, b| (a.0 + b.0, a.1.or(b.1), a.2 + b.2),
            );
        let kept: Option<Vec<u32>> = (m < n).then(|| {
            (0..n as u32)
                .into_par_iter()
                .filter(|&i| keep(i as usize))
                .collect()
        });
        let source_index = |j: usize| kept.as_ref().map_or(j, |k| k[j] as usize);
        let (mut x, mut y, mut z, mut a_out) = (
            new_column(m, 0f32),
            new_column(m, 0f32),
            new_column(m, 0f32),
            new_column(m, 0f32),
        );
        let r_axis = c.r_m;
        let unique = "a new column is unique";
        (
            Arc::get_mut(&mut x).expect(unique).par_chunks_mut(CHUNK),
            Arc::get_mut(&mut y).expect(unique).par_chunks_mut(CHUNK),
            Arc::get_mut(&mut z).expect(unique).par_chunks_mut(CHUNK),
            Arc::get_mut(&mut a_out)
                .expect(unique)
                .par_chunks_mut(CHUNK),
        )
            .into_par_iter()
            .enumerate()
            .for_each(|(chunk, (x, y, z, a_out))| {
                let mut trig = NearbySinCos::new();
                for j in 0..x.len() {
                    let i = source_index(chunk * CHUNK + j);
                    let p = rows.point(i);
                    let corrected = ranges[i] as f64 - range_error(i);
                    // The beam direction from the L coordinates, so any L cloud works.
                    let norm = p.norm();
                    let p = if norm > 0.0 {
                        p * (corrected / norm)
                    } else {
                        p
                    };
                    let (s, co) = trig.sin_cos(alpha[i].to_radians());
                    let px = p.x + r_axis;
                    x[j] = (co * px - s * p.y) as f32;
                    y[j] = (s * px + co * p.y) as f32;
                    z[j] = p.z as f32;
                    a_out[j] = alpha[i] as f32;
                }
            });
        // Ranges and times change only with an offset or dropped beams; else they are shared.
        let r_out = if self.range_offset_m == 0.0 && beam_angle.is_none() && kept.is_none() {
            Arc::clone(ranges)
        } else {
            column_from_fn(m, |j| {
                let i = source_index(j);
                (ranges[i] as f64 - range_error(i)) as f32
            })
        };
        let t_out = if offset == 0.0 && kept.is_none() {
            Arc::clone(times)
        } else {
            column_from_fn(m, |j| times[source_index(j)] + offset)
        };
        // The other columns pass through: shared when nothing is dropped, else gathered.
        let replaced = PointCloud {
            alpha_deg: None,
            range_m: None,
            time_s: None,
            ..rows.clone()
        };
        let cloud = PointCloud {
            frame: Frame::Rotation,
            alpha_deg: Some(a_out),
            range_m: Some(r_out),
            time_s: Some(t_out),
            ..match &kept {
                None => PointCloud {
                    x,
                    y,
                    z,
                    ..replaced
                },
                Some(k) => replaced.select_with_xyz(k, x, y, z),
            }
        };
        Deskewed {
            cloud,
            rows: base..base + n,
            outside,
            first_outside: first_outside.map(|i| base + i),
        }
    }

    /// The stage's result from the runs of rows that cover the whole input `cloud`, in order:
    /// the drop-share check, the joined cloud and the summary.
    fn assemble(
        &self,
        cloud: &PointCloud,
        scans: Option<&ScanTable>,
        source: &AlphaSource,
        source_name: &str,
        mut warnings: Vec<String>,
        runs: Vec<Deskewed>,
    ) -> Result<(PointCloud, serde_json::Value), StageError> {
        let c = &self.config;
        let offset = c.time_offset_s;
        let n = cloud.len();
        let outside: usize = runs.iter().map(|r| r.outside).sum();
        let first_outside = runs.iter().find_map(|r| r.first_outside);
        let times = cloud.time_s.as_ref().expect("checked by Deskew::columns");
        // With the telegrams' encoder block the last sample is the last telegram's stamp: the
        // beams that telegram fires after it can have no angle. Only other drops are news.
        let unavoidable = match (source, self.source, scans, &cloud.scan_index) {
            (AlphaSource::Samples { t, .. }, AngleSource::EncoderBlock, Some(table), Some(si))
                if outside > 0 =>
            {
                let t_last = t[t.len() - 1];
                (0..n)
                    .into_par_iter()
                    .filter(|&i| {
                        times[i] + offset > t_last
                            && table
                                .scans
                                .get(si[i] as usize)
                                .is_some_and(|s| s.time_s == t_last)
                    })
                    .count()
                    .min(outside)
            }
            _ => 0,
        };
        // The share that counts against `max_drop_share`: the unavoidable tail is no fault.
        let share = if n == 0 {
            0.0
        } else {
            (outside - unavoidable) as f64 / n as f64
        };
        let telegram_of = |i: usize| -> String {
            let k = cloud.scan_index.as_ref().map(|s| s[i] as usize);
            match (k, scans) {
                (Some(k), Some(t)) if k < t.scans.len() => {
                    format!(
                        "telegram {} (scan {k}, byte offset {})",
                        t.scans[k].telegram_index, t.scans[k].byte_offset
                    )
                }
                (Some(k), _) => format!("scan {k}"),
                _ => format!("point {i}"),
            }
        };
        if share > c.max_drop_share {
            let i = first_outside.expect("share > 0");
            let outside = outside - unavoidable;
            let range = match source {
                AlphaSource::Samples { t, .. } => format!("[{:.6}, {:.6}] s", t[0], t[t.len() - 1]),
                AlphaSource::Rate { .. } => String::new(),
            };
            return Err(StageError::failed(format!(
                "{outside} of {n} beams ({:.2}%) lie outside the {source_name} samples {range} (limit {:.2}%, option \
                 max_drop_share); first affected: {} at beam time {:.6} s",
                share * 100.0,
                c.max_drop_share * 100.0,
                telegram_of(i),
                times[i] + offset
            )));
        }
        if outside > unavoidable {
            warnings.push(format!(
                "{outside} of {n} beams ({:.2}%) lie outside the {source_name} samples and were dropped; first: {} (the angle is never extrapolated: record the encoder over the whole sweep)",
                share * 100.0,
                telegram_of(first_outside.expect("outside > 0"))
            ));
        }
        let parts: Vec<&PointCloud> = runs.iter().map(|r| &r.cloud).collect();
        let out = PointCloud::concat(Frame::Rotation, &parts);
        let m = out.len();
        let a_out = out.alpha_deg.as_ref().expect("deskew sets alpha");
        let (amin, amax) = a_out
            .par_iter()
            .fold(
                || (f32::INFINITY, f32::NEG_INFINITY),
                |(lo, hi), &a| (lo.min(a), hi.max(a)),
            )
            .reduce(
                || (f32::INFINITY, f32::NEG_INFINITY),
                |p, q| (p.0.min(q.0), p.1.max(q.1)),
            );
        let samples = match source {
            AlphaSource::Samples { t, .. } => {
                json!({ "count": t.len(), "first_s": t[0], "last_s": t[t.len() - 1] })
            }
            AlphaSource::Rate { rate, t0, alpha0 } => {
                json!({ "rate_deg_s": rate, "t_first_s": t0, "alpha0_deg": alpha0 })
            }
        };
        let summary = json!({
            "alpha_source": source_name,
            "samples": samples,
            "time_offset_s": offset,
            "r_m": c.r_m,
            "range_offset_m": self.range_offset_m,
            "range_slope_m_per_deg": self.range_slope_m_per_deg,
            "range_offset_source": self.range_offset_source,
            "beams": n,
            "points": m,
            "dropped_outside_samples": outside,
            "dropped_after_last_encoder_stamp": unavoidable,
            "dropped_nonpositive_range": n - m - outside,
            "first_dropped": first_outside.map(telegram_of),
            "alpha_min_deg": if m > 0 { Some(amin) } else { None },
            "alpha_max_deg": if m > 0 { Some(amax) } else { None },
            "warnings": warnings,
        });
        Ok((out, summary))
    }
}

/// What deskew made of a run of consecutive input rows.
struct Deskewed {
    /// The kept beams in R, with every column of the output.
    cloud: PointCloud,
    /// The run's input rows (of the whole input).
    rows: std::ops::Range<usize>,
    /// Beams outside the platform-angle samples, and the first of them (of the whole input).
    outside: usize,
    first_outside: Option<usize>,
}

impl Stage for Deskew {
    type Config = DeskewConfig;
    const TYPE: &'static str = "deskew";
    const SUMMARY: &'static str =
        "cloud in L -> cloud in R: platform angle per beam (encoder log, telegram encoder, or rate), paper eq. (1)";

    fn new(config: DeskewConfig, ctx: &BuildContext) -> Result<Self, StageError> {
        if !config.r_m.is_finite() || config.r_m.abs() > 1.0 {
            return Err(StageError::param(
                "r_m",
                format!(
                    "{} m is not a plausible axis distance (|r| <= 1 m)",
                    config.r_m
                ),
            ));
        }
        if !config.time_offset_s.is_finite() || config.time_offset_s.abs() > 1.0 {
            return Err(StageError::param(
                "time_offset_s",
                format!(
                    "{} s is not a plausible stamp offset (|offset| <= 1 s)",
                    config.time_offset_s
                ),
            ));
        }
        if !(0.0..=1.0).contains(&config.max_drop_share) {
            return Err(StageError::param(
                "max_drop_share",
                format!("{} is not in 0..1", config.max_drop_share),
            ));
        }
        if config.sign != 1 && config.sign != -1 {
            return Err(StageError::param(
                "sign",
                format!("{} must be 1 or -1", config.sign),
            ));
        }
        if let Some(t) = config.ticks_per_rev {
            if !(t.is_finite() && t > 0.0) {
                return Err(StageError::param(
                    "ticks_per_rev",
                    format!("{t} must be a positive number"),
                ));
            }
        }
        if let Some(r) = config.rate_deg_s {
            if !r.is_finite() {
                return Err(StageError::param("rate_deg_s", "must be finite"));
            }
        }
        for (name, limit) in [
            ("max_rate_deg_s", config.max_rate_deg_s),
            ("max_rate_change_deg_s", config.max_rate_change_deg_s),
        ] {
            if !(limit.is_finite() && limit > 0.0) {
                return Err(StageError::param(
                    name,
                    format!("{limit} must be a positive number of deg/s"),
                ));
            }
        }
        if let Some(r) = config.rate_deg_s {
            if r.abs() > config.max_rate_deg_s {
                return Err(StageError::param(
                    "rate_deg_s",
                    format!(
                        "{r} deg/s is faster than `max_rate_deg_s` ({} deg/s): is it in degrees per second?",
                        config.max_rate_deg_s
                    ),
                ));
            }
        }
        let source = match choose_source(&config) {
            Ok(source) => source,
            // `bedscan validate` of a pipeline whose user gives the source at run time.
            Err(e) => {
                ctx.defer_to_run(e)?;
                AngleSource::Auto
            }
        };
        if source == AngleSource::EncoderLog && !Path::new(&config.encoder_log).is_file() {
            return Err(StageError::param(
                "encoder_log",
                format!("{}: no such file", config.encoder_log),
            ));
        }
        let mut range_slope_m_per_deg = 0.0;
        let (range_offset_m, range_offset_source) =
            match (config.range_offset_m, config.calibration.is_empty()) {
                (Some(_), false) => {
                    return Err(StageError::param(
                        "range_offset_m",
                        "give range_offset_m or calibration, not both",
                    ));
                }
                (Some(b), true) => {
                    if !b.is_finite() || b.abs() > 1.0 {
                        return Err(StageError::param(
                            "range_offset_m",
                            format!("{b} m is not a plausible range offset"),
                        ));
                    }
                    (b, "range_offset_m")
                }
                (None, false) => {
                    let cal = Calibration::load_for_build(
                        &PathBuf::from(&config.calibration),
                        ctx.validate_only,
                    )?;
                    range_slope_m_per_deg =
                        cal.as_ref().map_or(0.0, |c| c.range_offset_slope_m_per_deg);
                    (cal.map_or(0.0, |c| c.range_offset_m), "calibration")
                }
                (None, true) => (0.0, "none"),
            };
        Ok(Deskew {
            config,
            source,
            range_offset_m,
            range_slope_m_per_deg,
            range_offset_source,
        })
    }

    fn ports(&self) -> Ports {
        Ports::new(&[(PortType::Cloud, Need::One)], &[PortType::Cloud])
    }

    fn run(&self, input: &Input, _ctx: &RunContext) -> Result<Output, StageError> {
        let cloud = input.cloud()?;
        let scans = input.scans_opt();
        let (out, summary) = self.apply(cloud, scans.map(|s| s.as_ref()))?;
        let warnings = serde_json::from_value(summary["warnings"].clone()).unwrap_or_default();
        let mut output = Output::cloud(out).with_summary(summary);
        output.warnings = warnings;
        output.scans = scans.map(Arc::clone);
        Ok(output)
    }

    /// Each scan placed once its platform angles are known for good (`streaming.rs`).
    fn streaming(
        self: Arc<Self>,
        _ctx: &RunContext,
    ) -> Option<Box<dyn bedscan_pipeline::stream::StreamingStage>> {
        // An encoder log that cannot be read fails the stage at the end, as it does in a run.
        let stream = streaming::DeskewStream::new(self).ok()?;
        Some(Box::new(stream))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decode_sick::{DecodeSick, DecodeSickConfig};
    use bedscan_sick::{encode_scan_into, Channel, Dialect, Encoder, ScanData};
    use nalgebra::Vector3;

    /// A wall `x = wall_x` in R, an LMS1xx at `r` from the axis on a platform turning at
    /// `rate` deg/s. Beam i of scan k fires at `t_k + offset + i * dt`; its range is cast
    /// against the wall at the platform angle of that instant (closed form), in mm.
    struct Sweep {
        r: f64,
        rate: f64,
        alpha0: f64,
        wall_x: f64,
        offset: f64,
        t0_us: u32,
        scans: usize,
        beams: usize,
    }

    const STEP: u16 = 5000; // 0.5 deg
    const START: i32 = -450000;
    const PERIOD_US: u32 = 20000;
    /// Encoder ticks at alpha = 0: the sweep (30..44 deg, 1e-4 deg per tick) crosses the
    /// u32 wrap at 37 deg.
    const ENCODER_ZERO: i64 = (1 << 32) - 370_000;

    impl Sweep {
        fn dt(&self) -> f64 {
            0.5 / 360.0 * PERIOD_US as f64 * 1e-6
        }
        fn alpha(&self, t: f64) -> f64 {
            self.alpha0 + self.rate * (t - self.t0_us as f64 * 1e-6)
        }
        /// Range to the wall, metres, or 0 when the beam misses it.
        fn range(&self, alpha_deg: f64, theta_deg: f64) -> f64 {
            let (sa, ca) = alpha_deg.to_radians().sin_cos();
            let ct = theta_deg.to_radians().cos();
            let origin_x = ca * self.r;
            let dir_x = -sa * ct;
            let rho = (self.wall_x - origin_x) / dir_x;
            if dir_x > 1e-3 && rho > 0.05 && rho < 30.0 {
                rho
            } else {
                0.0
            }
        }
        fn write(&self, dir: &Path, ticks_per_rev: Option<f64>) -> PathBuf {
            let mut bytes = Vec::new();
            for k in 0..self.scans {
                let stamp = self.t0_us.wrapping_add(PERIOD_US * k as u32);
                let t_scan = self.t0_us as f64 * 1e-6 + (PERIOD_US as f64 * k as f64) * 1e-6;
                let data = (0..self.beams)
                    .map(|i| {
                        let t = t_scan + self.offset + i as f64 * self.dt();
                        let theta = (START as f64 + i as f64 * STEP as f64) * 1e-4;
                        (self.range(self.alpha(t), theta) * 1000.0).round() as u16
                    })
                    .collect();
                let mut s = ScanData::lms1xx_template();
                s.scan_counter = k as u16;
                s.telegram_counter = k as u16;
                s.time_since_startup_us = stamp;
                if let Some(tpr) = ticks_per_rev {
                    let ticks = (self.alpha(t_scan) / 360.0 * tpr).round() as i64 + ENCODER_ZERO;
                    s.encoders = vec![Encoder {
                        position: ticks as u32,
                        speed: 0,
                    }];
                }
                s.channels_16bit = vec![Channel::new("DIST1", START, STEP, data)];
                encode_scan_into(&s, Dialect::ColaB, &mut bytes).unwrap();
            }
            let p = dir.join("sweep.cola");
            std::fs::write(&p, bytes).unwrap();
            p
        }
    }

    fn decode(path: &Path) -> Output {
        let cfg: DecodeSickConfig = serde_json::from_value(json!({ "file": path })).unwrap();
        DecodeSick::new(cfg, &BuildContext::default())
            .unwrap()
            .run(&Input::default(), &RunContext::default())
            .unwrap()
    }

    fn deskew(opts: serde_json::Value, input: Output) -> Result<Output, StageError> {
        let cfg: DeskewConfig = serde_json::from_value(opts).unwrap();
        Deskew::new(cfg, &BuildContext::default())?
            .run(&Input::single(input), &RunContext::default())
    }

    fn wall_error(c: &PointCloud, wall_x: f64) -> f64 {
        c.x.iter()
            .map(|&x| (x as f64 - wall_x).abs())
            .fold(0.0, f64::max)
    }

    fn sweep() -> Sweep {
        // 12 deg/s, a wall 5 m away: the sweep of one scan spans 0.18 deg, ~15 mm at 5 m.
        Sweep {
            r: 0.0168,
            rate: 12.0,
            alpha0: 30.0,
            wall_x: 5.0,
            offset: 0.0,
            t0_us: 4_294_000_000,
            scans: 60,
            beams: 541,
        }
    }

    #[test]
    fn nearby_sin_cos_and_hinted_interpolation_are_exact() {
        // Angles that creep (beams of a sweep) and jump (a new telegram, a wrap).
        let mut trig = NearbySinCos::new();
        let mut worst: f64 = 0.0;
        for i in 0..20_000 {
            let angle = (i as f64 * 1.7e-4) % 7.0 - 3.0 + if i % 997 == 0 { 1.0 } else { 0.0 };
            let (s, c) = trig.sin_cos(angle);
            // A pure function of the angle: the calls before do not matter.
            assert_eq!((s, c), NearbySinCos::new().sin_cos(angle));
            let (s0, c0) = angle.sin_cos();
            worst = worst.max((s - s0).abs()).max((c - c0).abs());
        }
        assert!(worst < 1e-15, "{worst}");
        // The hint never changes a value, whatever order the times come in.
        let t: Vec<f64> = (0..50)
            .map(|k| k as f64 * 0.04 + (k % 3) as f64 * 1e-3)
            .collect();
        let alpha: Vec<f64> = (0..50).map(|k| (k * k) as f64 * 0.1).collect();
        let (t_last, alpha_last) = (t[49], alpha[49]);
        let source = AlphaSource::Samples { t, alpha };
        let mut segment = 0;
        for i in 0..5000 {
            let t = ((i * 7919) % 5000) as f64 * 4.0e-4 - 0.01;
            let fresh = source.at(t, &mut 0);
            assert_eq!(source.at(t, &mut segment), fresh, "t = {t}");
            if i % 2 == 0 {
                let t = t + 1e-5;
                assert_eq!(source.at(t, &mut segment), source.at(t, &mut 0));
            }
        }
        assert_eq!(
            source.at(t_last, &mut segment),
            Some(alpha_last),
            "the last sample"
        );
        assert_eq!(
            source.at(t_last + 1e-9, &mut segment),
            None,
            "never extrapolated"
        );
    }

    #[test]
    fn equation_1_closed_form() {
        // One beam per case, constant rate: compare with the formula written out by hand.
        let (rho, theta, t, r, alpha0, rate) = (4.0f64, 37.5f64, 2.5f64, 0.0168, 10.0, 12.0);
        let p_l = Vector3::new(
            0.0,
            rho * theta.to_radians().cos(),
            rho * theta.to_radians().sin(),
        );
        let mut cloud = PointCloud::from_points(Frame::Lidar, &[p_l, p_l]);
        cloud.time_s = Some(vec![2.0, t].into());
        cloud.range_m = Some(vec![rho as f32; 2].into());
        let out = deskew(
            json!({ "rate_deg_s": rate, "alpha0_deg": alpha0, "r_m": r, "range_offset_m": 0.01 }),
            Output::cloud(cloud),
        )
        .unwrap();
        let c = out.cloud.unwrap();
        let a = (alpha0 + rate * (t - 2.0)).to_radians();
        let rc = rho - 0.01;
        let (yl, zl) = (rc * theta.to_radians().cos(), rc * theta.to_radians().sin());
        let want = Vector3::new(a.cos() * r - a.sin() * yl, a.sin() * r + a.cos() * yl, zl);
        assert!(
            (c.point(1) - want).norm() < 2e-6,
            "{} vs {want}",
            c.point(1)
        );
        assert!((c.alpha_deg.as_ref().unwrap()[1] as f64 - alpha0 - 6.0).abs() < 1e-5);
        assert!((c.range_m.as_ref().unwrap()[1] as f64 - rc).abs() < 1e-6);
        assert_eq!(c.frame, Frame::Rotation);
    }

    #[test]
    fn the_calibrations_range_slope_is_subtracted_per_beam_angle() {
        let dir = tempfile::tempdir().unwrap();
        let mut cal = Calibration::from_world_from_rotation(nalgebra::Matrix4::identity());
        cal.range_offset_m = 0.01;
        cal.range_offset_slope_m_per_deg = 1e-4;
        let file = dir.path().join("cal.yaml");
        cal.save(&file).unwrap();
        // Straight ahead (90 deg) only the offset is taken off; at 40 deg also 5 mm.
        let rho = 4.0f64;
        let beam = |theta: f64| {
            Vector3::new(0.0, theta.to_radians().cos(), theta.to_radians().sin()) * rho
        };
        let mut cloud = PointCloud::from_points(Frame::Lidar, &[beam(90.0), beam(40.0)]);
        cloud.time_s = Some(vec![0.0, 0.0].into());
        cloud.range_m = Some(vec![rho as f32; 2].into());
        cloud.beam_angle_deg = Some(vec![90.0, 40.0].into());
        let options = json!({ "rate_deg_s": 1.0, "r_m": 0.0, "calibration": file });
        let out = deskew(options.clone(), Output::cloud(cloud.clone())).unwrap();
        let r = out.cloud.unwrap().range_m.clone().unwrap();
        assert!((r[0] as f64 - (rho - 0.01)).abs() < 1e-6, "{}", r[0]);
        assert!(
            (r[1] as f64 - (rho - 0.01 + 0.005)).abs() < 1e-6,
            "{}",
            r[1]
        );
        // Without beam angles the slope cannot be applied: an error, not a silent skip.
        cloud.beam_angle_deg = None;
        let err = deskew(options, Output::cloud(cloud))
            .unwrap_err()
            .to_string();
        assert!(err.contains("beam_angle_deg"), "{err}");
    }

    #[test]
    fn flat_wall_is_flat_with_deskew_and_bent_without() {
        let dir = tempfile::tempdir().unwrap();
        let sw = sweep();
        let cap = sw.write(dir.path(), None);
        let decoded = decode(&cap);
        let out = deskew(
            json!({ "rate_deg_s": sw.rate, "alpha0_deg": sw.alpha0, "r_m": sw.r }),
            decoded.clone(),
        )
        .unwrap();
        let c = out.cloud.unwrap();
        assert!(c.len() > 10_000, "{}", c.len());
        // 1 mm range quantisation is all that is left.
        let flat = wall_error(&c, sw.wall_x);
        assert!(flat < 0.001, "deskewed wall off by {flat} m");
        // One alpha per telegram (its stamp) instead: the wall bends by ~15 mm at the far end.
        let mut no_time = (*decoded.cloud.clone().unwrap()).clone();
        let table = decoded.scans.clone().unwrap();
        let si = no_time.scan_index.clone().unwrap();
        no_time.time_s = Some(
            si.iter()
                .map(|&k| table.scans[k as usize].time_s)
                .collect::<Vec<_>>()
                .into(),
        );
        let skewed = deskew(
            json!({ "rate_deg_s": sw.rate, "alpha0_deg": sw.alpha0, "r_m": sw.r }),
            Output::cloud(no_time),
        )
        .unwrap();
        let bent = wall_error(&skewed.cloud.unwrap(), sw.wall_x);
        assert!(
            bent > 0.005,
            "without deskew the wall is off by only {bent} m"
        );
    }

    #[test]
    fn encoder_log_and_time_offset() {
        let dir = tempfile::tempdir().unwrap();
        let mut sw = sweep();
        sw.offset = 0.0021;
        let cap = sw.write(dir.path(), None);
        // Encoder log sampled every 7 ms across the sweep and beyond; the platform turns
        // uniformly, so linear interpolation is exact.
        let log = dir.path().join("enc.csv");
        let t0 = sw.t0_us as f64;
        let mut text = String::from("time_us,alpha_deg\n");
        for k in 0..250 {
            let t_us = t0 - 5000.0 + 7000.0 * k as f64;
            text += &format!("{t_us},{}\n", sw.alpha(t_us * 1e-6));
        }
        std::fs::write(&log, text).unwrap();
        let flat = deskew(
            json!({ "encoder_log": log, "time_offset_s": sw.offset }),
            decode(&cap),
        )
        .unwrap();
        assert_eq!(flat.summary["alpha_source"], "encoder_log");
        assert_eq!(flat.summary["dropped_outside_samples"], 0);
        assert!(wall_error(&flat.cloud.unwrap(), sw.wall_x) < 0.001);
        // Ignoring the 2.1 ms offset puts every beam 0.025 deg off: measurable at 5 m.
        let off = deskew(json!({ "encoder_log": log }), decode(&cap)).unwrap();
        assert!(wall_error(&off.cloud.unwrap(), sw.wall_x) > 0.0015);
    }

    #[test]
    fn encoder_block_unwraps_and_never_extrapolates() {
        let dir = tempfile::tempdir().unwrap();
        let sw = sweep();
        let tpr = 3_600_000.0;
        let cap = sw.write(dir.path(), Some(tpr));
        let opts = json!({ "ticks_per_rev": tpr, "zero_ticks": ENCODER_ZERO, "r_m": sw.r, "max_drop_share": 0.05 });
        let out = deskew(opts.clone(), decode(&cap)).unwrap();
        assert_eq!(out.summary["alpha_source"], "encoder_block");
        // The last telegram's beams after its stamp have no later sample: dropped.
        let last_scan_beams =
            out.summary["beams"].as_u64().unwrap() - out.summary["points"].as_u64().unwrap();
        assert_eq!(
            out.summary["dropped_outside_samples"].as_u64().unwrap(),
            last_scan_beams
        );
        assert!(last_scan_beams > 0);
        let c = out.cloud.unwrap();
        let si = c.scan_index.as_ref().unwrap();
        assert!(si.iter().all(|&k| k < 59));
        // Ticks started just below the u32 wrap and crossed it; alpha is continuous.
        assert!(
            wall_error(&c, sw.wall_x) < 0.0012,
            "{}",
            wall_error(&c, sw.wall_x)
        );
        // Those beams do not count against the limit (one telegram in 60 is more than the
        // default 1%): no fault, no error, no warning.
        let mut strict = opts;
        strict["max_drop_share"] = json!(0.01);
        let out = deskew(strict, decode(&cap)).unwrap();
        assert!(out.warnings.is_empty(), "{:?}", out.warnings);
        assert_eq!(
            out.summary["dropped_after_last_encoder_stamp"],
            out.summary["dropped_outside_samples"]
        );
    }

    #[test]
    fn options_and_logs_are_checked() {
        let bad = |v: serde_json::Value, what: &str| {
            let cfg: DeskewConfig = serde_json::from_value(v).unwrap();
            let e = Deskew::new(cfg, &BuildContext::default())
                .err()
                .unwrap()
                .to_string();
            assert!(e.contains(what), "{e}");
        };
        bad(json!({}), "no platform angle source");
        bad(json!({ "rate_deg_s": 1.0, "sign": 2 }), "`sign`");
        bad(
            json!({ "rate_deg_s": 1.0, "range_offset_m": 0.1, "calibration": "c.yaml" }),
            "not both",
        );
        bad(json!({ "encoder_log": "/nonexistent.csv" }), "no such file");
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("e.csv");
        std::fs::write(&p, "time_us,alpha_deg\n1,0\n2,x\n").unwrap();
        let e = read_encoder_log(&p).err().unwrap().to_string();
        assert!(e.contains("line 3:3") && e.contains("\"x\""), "{e}");
        std::fs::write(&p, "time_us,alpha_deg\n2,0\n2,1\n").unwrap();
        assert!(read_encoder_log(&p)
            .err()
            .unwrap()
            .to_string()
            .contains("line 3:1"));
        std::fs::write(&p, "t,a\n").unwrap();
        assert!(read_encoder_log(&p)
            .err()
            .unwrap()
            .to_string()
            .contains("header"));
    }

    /// An encoder log of the test sweep's platform (rate deg/s from alpha0), every 10 ms over
    /// its whole time line, with `edit` applied to the angles.
    fn encoder_log(
        dir: &Path,
        sw: &Sweep,
        decoded: &Output,
        edit: impl Fn(usize, f64) -> f64,
    ) -> PathBuf {
        let times = decoded.cloud.as_ref().unwrap().time_s.clone().unwrap();
        let (t0, t1) = times
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &t| {
                (a.min(t), b.max(t))
            });
        let mut text = String::from("time_us,alpha_deg\n");
        let first = (t0 * 1e6) as i64 - 20_000;
        for (k, us) in (first..(t1 * 1e6) as i64 + 20_000)
            .step_by(10_000)
            .enumerate()
        {
            let alpha = sw.alpha0 + sw.rate * (us as f64 * 1e-6 - t0);
            text += &format!("{us},{}\n", edit(k, alpha));
        }
        let p = dir.join("encoder.csv");
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn an_implausible_encoder_log_is_an_error_or_a_warning_naming_its_line() {
        let dir = tempfile::tempdir().unwrap();
        let sw = sweep();
        let decoded = decode(&sw.write(dir.path(), None));
        let run = |log: PathBuf, extra: serde_json::Value| {
            let mut opts =
                json!({ "angle_source": "encoder_log", "encoder_log": log, "r_m": sw.r });
            opts.as_object_mut()
                .unwrap()
                .extend(extra.as_object().unwrap().clone());
            deskew(opts, decoded.clone())
        };
        // A good log: no warning.
        let good = run(encoder_log(dir.path(), &sw, &decoded, |_, a| a), json!({})).unwrap();
        assert!(good.warnings.is_empty(), "{:?}", good.warnings);
        // One sample 90 deg off: an error at its line (header = line 1, sample k = line k + 2).
        let spike = encoder_log(dir.path(), &sw, &decoded, |k, a| {
            if k == 30 {
                a + 90.0
            } else {
                a
            }
        });
        let e = run(spike, json!({})).unwrap_err().to_string();
        assert!(
            e.contains("line 32") && e.contains("max_rate_deg_s") && e.contains("spike"),
            "{e}"
        );
        // Wrapped at 360 (the sweep crosses 0 deg when shifted by -alpha0).
        let wrapped = encoder_log(dir.path(), &sw, &decoded, |_, a| {
            (a - sw.alpha0 - 1.0).rem_euclid(360.0)
        });
        let e = run(wrapped, json!({})).unwrap_err().to_string();
        assert!(e.contains("wrapped at 360"), "{e}");
        // Radians: a warning.
        let radians = encoder_log(dir.path(), &sw, &decoded, |_, a| a.to_radians());
        let out = run(radians, json!({ "max_drop_share": 1.0 })).unwrap();
        assert!(
            out.warnings.iter().any(|w| w.contains("radians")),
            "{:?}",
            out.warnings
        );
        // A small glitch, under the speed limit: a warning naming where.
        let glitch = encoder_log(
            dir.path(),
            &sw,
            &decoded,
            |k, a| if k == 40 { a + 0.3 } else { a },
        );
        let out = run(glitch, json!({})).unwrap();
        assert!(
            out.warnings
                .iter()
                .any(|w| w.contains("line 42") && w.contains("max_rate_change_deg_s")),
            "{:?}",
            out.warnings
        );
        // The limit is an option: raised, the spike passes (as a glitch warning).
        let spike = encoder_log(dir.path(), &sw, &decoded, |k, a| {
            if k == 30 {
                a + 90.0
            } else {
                a
            }
        });
        let out = run(spike, json!({ "max_rate_deg_s": 100000.0 })).unwrap();
        assert!(!out.warnings.is_empty());
    }

    #[test]
    fn beams_outside_the_samples_are_a_warning() {
        let dir = tempfile::tempdir().unwrap();
        let sw = sweep();
        let decoded = decode(&sw.write(dir.path(), None));
        // The log ends before the sweep does: a few percent of the beams have no angle.
        let full = encoder_log(dir.path(), &sw, &decoded, |_, a| a);
        let text = std::fs::read_to_string(&full).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        std::fs::write(&full, lines[..lines.len() - 8].join("\n")).unwrap();
        let opts = json!({ "angle_source": "encoder_log", "encoder_log": full, "r_m": sw.r, "max_drop_share": 0.5 });
        let out = deskew(opts, decoded).unwrap();
        assert!(
            out.warnings
                .iter()
                .any(|w| w.contains("lie outside the encoder_log samples")),
            "{:?}",
            out.warnings
        );
    }

    #[test]
    fn the_angle_source_is_an_explicit_choice() {
        let dir = tempfile::tempdir().unwrap();
        let sw = sweep();
        let decoded = decode(&sw.write(dir.path(), Some(3.6e6)));
        let build = |opts: serde_json::Value| {
            Deskew::new(
                serde_json::from_value(opts).unwrap(),
                &BuildContext::default(),
            )
        };
        let err = |opts| build(opts).err().unwrap().to_string();
        assert!(err(json!({})).contains("no platform angle source"));
        assert!(err(json!({ "angle_source": "rate" })).contains("needs `rate_deg_s`"));
        assert!(
            err(json!({ "angle_source": "encoder_block", "ticks_per_rev": 3.6e6 }))
                .contains("zero_ticks")
        );
        let both = err(
            json!({ "angle_source": "rate", "rate_deg_s": 1.0, "ticks_per_rev": 3.6e6, "zero_ticks": 0 }),
        );
        assert!(both.contains("`ticks_per_rev` (another source)"), "{both}");
        assert!(err(json!({ "rate_deg_s": 500.0 })).contains("max_rate_deg_s"));
        // Under validate a missing source is left to the run (the plan shows it as a warning).
        let ctx = BuildContext {
            validate_only: true,
            ..Default::default()
        };
        assert!(Deskew::new(serde_json::from_value(json!({})).unwrap(), &ctx).is_ok());
        assert_eq!(ctx.deferred.lock().unwrap().len(), 1);
        // A standing scanner: rate 0, every beam at alpha0.
        let out = deskew(
            json!({ "angle_source": "rate", "rate_deg_s": 0.0, "alpha0_deg": 5.0 }),
            decoded.clone(),
        )
        .unwrap();
        let a = out.cloud.unwrap().alpha_deg.clone().unwrap();
        assert!(a.iter().all(|&x| x == 5.0));
        // The encoder block: the last telegram's beams after its stamp are no news.
        let out = deskew(
            json!({ "angle_source": "encoder_block", "ticks_per_rev": 3.6e6, "zero_ticks": ENCODER_ZERO, "r_m": sw.r }),
            decoded,
        )
        .unwrap();
        assert!(out.warnings.is_empty(), "{:?}", out.warnings);
        assert!(
            out.summary["dropped_after_last_encoder_stamp"]
                .as_u64()
                .unwrap()
                > 0
        );
    }
}
