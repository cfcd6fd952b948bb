//! The scene file: the scanner, its rotating platform and mounting, the range model and the
//! objects. Every field has a doc comment (this is the user documentation of the scene
//! format); every struct refuses unknown fields, and [`Scene::validate`] names the field of
//! any unusable value.
//!
//! The scene's own frame is W as the bay was designed: z up, the ground is z = 0. When the
//! scene has a calibration target, truth.json's `world_from_rotation` is recomputed from the
//! target's planes exactly as frames.md defines W (it equals the mounting when the target's
//! boards pass through the x and y axes); otherwise W is the scene frame.

use std::path::Path;

use bedscan_pipeline::calibration::Rows4;
use serde::{Deserialize, Serialize};

use crate::error::SimError;
pub use crate::footprint::BeamModel;
use crate::truck::Truck;

/// A simulated recording: one sweep of the platform over a static scene.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    /// Scene name (copied into truth.json).
    pub name: String,
    /// What the scene shows.
    #[serde(default)]
    pub description: String,
    /// Seed of every random draw (noise, dropouts, dust). Same seed, same bytes.
    #[serde(default)]
    pub seed: u64,
    /// The scanner.
    #[serde(default)]
    pub sensor: Sensor,
    /// The rotating platform and its encoder.
    pub platform: Platform,
    /// Where the rotation centre frame R sits in W.
    pub mounting: Mounting,
    /// Range errors of the scanner.
    #[serde(default)]
    pub range: RangeModel,
    /// The beam: thin (default) or a spot that grows with range (docs/footprint.md).
    #[serde(default)]
    pub beam: BeamModel,
    /// What stands in the bay.
    pub objects: Vec<Object>,
}

/// LMS1xx scan configuration (frames.md "Scanner modes").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum Mode {
    /// 1081 beams, 0.25 deg step, 25 Hz.
    #[default]
    #[serde(rename = "25hz-0.25deg")]
    Hz25Step025,
    /// 541 beams, 0.5 deg step, 50 Hz.
    #[serde(rename = "50hz-0.5deg")]
    Hz50Step05,
}

impl Mode {
    /// Beams per scan.
    pub fn beams(self) -> usize {
        match self {
            Mode::Hz25Step025 => 1081,
            Mode::Hz50Step05 => 541,
        }
    }
    /// Angular step, 1/10000 degree (telegram units).
    pub fn step_1e4deg(self) -> u16 {
        match self {
            Mode::Hz25Step025 => 2500,
            Mode::Hz50Step05 => 5000,
        }
    }
    /// Start angle of beam 0, 1/10000 degree (SICK convention): -45 deg.
    pub fn start_1e4deg(self) -> i32 {
        -450_000
    }
    /// Nominal scan frequency, Hz.
    pub fn scan_frequency_hz(self) -> f64 {
        match self {
            Mode::Hz25Step025 => 25.0,
            Mode::Hz50Step05 => 50.0,
        }
    }
    /// Measurement (shot) frequency: 36 kHz in both modes.
    pub fn measurement_frequency_hz(self) -> f64 {
        36_000.0
    }
    /// The name used in scene files.
    pub fn name(self) -> &'static str {
        match self {
            Mode::Hz25Step025 => "25hz-0.25deg",
            Mode::Hz50Step05 => "50hz-0.5deg",
        }
    }
}

/// CoLa dialect of the capture.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum DialectName {
    /// ASCII (STX ... ETX).
    ColaA,
    /// Binary (02020202, length, payload, XOR).
    #[default]
    ColaB,
}

impl DialectName {
    pub fn dialect(self) -> bedscan_sick::Dialect {
        match self {
            DialectName::ColaA => bedscan_sick::Dialect::ColaA,
            DialectName::ColaB => bedscan_sick::Dialect::ColaB,
        }
    }
}

/// Where the remission values go in the telegram.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RssiChannel {
    /// No RSSI channel.
    None,
    /// `RSSI1` as a 16-bit channel (LMS1xx with `LMDscandatacfg` resolution 1).
    #[default]
    Bits16,
    /// `RSSI1` as an 8-bit channel (values clipped to 255).
    Bits8,
}

