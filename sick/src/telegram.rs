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
