//! Recording one sweep: every frame the scanner sends goes into the capture file exactly as
//! received, while each scan telegram is decoded just far enough to know when the sweep ends
//! (platform angle or scanner-clock seconds) and whether scans were lost.

use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use bedscan_pipeline::config::Pipeline;
use bedscan_pipeline::yaml::Value;
use bedscan_sick::{decode_frame, DecodeError, Telegram};

use crate::config::{SweepConfig, SweepEnd};
use crate::link::{LinkError, ScannerLink};
use crate::record::{unix_now, SweepStats, Times};

/// `alpha = sign * (ticks - zero_ticks) * 360 / ticks_per_rev`: the truck pipeline's own
/// `deskew` settings, so the sweep ends at the angle the pipeline will compute.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EncoderAngle {
    pub ticks_per_rev: f64,
    pub zero_ticks: i64,
    pub sign: f64,
}

impl EncoderAngle {
    /// From the first `deskew` stage of a loaded pipeline (`None` without `ticks_per_rev`).
    pub fn from_pipeline(pipeline: &Pipeline) -> Option<EncoderAngle> {
        let deskew = pipeline.stages.iter().find(|s| s.type_name == "deskew")?;
        let number = |key: &str| match deskew.options.get(key).map(|n| &n.value) {
            Some(Value::Int(i)) => Some(*i as f64),
            Some(Value::Float(x)) => Some(*x),
            _ => None,
        };
        let ticks_per_rev = number("ticks_per_rev")?;
        let zero_ticks = match deskew.options.get("zero_ticks").map(|n| &n.value) {
            Some(Value::Int(i)) => *i,
            Some(Value::Float(x)) => *x as i64,
            _ => 0,
        };
        Some(EncoderAngle {
            ticks_per_rev,
            zero_ticks,
            sign: number("sign").unwrap_or(1.0),
        })
    }

    pub fn alpha_deg(&self, ticks: i64) -> f64 {
        self.sign * (ticks - self.zero_ticks) as f64 * 360.0 / self.ticks_per_rev
    }
}

/// Why a sweep failed.
#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    #[error("{0}")]
    Link(#[from] LinkError),
    #[error("the scanner's stream stalled: no telegram for {0:.1} s (sweep.stall_timeout_s) after {1} scans (the connection is re-opened)")]
    Stalled(f64, u64),
    #[error("the sweep did not end within {0:.0} s (sweep.max_seconds): {1}")]
    TooLong(f64, String),
    #[error("{lost} of {expected} scans were lost or unreadable ({:.1}%), above sweep.max_loss_fraction ({:.1}%): the capture is incomplete{}", 100.0 * *lost as f64 / *expected as f64, 100.0 * limit, first_bad.as_ref().map(|b| format!("; the first unreadable is {b}")).unwrap_or_default())]
    Loss {
        lost: u64,
        expected: u64,
        limit: f64,
        /// The first frame that did not decode (index, offset, why).
        first_bad: Option<String>,
    },
    #[error("scan telegram {0} has no encoder block, but sweep.until_alpha_deg needs the platform angle from it: enable the encoder output (LMDscandatacfg) or end sweeps by `seconds`")]
    NoEncoder(u64),
    #[error("cannot write the capture: {0}")]
    Write(String),
    #[error("the station is stopping")]
    Stopping,
}

/// Unwraps a counter of `BITS` bits the way the decoder does (first value kept, then
/// signed steps), so angles and times match the pipeline's.
#[derive(Default)]
struct Unwrap {
    last: Option<(u32, i64)>,
}

impl Unwrap {
    fn push(&mut self, raw: u32, bits: u32) -> (i64, i64) {
        let (value, step) = match self.last {
            None => (raw as i64, 0),
            Some((prev, v)) => {
                let shift = 64 - bits;
                let d = ((raw as i64 - prev as i64) << shift) >> shift;
                (v + d, d)
            }
        };
        self.last = Some((raw, value));
        (value, step)
    }
}

/// What ends the sweep, with the limits that fail it.
pub struct SweepPlan<'a> {
    pub end: SweepEnd,
    pub angle: Option<EncoderAngle>,
    pub config: &'a SweepConfig,
    pub stop: &'a AtomicBool,
}