/// The scanner and its telegrams.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Sensor {
    /// `25hz-0.25deg` (1081 beams) or `50hz-0.5deg` (541 beams); start -45 deg, 36 kHz.
    pub mode: Mode,
    /// `cola-a` or `cola-b`.
    pub dialect: DialectName,
    /// Distance from the optical centre to the rotation axis, metres (paper: 16.8 mm).
    pub r_m: f64,
    /// "Time since start-up" of the first telegram, microseconds (u32; put it near 4294967295
    /// to test the wrap).
    pub first_stamp_us: u32,
    /// Scan period, microseconds (0 = nominal: 40000 at 25 Hz, 20000 at 50 Hz). Real scanners
    /// run slightly off nominal (a real LMS111: 20110 us).
    pub scan_period_us: u32,
    /// Offset between a telegram's stamp and its beam 0, seconds (frames.md `time_offset`).
    pub time_offset_s: f64,
    /// Serial number sent in every telegram.
    pub serial_number: u32,
    /// Scan counter of the first telegram (the telegram counter starts at the same value).
    pub first_scan_counter: u16,
    /// `none`, `bits16` or `bits8`.
    pub rssi_channel: RssiChannel,
}

impl Default for Sensor {
    fn default() -> Self {
        Sensor {
            mode: Mode::default(),
            dialect: DialectName::default(),
            r_m: 0.0168,
            first_stamp_us: 10_000_000,
            scan_period_us: 0,
            time_offset_s: 0.0,
            serial_number: 18_220_118,
            first_scan_counter: 0,
            rssi_channel: RssiChannel::default(),
        }
    }
}

impl Sensor {
    /// The scan period in microseconds (nominal unless the scene sets it).
    pub fn period_us(&self) -> u32 {
        if self.scan_period_us == 0 {
            (1e6 / self.mode.scan_frequency_hz()).round() as u32
        } else {
            self.scan_period_us
        }
    }
}

/// The platform's motion: alpha(t) = start + rate * (t - t0) + ripple, t0 = the first stamp.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Platform {
    /// Mean turning rate, deg/s (negative turns clockwise).
    pub rate_deg_s: f64,
    /// alpha at the first telegram's stamp, degrees.
    #[serde(default)]
    pub start_angle_deg: f64,
    /// Sweep length in seconds (give this or `end_angle_deg`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
    /// alpha where the sweep ends, degrees (give this or `duration_s`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub end_angle_deg: Option<f64>,
    /// Optional sinusoidal speed ripple on top of the mean rate.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ripple: Option<Ripple>,
    /// How the angle is recorded.
    #[serde(default)]
    pub encoder: EncoderSpec,
}

/// rate(t) = rate_deg_s + amplitude_deg_s * sin(2 pi (t - t0) / period_s + phase).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ripple {
    /// Amplitude of the speed ripple, deg/s (smaller than |rate_deg_s|).
    pub amplitude_deg_s: f64,
    /// Period of the ripple, seconds.
    pub period_s: f64,
    /// Phase at t0, degrees.
    #[serde(default)]
    pub phase_deg: f64,
}

/// The angle record: exactly one of `csv` (encoder.csv next to the capture) or `telegram`
/// (the telegrams' encoder block).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderSpec {
    /// An encoder log `time_us,alpha_deg` sampled by the platform controller.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub csv: Option<CsvEncoder>,
    /// Encoder 0 of the telegram's encoder block.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub telegram: Option<TelegramEncoder>,
}

impl Default for EncoderSpec {
    fn default() -> Self {
        EncoderSpec {
            csv: Some(CsvEncoder::default()),
            telegram: None,
        }
    }
}

/// The encoder log's sampling.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CsvEncoder {
    /// Samples per second (on an integer-microsecond grid).
    pub sample_rate_hz: f64,
    /// Encoder resolution, degrees: every logged angle is rounded to a multiple (0 = exact).
    pub tick_deg: f64,
}

impl Default for CsvEncoder {
    fn default() -> Self {
        CsvEncoder {
            sample_rate_hz: 200.0,
            tick_deg: 0.0,
        }
    }
}

