//! `decode_sick` while the capture is recorded: each telegram is decoded as soon as its last
//! byte arrives ([`StreamDecoder`]) and its beams become rows in L at once.
//!
//! A beam's time needs the scan period, which the batch stage takes as the median over the
//! whole capture. Here each run of scans is built with the median of the periods seen so far
//! (a scan waits until one period is known); at the end the capture's median is computed as
//! the batch stage computes it, and every run built with another value is rebuilt and
//! reported as revised, so the result is the batch stage's whatever the stream did.
//!
//! The same holds for what the whole capture decides ([`ScanContext`]: the device and how
//! its layer field reads, e.g. an MRS1000 known by its layer values, the minimum range, the
//! echo columns): a run is built with the context of the scans so far (without the
//! start-up answers, which the decoder gives at the end), and at the end every run built
//! with a context that builds differently from the capture's is rebuilt. A context or a
//! build that fails while streaming stops the streaming build; the rest is built at the end,
//! where the capture's own context gives the batch stage's error.

use std::sync::Arc;

use bedscan_pipeline::stream::{Delta, Feed, Finished, Revised, StreamingStage};
use bedscan_pipeline::{Frame, Input, PointCloud, ScanTable, StageError};
use bedscan_sick::device::DeviceAnswers;
use bedscan_sick::{Capture, ScanRecord, StreamDecoder};

use super::{
    median_scan_period_s, period_between, BuildCounts, BuiltScans, DecodeSick, ScanContext,
};

/// A run of consecutive scans built with one scan period.
struct Run {
    first: u32,
    period: Option<f64>,
    context: ScanContext,
    built: BuiltScans,
}

pub(super) struct DecodeStream {
    stage: Arc<DecodeSick>,
    decoder: StreamDecoder,
    /// Every scan kept so far: the median needs them all, and a revised run is rebuilt from
    /// them. They hold the ranges once, decoded (the raw bytes are not kept).
    scans: Vec<ScanRecord>,
    /// The periods between consecutive scans so far, sorted.
    periods: Vec<f64>,
    runs: Vec<Run>,
    /// Scans built (in `runs`) so far.
    built: usize,
    /// A context or a build failed while streaming: the rest is built at the end.
    deferred: bool,
}

impl DecodeStream {
    pub(super) fn new(stage: Arc<DecodeSick>) -> Self {
        let decoder = StreamDecoder::new(&stage.options());
        DecodeStream {
            stage,
            decoder,
            scans: Vec::new(),
            periods: Vec::new(),
            runs: Vec::new(),
            built: 0,
            deferred: false,
        }
    }

    /// The median of the periods so far, as `median_scan_period_s` takes it.
    fn running_median(&self) -> Option<f64> {
        self.periods.get(self.periods.len() / 2).copied()
    }

    /// Scans `from..` with the context of the scans so far; `None` if that fails.
    fn build(&self, from: usize, period: Option<f64>) -> Option<Run> {
        let first = from as u32;
        let context = self
            .stage
            .context(&self.scans, &DeviceAnswers::default())
            .ok()?;
        let built = self
            .stage
            .build_scans(&self.scans[from..], first, period, &context)
            .ok()?;
        Some(Run {
            first,
            period,
            context,
            built,
        })
    }
}

fn same(a: Option<f64>, b: Option<f64>) -> bool {
    a.map(f64::to_bits) == b.map(f64::to_bits)
}

impl StreamingStage for DecodeStream {
    fn push(&mut self, feed: Feed<'_>) -> Result<Delta, StageError> {
        let Feed::Bytes(bytes) = feed else {
            return Err(StageError::input("decode_sick is a source: it takes bytes"));
        };
        let new = self
            .decoder
            .push(bytes)
            .map_err(|e| self.stage.capture_error(e))?;
        for scan in new {
            if let Some(p) = self
                .scans
                .last()
                .and_then(|prev| period_between(prev, &scan))
            {
                let at = self.periods.partition_point(|q| q.total_cmp(&p).is_lt());
                self.periods.insert(at, p);
            }
            self.scans.push(scan);
        }
        let period = self.running_median();
        if self.deferred || self.built == self.scans.len() || period.is_none() {
            return Ok(Delta::default());
        }
        let Some(run) = self.build(self.built, period) else {
            self.deferred = true;
            return Ok(Delta::default());
        };
        let delta = Delta {
            row_scans: run.first..self.scans.len() as u32,
            rows: Some(Arc::new(run.built.cloud.clone())),
            scans: run.built.table.clone(),
        };
        self.built = self.scans.len();
        self.runs.push(run);
        Ok(delta)
    }

    fn finish(
        self: Box<Self>,
        _input: &Input,
        _upstream: &Revised,
    ) -> Result<Finished, StageError> {
        let DecodeStream {
            stage,
            decoder,
            mut scans,
            mut runs,
            mut built,
            ..
        } = *self;
        let end = decoder.finish().map_err(|e| stage.capture_error(e))?;
        if end.wrapper {
            // Nothing was built from a wrapper: it is decoded only now.
            scans.clear();
            built = 0;
        }
        scans.extend(end.scans);
        let cap = Capture {
            scans,
            stats: end.stats,
            errors: end.errors,
            container: end.container,
            text_log: end.text_log,
            connections: end.connections,
            ignored: end.ignored,
            device: end.device,
        };
        stage.check_scans(&cap)?;
        let context = stage.context(&cap.scans, &cap.device)?;
        let period = median_scan_period_s(&cap.scans);
        let mut revised = Vec::new();
        for run in runs
            .iter_mut()
            .filter(|r| !same(r.period, period) || !r.context.builds_like(&context))
        {
            let n = run.built.table.len();
            let range = run.first as usize..run.first as usize + n;
            run.built =
                stage.build_scans(&cap.scans[range.clone()], run.first, period, &context)?;
            run.period = period;
            revised.extend(range.map(|s| s as u32));
        }
        if built < cap.scans.len() {
            runs.push(Run {
                first: built as u32,
                period,
                built: stage.build_scans(&cap.scans[built..], built as u32, period, &context)?,
                context: context.clone(),
            });
        }
        let parts: Vec<&PointCloud> = runs.iter().map(|r| &r.built.cloud).collect();
        let cloud = PointCloud::concat(Frame::Lidar, &parts);
        let mut counts = BuildCounts::default();
        let mut table = Vec::with_capacity(cap.scans.len());
        for run in &runs {
            counts += &run.built.counts;
            table.extend_from_slice(&run.built.table);
        }
        let table = ScanTable {
            scans: table,
            median_period_s: period,
        };
        let summary = stage.summary(&cap, &context, &counts, &table, period);
        Ok(Finished {
            output: stage.output(&cap, cloud, table, summary)?,
            revised: if revised.is_empty() {
                Revised::None
            } else {
                Revised::Scans(revised)
            },
        })
    }
}
