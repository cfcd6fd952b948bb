//! `deskew` while the sweep is recorded: each scan's beams are placed in R as soon as their
//! platform angles are known for good.
//!
//! With the telegram encoder block, a beam's alpha is interpolated between the encoder
//! samples of the telegram stamps around its time, so a scan waits until a later sample
//! exists (the next telegram); with an encoder log or a constant rate every scan is placed
//! at once. At the end the platform-angle source is rebuilt from the whole input exactly as
//! the batch stage builds it and compared with the one used; any difference (or an upstream
//! revision that touches a scan) redoes what it affects, so the result is the batch stage's.

use std::ops::Range;
use std::path::Path;
use std::sync::Arc;

use bedscan_pipeline::stream::{scan_rows, Delta, Feed, Finished, Revised, StreamingStage};
use bedscan_pipeline::{Input, Output, PointCloud, ScanInfo, StageError};

use super::{read_encoder_log, AlphaSource, AngleSource, Deskew, Deskewed};

/// Rows waiting for their platform angles: one scan's rows (of the whole input).
struct Waiting {
    scan: u32,
    rows: PointCloud,
    base: usize,
}

pub(super) struct DeskewStream {
    stage: Arc<Deskew>,
    /// The platform-angle source as known so far (`None`: a rate whose first telegram has
    /// not arrived yet).
    source: Option<AlphaSource>,
    /// Encoder-block samples come with the scan table.
    from_encoder_block: bool,
    waiting: Vec<Waiting>,
    /// Runs deskewed so far: scans and their result.
    runs: Vec<(Range<u32>, Deskewed)>,
    /// Input rows and scans received so far.
    rows_in: usize,
    scans_in: u32,
}

impl DeskewStream {
    /// `None` when the options need what a stream cannot give before its end.
    pub(super) fn new(stage: Arc<Deskew>) -> Result<Self, StageError> {
        let c = &stage.config;
        let (source, from_encoder_block) = if stage.source == AngleSource::EncoderLog {
            let (t, alpha) = read_encoder_log(Path::new(&c.encoder_log))?;
            (Some(AlphaSource::Samples { t, alpha }), false)
        } else if stage.source == AngleSource::EncoderBlock {
            (
                Some(AlphaSource::Samples {
                    t: Vec::new(),
                    alpha: Vec::new(),
                }),
                true,
            )
        } else {
            (None, false)
        };
        Ok(DeskewStream {
            stage,
            source,
            from_encoder_block,
            waiting: Vec::new(),
            runs: Vec::new(),
            rows_in: 0,
            scans_in: 0,
        })
    }

    /// Adds the samples (or the rate's start) that new scan-table entries bring.
    fn take_scans(&mut self, scans: &[ScanInfo]) -> Result<(), StageError> {
        let c = &self.stage.config;
        for s in scans {
            if self.from_encoder_block {
                let (Some(ticks), Some(AlphaSource::Samples { t, alpha })) =
                    (s.encoder_ticks, self.source.as_mut())
                else {
                    continue;
                };
                if t.last().is_some_and(|&prev| s.time_s <= prev) {
                    // The batch stage fails on it, naming the telegram: it will, at the end.
                    return Err(StageError::failed(format!(
                        "telegram {}: stamp {} s does not increase",
                        s.telegram_index, s.time_s
                    )));
                }
                let tpr = c.ticks_per_rev.expect("encoder block source");
                t.push(s.time_s);
                alpha.push(
                    c.sign as f64 * (ticks - c.zero_ticks.unwrap_or_default()) as f64 * 360.0 / tpr,
                );
            } else if self.source.is_none() {
                if let Some(rate) = c.rate_deg_s {
                    self.source = Some(AlphaSource::Rate {
                        alpha0: c.alpha0_deg,
                        rate,
                        t0: s.time_s + c.time_offset_s,
                    });
                }
            }
        }
        self.scans_in += scans.len() as u32;
        Ok(())
    }