/// alpha = sign * (ticks - zero_ticks) * 360 / ticks_per_rev, sampled at each stamp.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TelegramEncoder {
    /// Ticks per platform revolution.
    pub ticks_per_rev: u32,
    /// Unwrapped tick count at alpha = 0.
    #[serde(default)]
    pub zero_ticks: i64,
    /// +1 when ticks grow with alpha, -1 otherwise.
    #[serde(default = "plus_one")]
    pub sign: i8,
}

fn plus_one() -> i8 {
    1
}

/// Direction of the rotation axis z1 in W.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum AxisDirection {
    /// z1 points down: the platform hangs from a gantry, the scanner looks down (the paper's
    /// setup, T_RW ~ diag-like with z1 = -z2).
    #[default]
    Down,
    /// z1 points up: the platform stands on a post.
    Up,
}

/// Pose of R in W: either the matrix, or the rotation centre's position with yaw and small
/// installation errors. With a position: rotation = Rz(yaw) * Ry(pitch) * Rx(roll) * base,
/// base = identity (axis up) or Rx(180 deg) (axis down).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct Mounting {
    /// p_W = world_from_rotation * p_R (4 rows, metres). Excludes the fields below.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub world_from_rotation: Option<Rows4>,
    /// Position of the rotation centre o1 in W, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position_m: Option<[f64; 3]>,
    /// Rotation of R about W's vertical, degrees.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub yaw_deg: Option<f64>,
    /// Installation error about W's x axis, degrees (small).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub roll_deg: Option<f64>,
    /// Installation error about W's y axis, degrees (small).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pitch_deg: Option<f64>,
    /// `down` (hanging, default) or `up`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axis: Option<AxisDirection>,
}

/// The scanner's range errors. measured = true + bias + N(0, sigma), then quantised to 1 mm.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RangeModel {
    /// Statistical error (1 sigma), metres. LMS1xx: 12 mm.
    pub sigma_m: f64,
    /// Constant systematic error, metres (LMS1xx: up to ±30 mm).
    pub bias_m: f64,
    /// Angle-dependent systematic error, metres per degree of SICK angle away from 90 deg
    /// (straight ahead): bias(theta) = bias_m + bias_slope_m_per_deg * (theta - 90 deg).
    pub bias_slope_m_per_deg: f64,
    /// Beyond this true range there is no echo (raw range 0), metres.
    pub max_range_m: f64,
    /// Closer than this there is no echo, metres.
    pub min_range_m: f64,
    /// Share of beams with no echo whatever they hit (0..1).
    pub dropout_fraction: f64,
    /// Share of beams that return from dust: a uniform random range in `dust_range_m`
    /// (only when shorter than the true range).
    pub dust_fraction: f64,
    /// [min, max] of dust ranges, metres.
    pub dust_range_m: [f64; 2],
    /// RSSI of a dust echo.
    pub dust_rssi: u16,
}

impl Default for RangeModel {
    fn default() -> Self {
        RangeModel {
            sigma_m: 0.012,
            bias_m: 0.0,
            bias_slope_m_per_deg: 0.0,
            max_range_m: 20.0,
            min_range_m: 0.05,
            dropout_fraction: 0.0,
            dust_fraction: 0.0,
            dust_range_m: [0.2, 2.0],
            dust_rssi: 30,
        }
    }
}

impl RangeModel {
    /// A model with no noise, no bias, no dropouts and no dust (for exactness tests).
    pub fn noise_free() -> Self {
        RangeModel {
            sigma_m: 0.0,
            ..RangeModel::default()
        }
    }
    /// Systematic error of a beam at SICK angle `theta_deg`, metres.
    pub fn bias_at(&self, theta_deg: f64) -> f64 {
        self.bias_m + self.bias_slope_m_per_deg * (theta_deg - 90.0)
    }
}

/// One thing in the bay.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Object {
    /// The ground plane z = 0.
    Ground(Ground),
    /// The paper's three-plane target: two hanging boards above the x and y axes.
    CalibrationTarget(CalibrationTarget),
    /// A truck (or the paper's foam bed model).
    Truck(Truck),
    /// Any other box (a pillar, a wall, a pallet).
    Box(BoxObject),
}

/// The ground of the bay, the plane z = 0.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ground {
    /// RSSI of an echo from the ground.
    #[serde(default = "ground_rssi")]
    pub rssi: u16,
}

