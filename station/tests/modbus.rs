//! The Modbus TCP front-end as the robot's PLC sees it, driven by a real Modbus client
//! (tokio-modbus's) on 127.0.0.1: trigger, wait for done, read the figures and compare them
//! with the station's record (what `GET /measurements/{id}` serves); the exception answers;
//! a reader polling during updates never sees a mixed result.

mod common;

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use bedscan_station::modbus::{self, map};
use bedscan_station::tcp::TcpLink;
use bedscan_station::{ScannerLink, Station, StationConfig, Status};
use common::*;
use tokio_modbus::client::{Context, Reader, Writer};
use tokio_modbus::prelude::*;

const MODBUS: &str =
    "modbus: { listen: \"127.0.0.1:0\", unit_id: 7, truck_numbers: { light: 2, heavy: 1 } }\n";

/// A station with its Modbus server on a free port, served from a runtime of its own.
struct Plc {
    addr: SocketAddr,
    station: Arc<Station>,
    runtime: tokio::runtime::Runtime,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
}

impl Drop for Plc {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        self.station.shutdown();
    }
}

fn serve(config: StationConfig, link: Box<dyn ScannerLink>) -> Plc {
    let settings = config.modbus.clone().expect("a modbus block");
    let station = Arc::new(Station::start(config, link).unwrap());
    let runtime = runtime();
    let listener = runtime
        .block_on(tokio::net::TcpListener::bind(settings.listen))
        .unwrap();
    let addr = listener.local_addr().unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    runtime.spawn(modbus::serve(
        station.clone(),
        settings,
        listener,
        async move {
            let _ = stopped.await;
        },
    ));
    Plc {
        addr,
        station,
        runtime,
        stop: Some(stop),
    }
}

