//! truth.json: what a perfect pipeline would report for a simulated recording.

use std::collections::BTreeMap;
use std::path::Path;

use bedscan_pipeline::calibration::Rows4;
use bedscan_pipeline::measurement::BedFigures;
use serde::{Deserialize, Serialize};

use crate::error::SimError;

/// Everything known exactly about a simulation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    /// Scene name.
    pub scene: String,
    /// Seed the simulation ran with.
    pub seed: u64,
    /// p_W = world_from_rotation * p_R, metres (W as frames.md builds it).
    pub world_from_rotation: Rows4,
    /// Its inverse (the paper's printed T).
    pub rotation_from_world: Rows4,
    /// Scanner settings a pipeline needs.
    pub sensor: SensorTruth,
    /// How alpha is recorded and how to read it.
    pub encoder: EncoderTruth,
    /// The platform's true motion.
    pub platform: PlatformTruth,
    /// What happened to the beams.
    pub counts: Counts,
    /// The calibration planes, for calibration scenes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration_target: Option<TargetTruth>,
    /// The bed of the (first) truck, under the measurement report's keys.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bed: Option<BedTruth>,
    /// Beds of further trucks, same keys.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub other_beds: Vec<BedTruth>,
    /// File next to truth.json with the true label of every beam: one byte (LAS class, 0 =
    /// no echo, 7 = dust) per beam, in telegram order, `sensor.beams` per telegram; a
    /// decoded point's label is at `scan_index * beams + beam_index`.
    #[serde(default)]
    pub beam_labels_file: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorTruth {
    /// `25hz-0.25deg` or `50hz-0.5deg`.
    pub mode: String,
    pub beams: usize,
    pub start_angle_deg: f64,
    pub step_deg: f64,
    pub scan_frequency_hz: f64,
    pub scan_period_us: u32,
    pub measurement_frequency_hz: f64,
    pub dialect: String,
    /// Optical centre to rotation axis, metres.
    pub r_m: f64,
    /// frames.md `time_offset`, seconds.
    pub time_offset_s: f64,
    /// Stamp of the first telegram (raw u32, also its value on the unwrapped line).
    pub first_stamp_us: u32,
    /// Stamp of the last telegram on the unwrapped line.
    pub last_stamp_us: u64,
    /// Constant range bias, metres (a calibration's `range_offset_m` should find it).
    pub range_bias_m: f64,
    /// Angle-dependent range bias, metres per degree away from 90 deg.
    pub range_bias_slope_m_per_deg: f64,
    /// Statistical range error, metres.
    pub range_sigma_m: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EncoderTruth {
    /// `csv` or `telegram`.
    pub source: String,
    /// The encoder log's file name next to the capture (csv source).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sample_rate_hz: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tick_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ticks_per_rev: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub zero_ticks: Option<i64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sign: Option<i8>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlatformTruth {
    /// Mean rate, deg/s.
    pub rate_deg_s: f64,
    /// alpha at the first stamp, degrees.
    pub start_angle_deg: f64,
    /// alpha at the last beam, degrees.
    pub end_angle_deg: f64,
    pub duration_s: f64,
    /// Ripple amplitude, deg/s (0 without ripple).
    pub ripple_amplitude_deg_s: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct Counts {
    pub telegrams: usize,
    pub beams: usize,
    /// Beams with a non-zero range.
    pub echoes: usize,
    /// Raw range 0 because nothing was hit within max range (or closer than min range).
    pub no_echo_out_of_range: usize,
    /// Raw range 0 from the random dropout.
    pub no_echo_dropout: usize,
    /// Raw range 0 because no echo of the beam's spot was strong enough to trigger (footprint
    /// model only).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub no_echo_weak: usize,
    /// Echoes from dust.
    pub dust: usize,
    /// Echoes from surfaces, by label name.
    pub by_label: BTreeMap<String, usize>,
}

fn is_zero(v: &usize) -> bool {
    *v == 0
}

/// A calibration plane `normal . p = offset_m`, normal toward the sensor.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlaneTruth {
    pub normal: [f64; 3],
    pub offset_m: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TargetTruth {
    /// Ground, x board face, y board face, in R.
    pub planes_r: [PlaneTruth; 3],
    /// The same planes in W.
    pub planes_w: [PlaneTruth; 3],
    /// The origin o2 of W in R, metres (the paper's Table 2 first row).
    pub origin_r_m: [f64; 3],
    /// Angle between the two boards' planes, degrees (90 for a perpendicular target).
    pub board_angle_deg: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BedTruth {
    #[serde(flatten)]
    pub figures: BedFigures,
    /// `light`, `heavy` or `foam_bed`.
    pub truck_kind: String,
    /// Board heights above the floor: front, rear, left, right, mm.
    pub wall_heights_mm: [f64; 4],
    /// Unit forward (toward the cab) in W.
    pub forward_w: [f64; 3],
    /// Scene object index of the truck.
    pub object: usize,
}

impl Truth {
    /// Reads a truth.json.
    pub fn load(path: &Path) -> Result<Truth, SimError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| SimError::file(path, format!("cannot read truth: {e}")))?;
        serde_json::from_str(&text).map_err(|e| {
            SimError::file(
                path,
                format!(
                    "not a truth.json: line {} column {}: {e}",
                    e.line(),
                    e.column()
                ),
            )
        })
    }
}