fn ground_rssi() -> u16 {
    80
}

/// Two hanging boards (plane 2 above the x axis, plane 3 above the y axis) that, with the
/// ground, define W. Each board's face toward the sensor is the calibration plane; its
/// thickness lies behind it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationTarget {
    /// The board above the x axis.
    pub x_board: Board,
    /// The board above the y axis.
    pub y_board: Board,
    /// RSSI of an echo from a board.
    #[serde(default = "board_rssi")]
    pub rssi: u16,
}

fn board_rssi() -> u16 {
    150
}

/// A hanging board. Its face plane contains its axis (x or y of W) before `yaw_deg`; it is
/// tilted about that axis by `tilt_deg` (so the target is slightly non-perpendicular).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Board {
    /// Where the board starts along its axis, metres from the origin.
    pub start_m: f64,
    /// Width along the axis, metres.
    #[serde(default = "two")]
    pub width_m: f64,
    /// Height along the face, metres.
    #[serde(default = "two")]
    pub height_m: f64,
    /// Height of the bottom edge above the ground, metres (> 0: it does not touch).
    pub bottom_m: f64,
    /// Thickness, metres (behind the face, away from the sensor).
    #[serde(default = "board_thickness")]
    pub thickness_m: f64,
    /// Lean about the board's axis, degrees (positive: top leans away from the sensor).
    #[serde(default)]
    pub tilt_deg: f64,
    /// Rotation of the board about the vertical through W's origin, degrees (0 keeps the
    /// face's ground line on the axis).
    #[serde(default)]
    pub yaw_deg: f64,
}

fn two() -> f64 {
    2.0
}

fn board_thickness() -> f64 {
    0.018
}

/// A box standing in the scene.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoxObject {
    /// Centre, metres.
    pub centre_m: [f64; 3],
    /// Size along its own x, y, z, metres.
    pub size_m: [f64; 3],
    /// Rotation about z, degrees.
    #[serde(default)]
    pub yaw_deg: f64,
    /// RSSI of an echo.
    #[serde(default = "ground_rssi")]
    pub rssi: u16,
    /// Label of its points in the per-beam truth (LAS class, default 1 "other").
    #[serde(default = "other_label")]
    pub label: u8,
}

fn other_label() -> u8 {
    bedscan_pipeline::labels::OTHER
}

impl Scene {
    /// Parses and validates a scene. `origin` names the text in errors (a file name).
    pub fn from_yaml_str_named(text: &str, origin: &str) -> Result<Scene, SimError> {
        let scene: Scene = serde_yaml_ng::from_str(text).map_err(|e| SimError::yaml(origin, &e))?;
        scene.validate().map_err(|e| e.in_file(origin))?;
        Ok(scene)
    }

    /// Parses and validates a scene from YAML text.
    pub fn from_yaml_str(text: &str) -> Result<Scene, SimError> {
        Scene::from_yaml_str_named(text, "<scene>")
    }