impl Plc {
    fn client(&self, unit: u8) -> Context {
        self.runtime
            .block_on(tcp::connect_slave(self.addr, Slave(unit)))
            .unwrap()
    }
    fn read(&self, ctx: &mut Context, at: u16, n: u16) -> Result<Vec<u16>, ExceptionCode> {
        self.runtime
            .block_on(ctx.read_holding_registers(at, n))
            .expect("a Modbus answer")
    }
    fn write(&self, ctx: &mut Context, at: u16, values: &[u16]) -> Result<(), ExceptionCode> {
        self.runtime
            .block_on(ctx.write_multiple_registers(at, values))
            .expect("a Modbus answer")
    }
    /// Polls the state register until the measurement is final.
    fn wait_final(&self, ctx: &mut Context, id: u32) -> Vec<u16> {
        let t0 = Instant::now();
        loop {
            let regs = self.read(ctx, 0, map::COUNT).unwrap();
            if u32_at(&regs, map::MEASUREMENT_ID) == id && regs[map::STATE as usize] >= 3 {
                return regs;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(300),
                "not final: {regs:?}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

fn u32_at(regs: &[u16], at: u16) -> u32 {
    (regs[at as usize] as u32) << 16 | regs[at as usize + 1] as u32
}

fn i32_at(regs: &[u16], at: u16) -> i32 {
    u32_at(regs, at) as i32
}

/// The figures of a done record as the register map says they are written.
fn assert_figures_match(regs: &[u16], record: &bedscan_station::MeasurementRecord) {
    let m = record.measurement.as_ref().unwrap();
    let mm = |v: &serde_json::Value| (v.as_f64().unwrap() * 10.0).round() as i32;
    assert_eq!(u32_at(regs, map::RESULT_ID) as u64, record.id);
    for (at, key) in [
        (map::CORNER_A, "a_mm"),
        (map::CORNER_B, "b_mm"),
        (map::CORNER_C, "c_mm"),
        (map::CORNER_D, "d_mm"),
    ] {
        for k in 0..3 {
            assert_eq!(
                i32_at(regs, at + 2 * k),
                mm(&m[key][k as usize]),
                "{key}[{k}]"
            );
        }
    }
    assert_eq!(i32_at(regs, map::LENGTH), mm(&m["length_mm"]));
    assert_eq!(i32_at(regs, map::WIDTH), mm(&m["width_mm"]));
    assert_eq!(i32_at(regs, map::HEIGHT), mm(&m["height_mm"]));
    assert_eq!(
        i32_at(regs, map::OMEGA),
        (m["omega_deg"].as_f64().unwrap() * 1000.0).round() as i32
    );
    assert_eq!(
        regs[map::REPARK as usize],
        m["repark"].as_bool().unwrap() as u16
    );
    let sigma_length = (m["sigma"]["length_mm"].as_f64().unwrap() * 10.0).round();
    assert_eq!(
        regs[map::SIGMA as usize + 12] as f64,
        sigma_length.min(65535.0)
    );
}

#[test]
fn a_plc_triggers_over_modbus_and_reads_the_figures_of_the_record() {
    let dir = tempfile::tempdir().unwrap();
    let (_emulator, config) = emulated_bay(dir.path(), MODBUS);
    let link = TcpLink::new(&config);
    let plc = serve(config, Box::new(link));
    let mut ctx = plc.client(7);

    let regs = plc.read(&mut ctx, 0, map::COUNT).unwrap();
    assert_eq!(regs[map::STATE as usize], 0, "no measurement yet");
    assert_eq!(regs[map::RESULT_VALID as usize], 0);
    // An unknown truck type number is refused, nothing starts.
    plc.write(&mut ctx, map::TRUCK_TYPE, &[9, 1]).unwrap();
    let r = plc.read(&mut ctx, map::TRIGGER_RESULT, 2).unwrap();
    assert_eq!(r, [modbus::TRIGGER_UNKNOWN_TRUCK, 1]);
    assert!(plc.station.latest(None).is_none());

    // Truck type 2 is `light` by the station file's numbers.
    plc.write(&mut ctx, map::TRUCK_TYPE, &[2, 2]).unwrap();
    let r = plc.read(&mut ctx, map::TRIGGER_RESULT, 2).unwrap();
    assert_eq!(r, [modbus::TRIGGER_ACCEPTED, 2]);
    let id = plc.station.latest(None).unwrap().id as u32;
    // The same counter again does not start a second one.
    plc.write(&mut ctx, map::TRIGGER, &[2]).unwrap();
    let regs = plc.wait_final(&mut ctx, id);
    assert_eq!(plc.station.list(10).len(), 1);
    let record = plc.station.get(id as u64).unwrap();
    assert_eq!(record.status, Status::Done, "{record:#?}");
    assert_eq!(record.truck_type, "light");
    assert_eq!(regs[map::STATE as usize], 3);
    assert_eq!(regs[map::ERROR_CODE as usize], 0);
    assert_eq!(regs[map::RESULT_VALID as usize], 1);
    assert_figures_match(&regs, &record);
    // Corner A as the PLC decodes it, against the simulator's truth.
    let truth = &bay().truth;
    for k in 0..3 {
        let a = i32_at(&regs, map::CORNER_A + 2 * k) as f64 / 10.0;
        assert!(
            (a - truth.a_mm[k as usize]).abs() < 6.0,
            "A[{k}] {a} vs {truth:?}"
        );
    }
    let sequence = regs[map::RESULT_SEQUENCE as usize];

    // A second trigger: the result is invalid from the write's answer on, until done.
    plc.write(&mut ctx, map::TRUCK_TYPE, &[2, 3]).unwrap();
    let regs = plc.read(&mut ctx, 0, map::COUNT).unwrap();
    assert_eq!(regs[map::TRIGGER_RESULT as usize], modbus::TRIGGER_ACCEPTED);
    assert_eq!(regs[map::RESULT_VALID as usize], 0, "{regs:?}");
    assert_eq!(u32_at(&regs, map::RESULT_ID), 0);
    assert_ne!(regs[map::RESULT_SEQUENCE as usize], sequence);
    assert!(matches!(regs[map::STATE as usize], 1 | 2), "{regs:?}");
    let second = u32_at(&regs, map::MEASUREMENT_ID);
    assert_eq!(second, id + 1);
    // While it runs, another trigger is refused as busy.
    plc.write(&mut ctx, map::TRIGGER, &[4]).unwrap();
    let r = plc.read(&mut ctx, map::TRIGGER_RESULT, 2).unwrap();
    if plc.station.get(second as u64).unwrap().status.is_final() {
        eprintln!("(the second measurement ended before the busy check)");
    } else {
        assert_eq!(r, [modbus::TRIGGER_BUSY, 4]);
    }
    let regs = plc.wait_final(&mut ctx, second);
    assert_figures_match(&regs, &plc.station.get(second as u64).unwrap());
    // The heartbeat counts.
    let beat = regs[map::HEARTBEAT as usize];
    std::thread::sleep(Duration::from_millis(1100));
    let now = plc.read(&mut ctx, map::HEARTBEAT, 1).unwrap()[0];
    assert_ne!(now, beat);
}

#[test]
fn exceptions_for_bad_requests_and_a_broken_client_leaves_the_station_up() {
    let dir = tempfile::tempdir().unwrap();
    let file = station_file(dir.path(), UNTIL_ALPHA, MODBUS);
    let config = StationConfig::load(&file).unwrap();
    let plc = serve(config, Box::new(FakeLink::new(FakeFaults::default())));
    let mut ctx = plc.client(7);
    use ExceptionCode::*;
    assert_eq!(
        plc.read(&mut ctx, map::COUNT - 2, 3),
        Err(IllegalDataAddress)
    );
    assert_eq!(plc.read(&mut ctx, 1000, 1), Err(IllegalDataAddress));
    assert_eq!(plc.read(&mut ctx, 0, 126), Err(IllegalDataValue));
    assert_eq!(
        plc.write(&mut ctx, map::STATE, &[1]),
        Err(IllegalDataAddress)
    );
    assert_eq!(
        plc.write(&mut ctx, map::TRIGGER, &[1, 1]),
        Err(IllegalDataAddress)
    );
    let coils = plc.runtime.block_on(ctx.read_coils(0, 1)).unwrap();
    assert_eq!(coils, Err(IllegalFunction));
    let input = plc
        .runtime
        .block_on(ctx.read_input_registers(0, 1))
        .unwrap();
    assert_eq!(input, Err(IllegalFunction));
    let mut other = plc.client(8);
    assert_eq!(plc.read(&mut other, 0, 1), Err(GatewayTargetDevice));
    assert!(plc.station.latest(None).is_none(), "nothing was triggered");

    // A client that sends half a request and goes away, and one that sends garbage.
    use std::io::Write;
    let mut half = std::net::TcpStream::connect(plc.addr).unwrap();
    half.write_all(&[0x00, 0x01, 0x00, 0x00, 0x00, 0x06, 7, 0x03])
        .unwrap();
    drop(half);
    let mut garbage = std::net::TcpStream::connect(plc.addr).unwrap();
    garbage.write_all(&[0xff; 300]).unwrap();
    drop(garbage);
    // The station and the first client go on.
    let regs = plc.read(&mut ctx, 0, map::COUNT).unwrap();
    assert_eq!(regs.len(), map::COUNT as usize);
    plc.write(&mut ctx, map::TRUCK_TYPE, &[2, 1]).unwrap();
    assert_eq!(
        plc.read(&mut ctx, map::TRIGGER_RESULT, 1).unwrap()[0],
        modbus::TRIGGER_ACCEPTED
    );
    let id = plc.station.latest(None).unwrap().id as u32;
    let regs = plc.wait_final(&mut ctx, id);
    assert_eq!(regs[map::STATE as usize], 3);
}

#[test]
fn a_reader_polling_during_updates_never_sees_a_mixed_result() {
    let dir = tempfile::tempdir().unwrap();
    let file = station_file(dir.path(), UNTIL_ALPHA, MODBUS);
    let config = StationConfig::load(&file).unwrap();
    let link = FakeLink::new(FakeFaults::default());
    let handle = link.faults.clone();
    let plc = serve(config, Box::new(link));
    let mut trigger = plc.client(7);
    let mut reader = plc.client(7);
    let mut snapshots = vec![];
    // Three measurements, the middle one failing (connection lost mid-sweep), read all the
    // time by a second client.
    for (counter, fail) in [(1u16, false), (2, true), (3, false)] {
        handle.lock().unwrap().close_after = fail.then_some(40);
        plc.write(&mut trigger, map::TRUCK_TYPE, &[2, counter])
            .unwrap();
        let id = plc.station.latest(None).unwrap().id as u32;
        loop {
            let regs = plc.read(&mut reader, 0, map::COUNT).unwrap();
            let last = u32_at(&regs, map::MEASUREMENT_ID) == id && regs[map::STATE as usize] >= 3;
            snapshots.push(regs);
            if last {
                break;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    assert!(snapshots.len() > 10, "{} snapshots", snapshots.len());
    let records: Vec<_> = (1..=3).map(|id| plc.station.get(id).unwrap()).collect();
    assert_eq!(records[1].status, Status::Failed);
    assert_eq!(records[1].error_code, Some(11));
    let mut valid = 0;
    for regs in &snapshots {
        let result_id = u32_at(regs, map::RESULT_ID);
        if regs[map::RESULT_VALID as usize] == 1 {
            // Valid: the whole block is the one of the measurement it names, which is the
            // latest, done.
            valid += 1;
            assert_eq!(result_id, u32_at(regs, map::MEASUREMENT_ID));
            assert_eq!(regs[map::STATE as usize], 3);
            assert_figures_match(regs, &records[result_id as usize - 1]);
        } else {
            assert_eq!(result_id, 0, "an invalid result block is cleared: {regs:?}");
            assert!(regs[map::RESULT_ID as usize..].iter().all(|&r| r == 0));
            if regs[map::STATE as usize] == 4 {
                assert_eq!(regs[map::ERROR_CODE as usize], 11);
            }
        }
    }
    assert!(valid >= 2, "{valid} valid snapshots");
}
