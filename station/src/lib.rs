//! bedscan's station service for one loading bay: it records sweeps from the scanner,
//! measures a truck on request with the truck type's pipeline, archives everything needed
//! to re-run each measurement offline, and serves the results.
//!
//! The core is the [`Station`] handle, independent of any front-end: it owns the state
//! machine of a measurement (`recording` -> `processing` -> `done` | `failed`), the history
//! (re-read from the archive at start, so ids survive a restart) and the health (scanner
//! connection, calibration age, busy or not). The HTTP API and the operator page
//! ([`http`]) are one front-end of it; others (Modbus, OPC UA) attach the same way:
//!
//! | call | what |
//! |---|---|
//! | [`Station::start`]`(config, link)` | opens the archive, starts the worker (which connects to the scanner and keeps retrying with backoff) |
//! | [`Station::trigger`]`(truck_type)` | starts a measurement; its id at once, or [`TriggerError::Busy`] / [`TriggerError::UnknownTruck`] |
//! | [`Station::get`]`(id)`, [`Station::latest`]`(status)`, [`Station::list`]`(limit)` | [`MeasurementRecord`]s |
//! | [`Station::health`]`()` | the `/health` document |
//! | [`Station::subscribe`]`()` | a `tokio::sync::watch` counter that changes with every record or health change |
//! | [`Station::shutdown`]`()` | fails a running sweep, joins the worker |
//!
//! ```no_run
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! # fn link() -> Box<dyn bedscan_station::ScannerLink> { unimplemented!() }
//! use bedscan_station::{Station, StationConfig, Status};
//! let config = StationConfig::load("station.yaml".as_ref())?;
//! let station = Station::start(config, link())?;
//! let id = station.trigger("light")?;
//! // async code waits with `station.subscribe().changed().await` instead
//! while !station.get(id).unwrap().status.is_final() {
//!     std::thread::sleep(std::time::Duration::from_millis(50));
//! }
//! let record = station.get(id).unwrap();
//! assert!(record.status == Status::Done || record.error.is_some());
//! # Ok(()) }
//! ```
//!
//! The worker is one thread that owns the scanner link: a measurement never runs beside
//! another, and a panic inside one (a stage, a plugin) fails that measurement with the
//! message and leaves the station up.

pub mod archive;
pub mod config;
pub mod hooks;
pub mod http;
pub mod link;
pub mod modbus;
pub mod opcua;
pub mod process;
pub mod record;
mod station;
pub mod sweep;
pub mod tcp;

pub use config::StationConfig;
pub use link::{LinkError, ScannerLink};
pub use record::{Failure, FailureKind, MeasurementRecord, Status};
pub use station::{ScannerHealth, Station, TriggerError};