    /// Reads and validates a scene file.
    pub fn load(path: &Path) -> Result<Scene, SimError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| SimError::file(path, format!("cannot read scene: {e}")))?;
        Scene::from_yaml_str_named(&text, &path.display().to_string())
    }

    /// The scene as YAML (round-trips through [`Scene::from_yaml_str`]).
    pub fn to_yaml_string(&self) -> String {
        serde_yaml_ng::to_string(self).expect("a scene always serialises")
    }

    /// The sweep length in seconds.
    pub fn duration_s(&self) -> f64 {
        match (self.platform.duration_s, self.platform.end_angle_deg) {
            (Some(d), _) => d,
            (None, Some(end)) => (end - self.platform.start_angle_deg) / self.platform.rate_deg_s,
            (None, None) => 0.0,
        }
    }

    /// Checks every value the simulator relies on; the error names the field.
    pub fn validate(&self) -> Result<(), SimError> {
        let s = &self.sensor;
        finite_in("sensor.r_m", s.r_m, 0.0, 1.0)?;
        finite_in("sensor.time_offset_s", s.time_offset_s, -0.1, 0.1)?;
        let nominal_us = 1e6 / s.mode.scan_frequency_hz();
        if s.scan_period_us != 0 && (s.scan_period_us as f64 - nominal_us).abs() > 0.02 * nominal_us
        {
            return Err(SimError::invalid(
                "sensor.scan_period_us",
                format!(
                    "{} us is more than 2% off the {} mode's {nominal_us} us",
                    s.scan_period_us,
                    s.mode.name()
                ),
            ));
        }
        let p = &self.platform;
        finite_in("platform.rate_deg_s", p.rate_deg_s, -360.0, 360.0)?;
        if p.rate_deg_s == 0.0 {
            return Err(SimError::invalid(
                "platform.rate_deg_s",
                "the platform must turn (rate 0)",
            ));
        }
        finite_in("platform.start_angle_deg", p.start_angle_deg, -1e5, 1e5)?;
        match (p.duration_s, p.end_angle_deg) {
            (Some(_), Some(_)) => {
                return Err(SimError::invalid(
                    "platform",
                    "give `duration_s` or `end_angle_deg`, not both",
                ));
            }
            (None, None) => {
                return Err(SimError::invalid(
                    "platform",
                    "give `duration_s` or `end_angle_deg`",
                ))
            }
            (Some(d), None) => finite_in("platform.duration_s", d, 1e-3, 600.0)?,
            (None, Some(end)) => {
                finite_in("platform.end_angle_deg", end, -1e5, 1e5)?;
                let d = self.duration_s();
                if !(1e-3..=600.0).contains(&d) {
                    return Err(SimError::invalid(
                        "platform.end_angle_deg",
                        format!("from {} deg at {} deg/s the sweep takes {d:.3} s (needs 0.001..600 s, same sign as the rate)", p.start_angle_deg, p.rate_deg_s),
                    ));
                }
            }
        }
        if let Some(r) = &p.ripple {
            finite_in(
                "platform.ripple.amplitude_deg_s",
                r.amplitude_deg_s,
                0.0,
                p.rate_deg_s.abs() * 0.999,
            )?;
            finite_in("platform.ripple.period_s", r.period_s, 1e-3, 1e4)?;
            finite_in("platform.ripple.phase_deg", r.phase_deg, -1e4, 1e4)?;
        }
        match (&p.encoder.csv, &p.encoder.telegram) {
            (Some(_), Some(_)) | (None, None) => {
                return Err(SimError::invalid(
                    "platform.encoder",
                    "give exactly one of `csv` or `telegram`",
                ));
            }
            (Some(c), None) => {
                finite_in(
                    "platform.encoder.csv.sample_rate_hz",
                    c.sample_rate_hz,
                    1.0,
                    1e5,
                )?;
                finite_in("platform.encoder.csv.tick_deg", c.tick_deg, 0.0, 10.0)?;
            }
            (None, Some(t)) => {
                if t.ticks_per_rev < 4 {
                    return Err(SimError::invalid(
                        "platform.encoder.telegram.ticks_per_rev",
                        "needs at least 4 ticks per revolution",
                    ));
                }
                if t.sign != 1 && t.sign != -1 {
                    return Err(SimError::invalid(
                        "platform.encoder.telegram.sign",
                        format!("{} is not +1 or -1", t.sign),
                    ));
                }
                // frames.md: the first reading keeps its raw u32 value on the unwrapped line,
                // so the first unwrapped tick count must be a valid u32.
                let first = crate::simulate::ticks_at(t, p.start_angle_deg);
                if !(0..=u32::MAX as i64).contains(&first) {
                    return Err(SimError::invalid(
                        "platform.encoder.telegram.zero_ticks",
                        format!("the first reading would be {first} ticks, outside the u32 range a first reading has (frames.md: it keeps its raw value)"),
                    ));
                }
            }
        }
        let m = &self.mounting;
        match (&m.world_from_rotation, &m.position_m) {
            (Some(rows), None) => {
                if m.yaw_deg.is_some()
                    || m.roll_deg.is_some()
                    || m.pitch_deg.is_some()
                    || m.axis.is_some()
                {
                    return Err(SimError::invalid(
                        "mounting",
                        "with `world_from_rotation`, leave out yaw/roll/pitch/axis",
                    ));
                }
                let mat = bedscan_pipeline::calibration::from_rows(rows);
                bedscan_pipeline::geom::check_rigid(&mat, 1e-9)
                    .map_err(|e| SimError::invalid("mounting.world_from_rotation", e))?;
            }
            (None, Some(pos)) => {
                for (k, v) in pos.iter().enumerate() {
                    finite_in(&format!("mounting.position_m[{k}]"), *v, -1e3, 1e3)?;
                }
                finite_in("mounting.yaw_deg", m.yaw_deg.unwrap_or(0.0), -360.0, 360.0)?;
                finite_in("mounting.roll_deg", m.roll_deg.unwrap_or(0.0), -10.0, 10.0)?;
                finite_in(
                    "mounting.pitch_deg",
                    m.pitch_deg.unwrap_or(0.0),
                    -10.0,
                    10.0,
                )?;
            }
            _ => {
                return Err(SimError::invalid(
                    "mounting",
                    "give exactly one of `world_from_rotation` or `position_m`",
                ))
            }
        }
        let r = &self.range;
        finite_in("range.sigma_m", r.sigma_m, 0.0, 1.0)?;
        finite_in("range.bias_m", r.bias_m, -1.0, 1.0)?;
        finite_in(
            "range.bias_slope_m_per_deg",
            r.bias_slope_m_per_deg,
            -0.01,
            0.01,
        )?;
        finite_in("range.max_range_m", r.max_range_m, 0.1, 65.0)?;
        finite_in("range.min_range_m", r.min_range_m, 0.0, r.max_range_m)?;
        finite_in("range.dropout_fraction", r.dropout_fraction, 0.0, 1.0)?;
        finite_in("range.dust_fraction", r.dust_fraction, 0.0, 1.0)?;
        finite_in("range.dust_range_m[0]", r.dust_range_m[0], 0.0, 65.0)?;
        finite_in(
            "range.dust_range_m[1]",
            r.dust_range_m[1],
            r.dust_range_m[0],
            65.0,
        )?;
        self.beam.validate()?;
        if self.objects.is_empty() {
            return Err(SimError::invalid("objects", "the scene is empty"));
        }
        let mut targets = 0;
        for (k, object) in self.objects.iter().enumerate() {
            match object {
                Object::Ground(_) => {}
                Object::CalibrationTarget(t) => {
                    targets += 1;
                    for (name, b) in [("x_board", &t.x_board), ("y_board", &t.y_board)] {
                        let f = |field: &str| {
                            format!("objects[{k}] (calibration_target).{name}.{field}")
                        };
                        finite_in(&f("start_m"), b.start_m, -100.0, 100.0)?;
                        finite_in(&f("width_m"), b.width_m, 0.05, 100.0)?;
                        finite_in(&f("height_m"), b.height_m, 0.05, 100.0)?;
                        finite_in(&f("bottom_m"), b.bottom_m, 1e-3, 100.0)?;
                        finite_in(&f("thickness_m"), b.thickness_m, 1e-4, 1.0)?;
                        finite_in(&f("tilt_deg"), b.tilt_deg, -30.0, 30.0)?;
                        finite_in(&f("yaw_deg"), b.yaw_deg, -30.0, 30.0)?;
                    }
                }
                Object::Truck(t) => t.validate(&format!("objects[{k}] (truck)"))?,
                Object::Box(b) => {
                    for i in 0..3 {
                        finite_in(
                            &format!("objects[{k}] (box).centre_m[{i}]"),
                            b.centre_m[i],
                            -1e3,
                            1e3,
                        )?;
                        finite_in(
                            &format!("objects[{k}] (box).size_m[{i}]"),
                            b.size_m[i],
                            1e-4,
                            1e3,
                        )?;
                    }
                    finite_in(
                        &format!("objects[{k}] (box).yaw_deg"),
                        b.yaw_deg,
                        -360.0,
                        360.0,
                    )?;
                }
            }
        }
        if targets > 1 {
            return Err(SimError::invalid(
                "objects",
                "more than one calibration_target",
            ));
        }
        // Geometry-level checks (sensor side of the target, sensor outside every solid).
        crate::world::World::build(self)?;
        Ok(())
    }
}