    /// Can every beam of `rows` be placed for good with the source as known now? Past the
    /// last encoder sample a later one may still come; at or before it nothing changes.
    fn ready(&self, rows: &PointCloud) -> bool {
        match &self.source {
            None => false,
            Some(AlphaSource::Rate { .. }) => true,
            Some(AlphaSource::Samples { t, .. }) if !self.from_encoder_block => !t.is_empty(),
            Some(AlphaSource::Samples { t, .. }) => {
                let Some(&last) = t.last() else {
                    return false;
                };
                let offset = self.stage.config.time_offset_s;
                let times = rows.time_s.as_ref().expect("checked on arrival");
                // NaN times never get an angle: they do not hold a scan back.
                t.len() >= 2 && times.iter().all(|&b| b.is_nan() || b + offset < last)
            }
        }
    }
}

fn same_source(a: &AlphaSource, b: &AlphaSource) -> bool {
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    match (a, b) {
        (AlphaSource::Samples { t, alpha }, AlphaSource::Samples { t: t2, alpha: a2 }) => {
            bits(t) == bits(t2) && bits(alpha) == bits(a2)
        }
        (
            AlphaSource::Rate { alpha0, rate, t0 },
            AlphaSource::Rate {
                alpha0: a2,
                rate: r2,
                t0: t2,
            },
        ) => bits(&[*alpha0, *rate, *t0]) == bits(&[*a2, *r2, *t2]),
        _ => false,
    }
}

impl StreamingStage for DeskewStream {
    fn push(&mut self, feed: Feed<'_>) -> Result<Delta, StageError> {
        let Feed::Delta(delta) = feed else {
            return Err(StageError::input("deskew takes a cloud, not bytes"));
        };
        self.take_scans(&delta.scans)?;
        if let Some(rows) = &delta.rows {
            self.stage.columns(rows)?;
            self.stage.check_beam_angles(rows)?;
            for scan in delta.row_scans.clone() {
                let local = scan_rows(rows, scan..scan + 1);
                let part = if local.len() == rows.len() {
                    (**rows).clone()
                } else {
                    let idx: Vec<u32> = (local.start as u32..local.end as u32).collect();
                    rows.select(&idx)
                };
                self.waiting.push(Waiting {
                    scan,
                    base: self.rows_in,
                    rows: part,
                });
                self.rows_in += local.len();
            }
        }
        let ready = self
            .waiting
            .iter()
            .take_while(|w| self.ready(&w.rows))
            .count();
        if ready == 0 {
            return Ok(Delta {
                scans: delta.scans.clone(),
                ..Default::default()
            });
        }
        let source = self.source.as_ref().expect("ready scans have a source");
        let mut out = Vec::with_capacity(ready);
        for w in self.waiting.drain(..ready) {
            let run = self.stage.deskew_rows(&w.rows, w.base, source);
            out.push((w.scan..w.scan + 1, run));
        }
        let scans = out[0].0.start..out[out.len() - 1].0.end;
        let parts: Vec<&PointCloud> = out.iter().map(|(_, r)| &r.cloud).collect();
        let rows = PointCloud::concat(bedscan_pipeline::Frame::Rotation, &parts);
        self.runs.extend(out);
        Ok(Delta {
            row_scans: scans,
            rows: Some(Arc::new(rows)),
            scans: delta.scans.clone(),
        })
    }

