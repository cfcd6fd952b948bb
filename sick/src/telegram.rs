//! The decoded form of a telegram. Field names follow the spec's §5 table.

use serde::{Deserialize, Serialize};

/// CoLa dialect of a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Dialect {
    /// STX ... ETX, hex tokens separated by single spaces.
    ColaA,
    /// 02020202, u32 big-endian length, payload, XOR checksum.
    ColaB,
}

/// One encoder of the encoder block (§5.2).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Encoder {
    /// Position in ticks (u32 counter that may wrap).
    pub position: u32,
    /// Speed in ticks/mm (sent as u16).
    pub speed: u16,
}

/// Content of a 16- or 8-bit channel (§5.3, §5.4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Channel {
    /// `DIST1`..`DIST5`, `RSSI1`..`RSSI5` (5 ASCII chars).
    pub name: String,
    /// Multiplier for the data (f32 on the wire).
    pub scale_factor: f32,
    /// Offset added after scaling (f32 on the wire).
    pub scale_offset: f32,
    /// Start angle, 1/10000 degree (SICK convention, 90 deg straight ahead).
    pub start_angle: i32,
    /// Angular step, 1/10000 degree.
    pub angle_step: u16,
    /// Values; for an 8-bit channel each fits in u8.
    pub data: Vec<u16>,
}

/// Position block (§5.5), 6 reals and a rotation type.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PositionBlock {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub x_rotation: f32,
    pub y_rotation: f32,
    pub z_rotation: f32,
    pub rotation_type: u8,
}

/// Time block (§5.5): the device's real-time clock.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TimeBlock {
    pub year: u16,
    pub month: u8,
    pub day: u8,
    pub hour: u8,
    pub minute: u8,
    pub second: u8,
    pub microsecond: u32,
}

/// Event block (§5.5).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct EventBlock {
    /// 4 chars, e.g. `FDIN`.
    pub event_type: String,
    pub encoder_position: u32,
    pub event_time_us: u32,
    /// 1/10000 degree.
    pub angular_position: i32,
}

/// One `LMDscandata` telegram (streamed `sSN` or polled `sRA`), every field in wire order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScanData {
    /// `sSN` (stream) or `sRA` (poll answer).
    pub command_type: String,
    pub version: u16,
    pub device_number: u16,
    pub serial_number: u32,
    /// Two status bytes as sent (`[0, 0]` OK).
    pub device_status: [u8; 2],
    pub telegram_counter: u16,
    pub scan_counter: u16,
    /// Time since start-up, microseconds (u32, wraps every 71.6 min).
    pub time_since_startup_us: u32,
    /// Time of transmission, microseconds.
    pub time_of_transmission_us: u32,
    pub digital_inputs: [u8; 2],
    pub digital_outputs: [u8; 2],
    /// Reserved byte A / layer angle (u16 as sent).
    pub reserved_a: u16,
    /// Scan frequency, 1/100 Hz.
    pub scan_frequency: u32,
    /// Measurement frequency, 100 Hz units.
    pub measurement_frequency: u32,
    /// 0..N encoders.
    pub encoders: Vec<Encoder>,
    pub channels_16bit: Vec<Channel>,
    pub channels_8bit: Vec<Channel>,
    pub position: Option<PositionBlock>,
    /// Device name block (flag, then a length-prefixed string).
    pub name: Option<String>,
    pub comment: Option<String>,
    pub time: Option<TimeBlock>,
    pub event: Option<EventBlock>,
}

/// What a channel carries, from its name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ChannelKind {
    /// `DISTn`: ranges of echo n (1..5).
    Dist(u8),
    /// `RSSIn`: remissions of echo n.
    Rssi(u8),
    /// `ANGL`, `VANG`, ...: per-beam angle corrections or elevations (sick_scan_xd reads
    /// them for the LMS4000/MRS1000 azimuth table and the MRS6000 elevations).
    Angles,
    /// Anything else.
    Other,
}