/// Checks that `value` is finite and within [lo, hi].
pub(crate) fn finite_in(field: &str, value: f64, lo: f64, hi: f64) -> Result<(), SimError> {
    if !value.is_finite() {
        return Err(SimError::invalid(
            field,
            format!("{value} is not a finite number"),
        ));
    }
    if value < lo || value > hi {
        return Err(SimError::invalid(
            field,
            format!("{value} is outside [{lo}, {hi}]"),
        ));
    }
    Ok(())
}

/// Builders for scenes made in code (evaluation randomises poses, modes and noise).
impl Scene {
    /// A scene with the default sensor (1081 beams, CoLa-B, r = 16.8 mm), the default range
    /// model (sigma 12 mm) and no objects yet.
    pub fn new(name: impl Into<String>, platform: Platform, mounting: Mounting) -> Scene {
        Scene {
            name: name.into(),
            description: String::new(),
            seed: 0,
            sensor: Sensor::default(),
            platform,
            mounting,
            range: RangeModel::default(),
            beam: BeamModel::default(),
            objects: Vec::new(),
        }
    }
    pub fn with_description(mut self, description: impl Into<String>) -> Scene {
        self.description = description.into();
        self
    }
    pub fn with_seed(mut self, seed: u64) -> Scene {
        self.seed = seed;
        self
    }
    pub fn with_sensor(mut self, sensor: Sensor) -> Scene {
        self.sensor = sensor;
        self
    }
    pub fn with_range(mut self, range: RangeModel) -> Scene {
        self.range = range;
        self
    }
    pub fn with_beam(mut self, beam: BeamModel) -> Scene {
        self.beam = beam;
        self
    }
    pub fn with_object(mut self, object: Object) -> Scene {
        self.objects.push(object);
        self
    }
}