    fn finish(self: Box<Self>, input: &Input, upstream: &Revised) -> Result<Finished, StageError> {
        let stage = &self.stage;
        let cloud = input.cloud()?;
        let table = input.scans_opt();
        // The batch stage's checks and source, from the whole input.
        let (times, _) = stage.columns(cloud)?;
        let (source, source_name, warnings) =
            stage.alpha_source(times, table.map(|t| t.as_ref()))?;
        stage.check_beam_angles(cloud)?;
        // As the batch stage: the checks' warnings are the stage's warnings.
        let output = |out: PointCloud, summary: serde_json::Value| {
            let warnings = serde_json::from_value(summary["warnings"].clone()).unwrap_or_default();
            let mut o = Output::cloud(out).with_summary(summary);
            o.warnings = warnings;
            o.scans = table.map(Arc::clone);
            o
        };
        let guessed = self
            .source
            .as_ref()
            .is_some_and(|s| same_source(s, &source));
        // Each run must be the rows its scans have in the whole input.
        let aligned = self
            .runs
            .iter()
            .all(|(scans, run)| scan_rows(cloud, scans.clone()) == run.rows);
        if !guessed || !aligned || *upstream == Revised::All {
            let all = stage.deskew_rows(cloud, 0, &source);
            let (out, summary) = stage.assemble(
                cloud,
                table.map(|t| &**t),
                &source,
                &source_name,
                warnings.clone(),
                vec![all],
            )?;
            return Ok(Finished {
                output: output(out, summary),
                revised: Revised::All,
            });
        }
        let mut revised = Vec::new();
        let mut runs = Vec::with_capacity(self.runs.len() + 1);
        for (scans, run) in self.runs {
            if upstream.touches(&scans) {
                let rows = cloud_rows(cloud, run.rows.clone());
                runs.push(stage.deskew_rows(&rows, run.rows.start, &source));
                revised.extend(scans);
            } else {
                runs.push(run);
            }
        }
        // The scans still waiting and any the pushes did not bring, from the whole input.
        let done = runs.last().map_or(0, |r| r.rows.end);
        if done < cloud.len() || runs.is_empty() {
            let rows = cloud_rows(cloud, done..cloud.len());
            runs.push(stage.deskew_rows(&rows, done, &source));
        }
        let (out, summary) = stage.assemble(
            cloud,
            table.map(|t| &**t),
            &source,
            &source_name,
            warnings,
            runs,
        )?;
        Ok(Finished {
            output: output(out, summary),
            revised: if revised.is_empty() {
                Revised::None
            } else {
                Revised::Scans(revised)
            },
        })
    }
}

/// Rows `range` of a cloud (the whole cloud shared, a part gathered).
fn cloud_rows(cloud: &PointCloud, range: Range<usize>) -> PointCloud {
    if range == (0..cloud.len()) {
        return cloud.clone();
    }
    let idx: Vec<u32> = (range.start as u32..range.end as u32).collect();
    cloud.select(&idx)
}

#[cfg(test)]
mod tests {
    use super::*;
    use bedscan_pipeline::{BuildContext, Frame, Stage};

    fn stream() -> DeskewStream {
        let config =
            serde_json::from_value(serde_json::json!({ "ticks_per_rev": 3600.0, "zero_ticks": 0 }))
                .unwrap();
        DeskewStream::new(Arc::new(
            Deskew::new(config, &BuildContext::default()).unwrap(),
        ))
        .unwrap()
    }

    fn sample(k: u64, time_s: f64) -> ScanInfo {
        ScanInfo {
            telegram_index: k,
            byte_offset: 0,
            time_s,
            beam_dt_s: 0.0,
            encoder_ticks: Some(k as i64 * 100),
            layer: 0,
            elevation_deg: 0.0,
        }
    }

    fn rows(times: &[f64]) -> PointCloud {
        let n = times.len();
        let mut c = PointCloud::from_xyz(Frame::Lidar, vec![0.0; n], vec![1.0; n], vec![0.0; n]);
        c.time_s = Some(times.to_vec().into());
        c
    }

    #[test]
    fn a_beam_waits_until_a_sample_lies_after_it() {
        let mut s = stream();
        s.take_scans(&[sample(0, 1.0)]).unwrap();
        assert!(!s.ready(&rows(&[0.5])), "one sample cannot interpolate");
        s.take_scans(&[sample(1, 2.0)]).unwrap();
        assert!(s.ready(&rows(&[0.5, 1.5, 1.999])));
        // At the last sample itself the batch stage may interpolate toward a later one: wait.
        assert!(!s.ready(&rows(&[1.5, 2.0])));
        assert!(
            s.ready(&rows(&[f64::NAN, 1.0])),
            "a NaN time never gets an angle"
        );
        let back = s.take_scans(&[sample(2, 1.5)]).unwrap_err().to_string();
        assert!(
            back.contains("telegram 2") && back.contains("does not increase"),
            "{back}"
        );
    }
}