/// Records one sweep from an already subscribed link into `out`. `stats` and `times` are
/// filled as frames arrive, so a failed sweep still says how far it got; `progress` sees
/// the stats every 25 scans.
pub fn record(
    link: &mut dyn ScannerLink,
    plan: &SweepPlan<'_>,
    out: &mut dyn Write,
    stats: &mut SweepStats,
    times: &mut Times,
    progress: &mut dyn FnMut(&SweepStats),
) -> Result<(), SweepError> {
    let started = Instant::now();
    let stall = Duration::from_secs_f64(plan.config.stall_timeout_s);
    let max_wall = Duration::from_secs_f64(plan.config.max_seconds);
    let mut last_frame = Instant::now();
    let (mut counter, mut stamp, mut ticks) =
        (Unwrap::default(), Unwrap::default(), Unwrap::default());
    let mut first_time_us = None;
    let mut direction = 0.0;
    let mut unreadable_since_scan = 0u64;
    loop {
        if plan.stop.load(Ordering::Relaxed) {
            return Err(SweepError::Stopping);
        }
        let elapsed = started.elapsed();
        if elapsed >= max_wall {
            let reached = match (plan.end, stats.last_alpha_deg) {
                (SweepEnd::UntilAlphaDeg(a), Some(last)) => {
                    format!("the platform reached {last:.2} deg, not {a} deg")
                }
                (SweepEnd::UntilAlphaDeg(a), None) => {
                    format!("no platform angle yet (until {a} deg)")
                }
                (SweepEnd::Seconds(s), _) => format!("{:.2} of {s} s of scans", stats.seconds),
            };
            return Err(SweepError::TooLong(plan.config.max_seconds, reached));
        }
        let wait = (stall.saturating_sub(last_frame.elapsed()))
            .min(max_wall - elapsed)
            .min(Duration::from_millis(250)); // wake up to notice a stop request
        let Some(frame) = link.next_frame(wait)? else {
            if last_frame.elapsed() >= stall {
                return Err(SweepError::Stalled(
                    plan.config.stall_timeout_s,
                    stats.scans,
                ));
            }
            continue;
        };
        last_frame = Instant::now();
        let now = unix_now();
        out.write_all(&frame)
            .map_err(|e| SweepError::Write(e.to_string()))?;
        stats.bytes += frame.len() as u64;
        stats.frames += 1;
        times.last_telegram_unix_s = Some(now);
        let scan = match decode_frame(&frame) {
            Ok((_, Telegram::Scan(scan))) => scan,
            Ok((_, Telegram::Other { .. })) => continue,
            Err(e) => {
                stats.bad_frames += 1;
                unreadable_since_scan += 1;
                if stats.first_bad_frame.is_none() {
                    let at = DecodeError {
                        telegram_index: stats.frames - 1,
                        byte_offset: stats.bytes - frame.len() as u64 + e.offset as u64,
                        location: None,
                        line_column: None,
                        kind: e.kind,
                    };
                    stats.first_bad_frame = Some(at.to_string());
                }
                continue;
            }
        };
        stats.scans += 1;
        if times.first_telegram_unix_s.is_none() {
            times.first_telegram_unix_s = Some(now);
        }
        let (_, step) = counter.push(scan.scan_counter as u32, 16);
        if step > 1 {
            // An unreadable frame in the gap is one of the missing scans: counted once, as
            // unreadable.
            stats.scans_missing += ((step - 1) as u64).saturating_sub(unreadable_since_scan);
        }
        unreadable_since_scan = 0;
        let (time_us, _) = stamp.push(scan.time_since_startup_us, 32);
        let t0 = *first_time_us.get_or_insert(time_us);
        stats.seconds = (time_us - t0) as f64 * 1e-6;
        if let Some(angle) = plan.angle {
            if let Some(enc) = scan.encoders.first() {
                let (t, _) = ticks.push(enc.position, 32);
                let alpha = angle.alpha_deg(t);
                stats.first_alpha_deg.get_or_insert(alpha);
                stats.last_alpha_deg = Some(alpha);
            } else if matches!(plan.end, SweepEnd::UntilAlphaDeg(_)) {
                return Err(SweepError::NoEncoder(stats.frames - 1));
            }
        }
        if stats.scans.is_multiple_of(25) {
            progress(stats);
        }
        let done = match plan.end {
            SweepEnd::Seconds(s) => stats.seconds >= s,
            SweepEnd::UntilAlphaDeg(target) => {
                let (first, last) = (
                    stats.first_alpha_deg.unwrap_or(0.0),
                    stats.last_alpha_deg.unwrap_or(0.0),
                );
                if direction == 0.0 {
                    direction = if target >= first { 1.0 } else { -1.0 };
                }
                direction * (last - target) >= 0.0
            }
        };
        if done {
            break;
        }
    }
    out.flush().map_err(|e| SweepError::Write(e.to_string()))?;
    let lost = stats.scans_missing + stats.bad_frames;
    let expected = stats.scans + lost;
    if expected > 0 && lost as f64 > plan.config.max_loss_fraction * expected as f64 {
        return Err(SweepError::Loss {
            lost,
            expected,
            limit: plan.config.max_loss_fraction,
            first_bad: stats.first_bad_frame.clone(),
        });
    }
    Ok(())
}
