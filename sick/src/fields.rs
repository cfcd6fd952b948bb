//! The `LMDscandata` field sequence (spec §5), written once for both dialects. A dialect
//! provides a [`FieldReader`] (CoLa-B: big-endian bytes; CoLa-A: hex tokens) and a
//! [`FieldWriter`]; [`read_scan_fields`] and [`write_scan_fields`] walk the fields in wire
//! order, so the two dialects cannot disagree about the layout.

use crate::error::{EncodeError, ErrorKind, FrameError};
use crate::telegram::*;

/// Reads scalar fields in wire order. `field` names the field for error messages.
pub(crate) trait FieldReader {
    fn u8(&mut self, field: &'static str) -> Result<u8, FrameError>;
    fn u16(&mut self, field: &'static str) -> Result<u16, FrameError>;
    fn u32(&mut self, field: &'static str) -> Result<u32, FrameError>;
    fn i32(&mut self, field: &'static str) -> Result<i32, FrameError>;
    fn f32(&mut self, field: &'static str) -> Result<f32, FrameError>;
    /// A fixed-width ASCII field (`DIST1`, `FDIN`).
    fn fixed_str(&mut self, len: usize, field: &'static str) -> Result<String, FrameError>;
    /// A length-prefixed string (name and comment blocks).
    fn string(&mut self, field: &'static str) -> Result<String, FrameError>;
    /// `n` channel values of 16 bits (`wide`) or 8 bits.
    fn values(&mut self, n: usize, wide: bool, field: &'static str)
        -> Result<Vec<u16>, FrameError>;
    /// Offset of the next field, relative to the frame start.
    fn offset(&self) -> usize;
    /// Offset of the payload end (CoLa-B) or the ETX (CoLa-A).
    fn end(&self) -> usize;
    /// Succeeds only when every byte up to the payload end / ETX was consumed.
    fn finish(&mut self) -> Result<(), FrameError> {
        let (pos, end) = (self.offset(), self.end());
        if pos != end {
            let count = (end - pos) as u64;
            return Err(FrameError::new(pos, ErrorKind::TrailingBytes { count }));
        }
        Ok(())
    }
}

/// Writes scalar fields in wire order.
pub(crate) trait FieldWriter {
    fn u8(&mut self, v: u8);
    fn u16(&mut self, v: u16);
    fn u32(&mut self, v: u32);
    fn i32(&mut self, v: i32);
    fn f32(&mut self, v: f32);
    fn fixed_str(&mut self, s: &str);
    fn string(&mut self, s: &str);
    fn values(&mut self, v: &[u16], wide: bool);
}

fn flag<R: FieldReader>(r: &mut R, field: &'static str) -> Result<bool, FrameError> {
    let at = r.offset();
    match r.u16(field)? {
        0 => Ok(false),
        1 => Ok(true),
        v => Err(FrameError::value(
            at,
            field,
            format!("presence flag must be 0 or 1, got {v}"),
        )),
    }
}

fn read_channel<R: FieldReader>(r: &mut R, wide: bool) -> Result<Channel, FrameError> {
    let name = r.fixed_str(5, "channel content")?;
    let scale_factor = r.f32("channel scale factor")?;
    let scale_offset = r.f32("channel scale offset")?;
    let start_angle = r.i32("channel start angle")?;
    let angle_step = r.u16("channel angular step")?;
    let n = r.u16("channel amount of data")? as usize;
    let data = r.values(n, wide, "channel data")?;
    Ok(Channel {
        name,
        scale_factor,
        scale_offset,
        start_angle,
        angle_step,
        data,
    })
}

fn read_channels<R: FieldReader>(r: &mut R, wide: bool) -> Result<Vec<Channel>, FrameError> {
    let n = r.u16(if wide {
        "amount of 16-bit channels"
    } else {
        "amount of 8-bit channels"
    })?;
    (0..n).map(|_| read_channel(r, wide)).collect()
}

/// Reads every field after the command name, in order, and checks that nothing is left.
pub(crate) fn read_scan_fields<R: FieldReader>(
    r: &mut R,
    command_type: String,
) -> Result<ScanData, FrameError> {
    let version = r.u16("version number")?;
    let device_number = r.u16("device number")?;
    let serial_number = r.u32("serial number")?;
    let device_status = [r.u8("device status")?, r.u8("device status")?];
    let telegram_counter = r.u16("telegram counter")?;
    let scan_counter = r.u16("scan counter")?;
    let time_since_startup_us = r.u32("time since start-up")?;
    let time_of_transmission_us = r.u32("time of transmission")?;
    let digital_inputs = [r.u8("digital inputs")?, r.u8("digital inputs")?];
    let digital_outputs = [r.u8("digital outputs")?, r.u8("digital outputs")?];
    let reserved_a = r.u16("reserved byte A")?;
    let scan_frequency = r.u32("scan frequency")?;
    let measurement_frequency = r.u32("measurement frequency")?;
    let n_enc = r.u16("amount of encoder")?;
    let encoders = (0..n_enc)
        .map(|_| {
            Ok(Encoder {
                position: r.u32("encoder position")?,
                speed: r.u16("encoder speed")?,
            })
        })
        .collect::<Result<Vec<_>, FrameError>>()?;
    let channels_16bit = read_channels(r, true)?;
    let channels_8bit = read_channels(r, false)?;
    let position = if flag(r, "position flag")? {
        Some(PositionBlock {
            x: r.f32("position x")?,
            y: r.f32("position y")?,
            z: r.f32("position z")?,
            x_rotation: r.f32("position x rotation")?,
            y_rotation: r.f32("position y rotation")?,
            z_rotation: r.f32("position z rotation")?,
            rotation_type: r.u8("position rotation type")?,
        })
    } else {
        None
    };
    let name = if flag(r, "name flag")? {
        Some(r.string("device name")?)
    } else {
        None
    };
    let comment = if flag(r, "comment flag")? {
        Some(r.string("comment")?)
    } else {
        None
    };
    let time = if flag(r, "time flag")? {
        Some(TimeBlock {
            year: r.u16("time year")?,
            month: r.u8("time month")?,
            day: r.u8("time day")?,
            hour: r.u8("time hour")?,
            minute: r.u8("time minute")?,
            second: r.u8("time second")?,
            microsecond: r.u32("time microseconds")?,
        })
    } else {
        None
    };
    let event = if flag(r, "event flag")? {
        Some(EventBlock {
            event_type: r.fixed_str(4, "event type")?,
            encoder_position: r.u32("event encoder position")?,
            event_time_us: r.u32("event time")?,
            angular_position: r.i32("event angular position")?,
        })
    } else {
        None
    };
    r.finish()?;
    Ok(ScanData {
        command_type,
        version,
        device_number,
        serial_number,
        device_status,
        telegram_counter,
        scan_counter,
        time_since_startup_us,
        time_of_transmission_us,
        digital_inputs,
        digital_outputs,
        reserved_a,
        scan_frequency,
        measurement_frequency,
        encoders,
        channels_16bit,
        channels_8bit,
        position,
        name,
        comment,
        time,
        event,
    })
}

fn count(field: &str, n: usize) -> Result<u16, EncodeError> {
    u16::try_from(n).map_err(|_| EncodeError::new(field, format!("{n} entries, at most 65535")))
}

fn check_ascii(field: &str, s: &str, len: Option<usize>) -> Result<(), EncodeError> {
    if let Some(len) = len {
        if s.len() != len {
            return Err(EncodeError::new(
                field,
                format!("{s:?} must be exactly {len} ASCII characters"),
            ));
        }
    }
    if s.len() > u16::MAX as usize {
        return Err(EncodeError::new(field, "longer than 65535 bytes"));
    }
    if let Some(b) = s.bytes().find(|b| !(0x20..0x7f).contains(b)) {
        return Err(EncodeError::new(
            field,
            format!("{s:?} holds byte {b:#04x}; only printable ASCII is allowed"),
        ));
    }
    Ok(())
}

/// Checks what the wire cannot represent, so that encoding itself cannot fail half-way.
pub(crate) fn check_scan(scan: &ScanData) -> Result<(), EncodeError> {
    check_ascii("command type", &scan.command_type, Some(3))?;
    if scan.command_type.contains(' ') {
        return Err(EncodeError::new("command type", "must not contain a space"));
    }
    count("encoders", scan.encoders.len())?;
    count("16-bit channels", scan.channels_16bit.len())?;
    count("8-bit channels", scan.channels_8bit.len())?;
    for (wide, c) in scan
        .channels_16bit
        .iter()
        .map(|c| (true, c))
        .chain(scan.channels_8bit.iter().map(|c| (false, c)))
    {
        check_ascii("channel content", &c.name, Some(5))?;
        count(&format!("{} data", c.name), c.data.len())?;
        if !wide {
            if let Some(v) = c.data.iter().find(|&&v| v > 255) {
                return Err(EncodeError::new(
                    format!("{} data", c.name),
                    format!("value {v} in an 8-bit channel"),
                ));
            }
        }
    }
    if let Some(n) = &scan.name {
        check_ascii("device name", n, None)?;
    }
    if let Some(c) = &scan.comment {
        check_ascii("comment", c, None)?;
    }
    if let Some(e) = &scan.event {
        check_ascii("event type", &e.event_type, Some(4))?;
    }
    Ok(())
}

fn write_channel<W: FieldWriter>(w: &mut W, c: &Channel, wide: bool) {
    w.fixed_str(&c.name);
    w.f32(c.scale_factor);
    w.f32(c.scale_offset);
    w.i32(c.start_angle);
    w.u16(c.angle_step);
    w.u16(c.data.len() as u16);
    w.values(&c.data, wide);
}

/// Writes every field after the command name, in order. Call [`check_scan`] first.
pub(crate) fn write_scan_fields<W: FieldWriter>(w: &mut W, s: &ScanData) {
    w.u16(s.version);
    w.u16(s.device_number);
    w.u32(s.serial_number);
    s.device_status.iter().for_each(|&b| w.u8(b));
    w.u16(s.telegram_counter);
    w.u16(s.scan_counter);
    w.u32(s.time_since_startup_us);
    w.u32(s.time_of_transmission_us);
    s.digital_inputs.iter().for_each(|&b| w.u8(b));
    s.digital_outputs.iter().for_each(|&b| w.u8(b));
    w.u16(s.reserved_a);
    w.u32(s.scan_frequency);
    w.u32(s.measurement_frequency);
    w.u16(s.encoders.len() as u16);
    for e in &s.encoders {
        w.u32(e.position);
        w.u16(e.speed);
    }
    w.u16(s.channels_16bit.len() as u16);
    s.channels_16bit
        .iter()
        .for_each(|c| write_channel(w, c, true));
    w.u16(s.channels_8bit.len() as u16);
    s.channels_8bit
        .iter()
        .for_each(|c| write_channel(w, c, false));
    w.u16(s.position.is_some() as u16);
    if let Some(p) = &s.position {
        for v in [p.x, p.y, p.z, p.x_rotation, p.y_rotation, p.z_rotation] {
            w.f32(v);
        }
        w.u8(p.rotation_type);
    }
    w.u16(s.name.is_some() as u16);
    if let Some(n) = &s.name {
        w.string(n);
    }
    w.u16(s.comment.is_some() as u16);
    if let Some(c) = &s.comment {
        w.string(c);
    }
    w.u16(s.time.is_some() as u16);
    if let Some(t) = &s.time {
        w.u16(t.year);
        for v in [t.month, t.day, t.hour, t.minute, t.second] {
            w.u8(v);
        }
        w.u32(t.microsecond);
    }
    w.u16(s.event.is_some() as u16);
    if let Some(e) = &s.event {
        w.fixed_str(&e.event_type);
        w.u32(e.encoder_position);
        w.u32(e.event_time_us);
        w.i32(e.angular_position);
    }
}
