//! The Modbus TCP front-end for the loading robot's PLC (`modbus:` in the station file): the
//! PLC triggers a measurement and reads its figures from holding registers. The server is
//! tokio-modbus's; this file holds its config, the register map and the service.
//!
//! docs/robot-interface.md has the register map for integrators; [`map`] is the same table
//! in code, and the test below checks every address in it against the document.
//!
//! Consistency: the registers are one image behind one lock. A read request is answered
//! from one snapshot of it, and a new result replaces the result block whole, so a read of
//! the block in one request never mixes two results. A PLC that reads it in several
//! requests reads `result_sequence` before and after and reads again when it changed.

use std::collections::BTreeMap;
use std::future::Future;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use serde::Deserialize;
use tokio_modbus::prelude::{ExceptionCode, Request, Response, SlaveRequest};

use crate::record::{MeasurementRecord, Status};
use crate::station::{Station, TriggerError};

/// `modbus:` in the station file.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModbusConfig {
    /// Address the Modbus TCP server listens on (`0.0.0.0:502`; 502 needs privileges, so
    /// `0.0.0.0:5020` is common for an unprivileged service).
    pub listen: String,
    /// The unit identifier the station answers to (requests for another unit get
    /// exception 0x0B, gateway target failed to respond). Default 1.
    #[serde(default = "default_unit_id")]
    pub unit_id: u8,
    /// Truck type name -> the number the PLC writes. Default: the station's truck types in
    /// alphabetical order, numbered from 1.
    #[serde(default)]
    pub truck_numbers: Option<BTreeMap<String, u16>>,
}

fn default_unit_id() -> u8 {
    1
}

/// The checked `modbus:` block.
#[derive(Clone, Debug)]
pub struct ModbusSettings {
    pub listen: SocketAddr,
    pub unit_id: u8,
    /// Number -> truck type name.
    pub trucks: BTreeMap<u16, String>,
}

impl ModbusConfig {
    /// Checks the block against the station's truck types; errors name the key.
    pub fn check(&self, truck_types: &[&str]) -> Result<ModbusSettings, Vec<(String, String)>> {
        let mut errors = vec![];
        let listen = match self.listen.parse::<SocketAddr>() {
            Ok(a) => Some(a),
            Err(e) => {
                errors.push((
                    "listen".into(),
                    format!("`modbus.listen: {}`: {e}: give an IP address and a port, e.g. `0.0.0.0:5020`", self.listen),
                ));
                None
            }
        };
        let trucks: BTreeMap<u16, String> = match &self.truck_numbers {
            None => (1u16..)
                .zip(truck_types.iter().map(|t| t.to_string()))
                .collect(),
            Some(numbers) => {
                let mut by_number = BTreeMap::new();
                for (name, &number) in numbers {
                    if !truck_types.contains(&name.as_str()) {
                        errors.push((
                            "truck_numbers".into(),
                            format!(
                                "`modbus.truck_numbers`: `{name}` is not a truck type of this station (it has {})",
                                truck_types.join(", ")
                            ),
                        ));
                    }
                    if number == 0 {
                        errors.push((
                            "truck_numbers".into(),
                            format!("`modbus.truck_numbers.{name}`: 0 means no truck type; use 1 or more"),
                        ));
                    }
                    if let Some(other) = by_number.insert(number, name.clone()) {
                        errors.push((
                            "truck_numbers".into(),
                            format!("`modbus.truck_numbers`: {number} is given to both `{other}` and `{name}`"),
                        ));
                    }
                }
                for t in truck_types {
                    if !numbers.contains_key(*t) {
                        errors.push((
                            "truck_numbers".into(),
                            format!("`modbus.truck_numbers` gives truck type `{t}` no number"),
                        ));
                    }
                }
                by_number
            }
        };
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(ModbusSettings {
            listen: listen.expect("checked"),
            unit_id: self.unit_id,
            trucks,
        })
    }
}