impl Platform {
    /// A sweep from `start_angle_deg` to `end_angle_deg` at `rate_deg_s`, logged to
    /// encoder.csv (200 Hz, exact angles), no ripple.
    pub fn sweep(rate_deg_s: f64, start_angle_deg: f64, end_angle_deg: f64) -> Platform {
        Platform {
            rate_deg_s,
            start_angle_deg,
            duration_s: None,
            end_angle_deg: Some(end_angle_deg),
            ripple: None,
            encoder: EncoderSpec::default(),
        }
    }
    pub fn with_encoder(mut self, encoder: EncoderSpec) -> Platform {
        self.encoder = encoder;
        self
    }
}

impl Mounting {
    /// The rotation centre at `position_m` in W, axis down (hanging), yaw and installation
    /// errors in degrees.
    pub fn hanging(position_m: [f64; 3], yaw_deg: f64, roll_deg: f64, pitch_deg: f64) -> Mounting {
        Mounting {
            world_from_rotation: None,
            position_m: Some(position_m),
            yaw_deg: Some(yaw_deg),
            roll_deg: Some(roll_deg),
            pitch_deg: Some(pitch_deg),
            axis: Some(AxisDirection::Down),
        }
    }
    /// The mounting as a matrix, p_W = world_from_rotation * p_R.
    pub fn from_matrix(world_from_rotation: &nalgebra::Matrix4<f64>) -> Mounting {
        Mounting {
            world_from_rotation: Some(bedscan_pipeline::calibration::to_rows(world_from_rotation)),
            ..Mounting::default()
        }
    }
}

impl Board {
    /// A 2 m x 2 m board, 18 mm thick, starting `start_m` along its axis, its bottom edge
    /// `bottom_m` above the ground, leaning `tilt_deg`.
    pub fn new(start_m: f64, bottom_m: f64, tilt_deg: f64) -> Board {
        Board {
            start_m,
            width_m: 2.0,
            height_m: 2.0,
            bottom_m,
            thickness_m: board_thickness(),
            tilt_deg,
            yaw_deg: 0.0,
        }
    }
}

impl Object {
    /// The ground plane z = 0.
    pub fn ground() -> Object {
        Object::Ground(Ground {
            rssi: ground_rssi(),
        })
    }
    /// The three-plane calibration target.
    pub fn calibration_target(x_board: Board, y_board: Board) -> Object {
        Object::CalibrationTarget(CalibrationTarget {
            x_board,
            y_board,
            rssi: board_rssi(),
        })
    }
}