impl Channel {
    /// The channel's kind from its name (`DIST1`..`DIST5`, `RSSI1`..`RSSI5`, `ANGL1`...).
    pub fn kind(&self) -> ChannelKind {
        let echo = |s: &str| s.parse::<u8>().ok().filter(|n| (1..=5).contains(n));
        if let Some(n) = self.name.strip_prefix("DIST").and_then(echo) {
            ChannelKind::Dist(n)
        } else if let Some(n) = self.name.strip_prefix("RSSI").and_then(echo) {
            ChannelKind::Rssi(n)
        } else if self.name.starts_with("ANGL") || self.name.starts_with("VANG") {
            ChannelKind::Angles
        } else {
            ChannelKind::Other
        }
    }

    /// SICK angle of value `i` in degrees: `start + i * step` (frames.md "Beam direction").
    #[inline]
    pub fn angle_deg(&self, i: usize) -> f64 {
        (self.start_angle as f64 + i as f64 * self.angle_step as f64) * 1e-4
    }

    /// Range of value `i` in metres for a `DIST` channel: `(raw * scale + offset) / 1000`.
    #[inline]
    pub fn range_m(&self, i: usize) -> f64 {
        (self.data[i] as f64 * self.scale_factor as f64 + self.scale_offset as f64) * 1e-3
    }

    /// True when two channels describe the same beams (same start, step and count), so
    /// their values can be paired by index (spec §5.3: not always the case).
    pub fn same_geometry(&self, other: &Channel) -> bool {
        self.start_angle == other.start_angle
            && self.angle_step == other.angle_step
            && self.data.len() == other.data.len()
    }
}

impl ScanData {
    /// The channel called `name` (`DIST1`, `RSSI1`...), 16-bit block first.
    pub fn channel(&self, name: &str) -> Option<&Channel> {
        self.channels_16bit
            .iter()
            .chain(&self.channels_8bit)
            .find(|c| c.name == name)
    }

    /// Scan frequency in Hz as the telegram states it (1/100 Hz on the wire).
    pub fn scan_frequency_hz(&self) -> f64 {
        self.scan_frequency as f64 / 100.0
    }

    /// Measurement frequency (shots per second) as the telegram states it (100 Hz units).
    pub fn measurement_frequency_hz(&self) -> f64 {
        self.measurement_frequency as f64 * 100.0
    }

    /// The layer-angle field (reserved byte A), signed as the MRS devices send it.
    pub fn layer_angle_raw(&self) -> i16 {
        self.reserved_a as i16
    }

    /// Every channel, 16-bit block first, with its width in bits.
    pub fn channels(&self) -> impl Iterator<Item = (&Channel, u8)> {
        self.channels_16bit
            .iter()
            .map(|c| (c, 16))
            .chain(self.channels_8bit.iter().map(|c| (c, 8)))
    }
}

impl ScanData {
    /// A streamed (`sSN`) LMS1xx scan with the header the real LMS111 recording sends
    /// (version 1, device 1, status OK, 50 Hz, 36 kHz measurement frequency, no encoder, no
    /// optional blocks) and no channels. Simulators fill in counters, stamps and channels.
    pub fn lms1xx_template() -> Self {
        ScanData {
            command_type: "sSN".into(),
            version: 1,
            device_number: 1,
            serial_number: 18090362,
            device_status: [0, 0],
            telegram_counter: 0,
            scan_counter: 0,
            time_since_startup_us: 0,
            time_of_transmission_us: 0,
            digital_inputs: [0, 0],
            digital_outputs: [0, 0],
            reserved_a: 0,
            scan_frequency: 5000,
            measurement_frequency: 360,
            encoders: vec![],
            channels_16bit: vec![],
            channels_8bit: vec![],
            position: None,
            name: None,
            comment: None,
            time: None,
            event: None,
        }
    }
}

impl Channel {
    /// A `DIST1`-style channel with scale 1 and offset 0 (raw values in mm).
    pub fn new(name: &str, start_angle: i32, angle_step: u16, data: Vec<u16>) -> Self {
        Channel {
            name: name.into(),
            scale_factor: 1.0,
            scale_offset: 0.0,
            start_angle,
            angle_step,
            data,
        }
    }
}