/// Holding register addresses (0-based, as in the request; `40001 + address` in the
/// 1-based notation of many PLCs). 32-bit values take two registers, the high word first.
pub mod map {
    /// Read/write: the truck type number of the next trigger.
    pub const TRUCK_TYPE: u16 = 0;
    /// Read/write: write a value other than [`TRIGGER_ACK`]'s to start a measurement.
    pub const TRIGGER: u16 = 1;
    /// The answer to the last trigger: [`super::TRIGGER_ACCEPTED`] or a refusal code 1..9.
    pub const TRIGGER_RESULT: u16 = 2;
    /// The trigger counter value the last answer is for.
    pub const TRIGGER_ACK: u16 = 3;
    /// Counts up once a second while the station runs (wraps at 65535).
    pub const HEARTBEAT: u16 = 4;
    /// The latest measurement's state: 0 none yet, 1 recording, 2 processing, 3 done,
    /// 4 failed.
    pub const STATE: u16 = 5;
    /// The latest measurement's id (u32).
    pub const MEASUREMENT_ID: u16 = 6;
    /// Why the latest measurement failed (`FailureKind::code`), 0 when it did not.
    pub const ERROR_CODE: u16 = 8;
    /// 0 connecting, 1 connected, 2 streaming, 3 retrying.
    pub const SCANNER_STATE: u16 = 9;
    /// 1 while the result block holds the latest measurement's figures; 0 from the moment
    /// a new measurement starts, and after a failed one.
    pub const RESULT_VALID: u16 = 10;
    /// Counts up whenever the result block changes (wraps at 65535).
    pub const RESULT_SEQUENCE: u16 = 11;
    /// The result block: the id of the measurement whose figures follow (u32).
    pub const RESULT_ID: u16 = 12;
    /// Corners A, B, C, D: x, y, z each an i32 in 0.1 mm (6 registers per corner).
    pub const CORNER_A: u16 = 14;
    pub const CORNER_B: u16 = 20;
    pub const CORNER_C: u16 = 26;
    pub const CORNER_D: u16 = 32;
    /// i32, 0.1 mm.
    pub const LENGTH: u16 = 38;
    pub const WIDTH: u16 = 40;
    pub const HEIGHT: u16 = 42;
    /// i32, 0.001 deg.
    pub const OMEGA: u16 = 44;
    /// 1 when the truck must re-park.
    pub const REPARK: u16 = 46;
    /// 1-sigmas, u16 each: A x,y,z, B, C, D (0.1 mm), length, width, height (0.1 mm),
    /// omega (0.001 deg); 65535 when larger.
    pub const SIGMA: u16 = 47;
    /// Registers in the map (addresses 0..COUNT).
    pub const COUNT: u16 = 63;
}

/// [`map::TRIGGER_RESULT`] values.
pub const TRIGGER_ACCEPTED: u16 = 0;
pub const TRIGGER_BUSY: u16 = 1;
pub const TRIGGER_UNKNOWN_TRUCK: u16 = 2;
pub const TRIGGER_STOPPING: u16 = 3;
pub const TRIGGER_ARCHIVE: u16 = 4;

/// The register image.
struct Image {
    regs: [u16; map::COUNT as usize],
}

impl Image {
    fn put_u32(&mut self, at: u16, v: u32) {
        self.regs[at as usize] = (v >> 16) as u16;
        self.regs[at as usize + 1] = v as u16;
    }

    /// The figures of `record` (done) or zeros; true when the block changed.
    fn set_result(&mut self, record: Option<&MeasurementRecord>) -> bool {
        let mut block = [0u16; (map::COUNT - map::RESULT_ID) as usize];
        let mut valid = 0;
        if let Some((id, m)) = record.and_then(|r| Some((r.id, r.figures()?))) {
            valid = 1;
            let mut put = |at: u16, v: i32| {
                let i = (at - map::RESULT_ID) as usize;
                block[i] = ((v as u32) >> 16) as u16;
                block[i + 1] = v as u16;
            };
            put(map::RESULT_ID, id as i32);
            let f = &m.figures;
            for (at, corner) in [
                (map::CORNER_A, f.a_mm),
                (map::CORNER_B, f.b_mm),
                (map::CORNER_C, f.c_mm),
                (map::CORNER_D, f.d_mm),
            ] {
                for (k, v) in corner.iter().enumerate() {
                    put(at + 2 * k as u16, fixed(*v, 10.0));
                }
            }
            put(map::LENGTH, fixed(f.length_mm, 10.0));
            put(map::WIDTH, fixed(f.width_mm, 10.0));
            put(map::HEIGHT, fixed(f.height_mm, 10.0));
            put(map::OMEGA, fixed(f.omega_deg, 1000.0));
            block[(map::REPARK - map::RESULT_ID) as usize] = m.repark as u16;
            let s = &m.sigma;
            let sigmas = s
                .a_mm
                .iter()
                .chain(&s.b_mm)
                .chain(&s.c_mm)
                .chain(&s.d_mm)
                .chain([&s.length_mm, &s.width_mm, &s.height_mm])
                .map(|v| sigma(*v, 10.0))
                .chain([sigma(s.omega_deg, 1000.0)]);
            for (k, v) in sigmas.enumerate() {
                block[(map::SIGMA - map::RESULT_ID) as usize + k] = v;
            }
        }
        let changed = self.regs[map::RESULT_ID as usize..] != block
            || self.regs[map::RESULT_VALID as usize] != valid;
        if changed {
            self.regs[map::RESULT_ID as usize..].copy_from_slice(&block);
            self.regs[map::RESULT_VALID as usize] = valid;
            let seq = &mut self.regs[map::RESULT_SEQUENCE as usize];
            *seq = seq.wrapping_add(1);
        }
        changed
    }

    /// The state of the latest measurement and the scanner.
    fn set_state(&mut self, latest: Option<&MeasurementRecord>, scanner: &str) {
        let (state, id, code) = match latest {
            None => (0, 0, 0),
            Some(r) => (
                match r.status {
                    Status::Recording => 1,
                    Status::Processing => 2,
                    Status::Done => 3,
                    Status::Failed => 4,
                },
                r.id as u32,
                r.error_code.unwrap_or(0),
            ),
        };
        self.regs[map::STATE as usize] = state;
        self.put_u32(map::MEASUREMENT_ID, id);
        self.regs[map::ERROR_CODE as usize] = code;
        self.regs[map::SCANNER_STATE as usize] = match scanner {
            "connected" => 1,
            "streaming" => 2,
            "retrying" => 3,
            _ => 0,
        };
    }
}

/// `v * scale` rounded, saturated to i32 (a non-finite value is 0).
fn fixed(v: f64, scale: f64) -> i32 {
    let x = (v * scale).round();
    if x.is_finite() {
        x.clamp(i32::MIN as f64, i32::MAX as f64) as i32
    } else {
        0
    }
}

/// A 1-sigma as u16 in `1/scale` units, 65535 when larger (or unknown).
fn sigma(v: f64, scale: f64) -> u16 {
    let x = (v * scale).round();
    if x.is_finite() && x >= 0.0 {
        x.min(65535.0) as u16
    } else {
        65535
    }
}

/// The server's state: the station, the image and the trucks' numbers.
struct Registers {
    station: Arc<Station>,
    settings: ModbusSettings,
    image: Mutex<Image>,
}

impl Registers {
    fn lock(&self) -> MutexGuard<'_, Image> {
        self.image.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Brings the image up to the station's state.
    fn refresh(&self) {
        let latest = self.station.latest(None);
        let health = self.station.health();
        let scanner = health["scanner"]["state"].as_str().unwrap_or("");
        let mut image = self.lock();
        image.set_state(latest.as_ref(), scanner);
        image.set_result(latest.as_ref());
    }

    fn read(&self, at: u16, count: u16) -> Result<Vec<u16>, ExceptionCode> {
        if !(1..=125).contains(&count) {
            return Err(ExceptionCode::IllegalDataValue);
        }
        let end = at as usize + count as usize;
        if end > map::COUNT as usize {
            return Err(ExceptionCode::IllegalDataAddress);
        }
        Ok(self.lock().regs[at as usize..end].to_vec())
    }

    /// Writes to the command registers; a new trigger counter value starts a measurement.
    fn write(&self, at: u16, values: &[u16]) -> Result<(), ExceptionCode> {
        if values.is_empty() || values.len() > 123 {
            return Err(ExceptionCode::IllegalDataValue);
        }
        let end = at as usize + values.len();
        if end > map::TRIGGER as usize + 1 {
            return Err(ExceptionCode::IllegalDataAddress);
        }
        let trigger = {
            let mut image = self.lock();
            image.regs[at as usize..end].copy_from_slice(values);
            let counter = image.regs[map::TRIGGER as usize];
            (counter != image.regs[map::TRIGGER_ACK as usize])
                .then(|| (counter, image.regs[map::TRUCK_TYPE as usize]))
        };
        if let Some((counter, number)) = trigger {
            let result = match self.settings.trucks.get(&number) {
                None => TRIGGER_UNKNOWN_TRUCK,
                Some(truck) => match self.station.trigger(truck) {
                    Ok(id) => {
                        tracing::info!("modbus: measurement {id} ({truck}) triggered");
                        TRIGGER_ACCEPTED
                    }
                    Err(TriggerError::Busy(_)) => TRIGGER_BUSY,
                    Err(TriggerError::UnknownTruck { .. }) => TRIGGER_UNKNOWN_TRUCK,
                    Err(TriggerError::Stopping) => TRIGGER_STOPPING,
                    Err(TriggerError::Archive(e)) => {
                        tracing::error!("modbus: trigger refused: {e}");
                        TRIGGER_ARCHIVE
                    }
                },
            };
            // The new record is in the station already: the PLC that reads after this
            // write's answer sees its state, and the result block cleared.
            self.refresh();
            let mut image = self.lock();
            image.regs[map::TRIGGER_RESULT as usize] = result;
            image.regs[map::TRIGGER_ACK as usize] = counter;
        }
        Ok(())
    }
}

/// One connection's service (all share the registers).
struct Service {
    registers: Arc<Registers>,
}

impl tokio_modbus::server::Service for Service {
    type Request = SlaveRequest<'static>;
    type Response = Response;
    type Exception = ExceptionCode;
    type Future =
        std::pin::Pin<Box<dyn Future<Output = Result<Response, ExceptionCode>> + Send + 'static>>;

    fn call(&self, req: Self::Request) -> Self::Future {
        let registers = self.registers.clone();
        Box::pin(async move {
            if req.slave != registers.settings.unit_id {
                return Err(ExceptionCode::GatewayTargetDevice);
            }
            match req.request {
                Request::ReadHoldingRegisters(at, n) => {
                    registers.read(at, n).map(Response::ReadHoldingRegisters)
                }
                Request::WriteSingleRegister(at, v) => {
                    // A trigger calls into the station (a lock and a channel), briefly.
                    tokio::task::spawn_blocking(move || registers.write(at, &[v]))
                        .await
                        .map_err(|_| ExceptionCode::ServerDeviceFailure)??;
                    Ok(Response::WriteSingleRegister(at, v))
                }
                Request::WriteMultipleRegisters(at, values) => {
                    let n = values.len() as u16;
                    let values = values.into_owned();
                    tokio::task::spawn_blocking(move || registers.write(at, &values))
                        .await
                        .map_err(|_| ExceptionCode::ServerDeviceFailure)??;
                    Ok(Response::WriteMultipleRegisters(at, n))
                }
                _ => Err(ExceptionCode::IllegalFunction),
            }
        })
    }
}

/// Serves the register map on `listener` until `shutdown` resolves. Every client error
/// (a bad frame, a disconnect mid-request) ends that connection only.
pub async fn serve(
    station: Arc<Station>,
    settings: ModbusSettings,
    listener: tokio::net::TcpListener,
    shutdown: impl Future<Output = ()> + Send + Sync + 'static,
) -> std::io::Result<()> {
    let registers = Arc::new(Registers {
        station: station.clone(),
        settings,
        image: Mutex::new(Image {
            regs: [0; map::COUNT as usize],
        }),
    });
    registers.refresh();
    // Follow the station: every record or health change, and the heartbeat.
    let follower = {
        let registers = registers.clone();
        let mut changes = station.subscribe();
        tokio::spawn(async move {
            let mut beat = tokio::time::interval(Duration::from_secs(1));
            loop {
                tokio::select! {
                    changed = changes.changed() => {
                        if changed.is_err() {
                            break;
                        }
                        let r = registers.clone();
                        let _ = tokio::task::spawn_blocking(move || r.refresh()).await;
                    }
                    _ = beat.tick() => {
                        let mut image = registers.lock();
                        let h = &mut image.regs[map::HEARTBEAT as usize];
                        *h = h.wrapping_add(1);
                    }
                }
            }
        })
    };
    let server = tokio_modbus::server::tcp::Server::new(listener);
    let on_connected = |stream, addr| {
        let registers = registers.clone();
        async move {
            tokio_modbus::server::tcp::accept_tcp_connection(stream, addr, move |_| {
                Ok(Some(Service {
                    registers: registers.clone(),
                }))
            })
        }
    };
    let on_error = |e: std::io::Error| tracing::warn!("modbus: {e}");
    let result = server.serve_until(&on_connected, on_error, shutdown).await;
    follower.abort();
    result.map(|_| ())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_point_rounds_and_saturates() {
        assert_eq!(fixed(4304.26, 10.0), 43043);
        assert_eq!(fixed(-1.495, 1000.0), -1495);
        assert_eq!(fixed(1e300, 10.0), i32::MAX);
        assert_eq!(fixed(f64::NAN, 10.0), 0);
        assert_eq!(sigma(0.74, 10.0), 7);
        assert_eq!(sigma(1e9, 10.0), 65535);
    }

    #[test]
    fn truck_numbers_default_to_alphabetical_and_are_checked() {
        let config = |numbers: Option<&[(&str, u16)]>| ModbusConfig {
            listen: "127.0.0.1:5020".into(),
            unit_id: 1,
            truck_numbers: numbers.map(|n| n.iter().map(|(k, v)| (k.to_string(), *v)).collect()),
        };
        let s = config(None).check(&["heavy", "light"]).unwrap();
        assert_eq!(s.trucks[&1], "heavy");
        assert_eq!(s.trucks[&2], "light");
        let s = config(Some(&[("light", 7), ("heavy", 3)]))
            .check(&["heavy", "light"])
            .unwrap();
        assert_eq!(s.trucks[&7], "light");
        let e = config(Some(&[("light", 1), ("heavy", 1)]))
            .check(&["heavy", "light"])
            .unwrap_err();
        assert!(e[0].1.contains("given to both"), "{e:?}");
        let e = config(Some(&[("light", 1)]))
            .check(&["heavy", "light"])
            .unwrap_err();
        assert!(e[0].1.contains("`heavy` no number"), "{e:?}");
    }

    #[test]
    fn every_register_of_the_map_is_in_the_document() {
        let doc = include_str!("../../docs/robot-interface.md");
        for (name, at) in [
            ("truck type", map::TRUCK_TYPE),
            ("trigger counter", map::TRIGGER),
            ("trigger result", map::TRIGGER_RESULT),
            ("trigger acknowledged", map::TRIGGER_ACK),
            ("heartbeat", map::HEARTBEAT),
            ("state", map::STATE),
            ("measurement id", map::MEASUREMENT_ID),
            ("error code", map::ERROR_CODE),
            ("scanner state", map::SCANNER_STATE),
            ("result valid", map::RESULT_VALID),
            ("result sequence", map::RESULT_SEQUENCE),
            ("result id", map::RESULT_ID),
            ("A x", map::CORNER_A),
            ("B x", map::CORNER_B),
            ("C x", map::CORNER_C),
            ("D x", map::CORNER_D),
            ("length", map::LENGTH),
            ("width", map::WIDTH),
            ("height", map::HEIGHT),
            ("omega", map::OMEGA),
            ("repark", map::REPARK),
            ("sigma A x", map::SIGMA),
        ] {
            let row = format!("| {at} | {} | {name} |", 40001 + at as u32);
            assert!(doc.contains(&row), "docs/robot-interface.md lacks `{row}`");
        }
        assert!(doc.contains(&format!("addresses 0..{}", map::COUNT - 1)));
    }
}
