//! `bedscan emulate CAPTURE [--listen HOST:PORT] [--speed F] [--loop] [faults...]`: serves a
//! capture over TCP like the scanner that recorded it, until Ctrl-C.

use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use bedscan_scanner::{Emulator, EmulatorOptions, Faults, Recording, PORT_COLA_A, PORT_COLA_B};
use bedscan_sick::Dialect;

use crate::Failure;

pub const ABOUT: &str =
    "Serve a capture like a SICK scanner over TCP (SOPAS answers, paced LMDscandata, fault injection)";

#[derive(clap::Args)]
pub struct Args {
    /// The capture: raw CoLa-A/CoLa-B stream (bedscan simulate, bedscan record) or .pcapng.json.
    pub capture: PathBuf,
    /// Address to listen on (port 0 picks a free one). Default: 127.0.0.1 and the capture
    /// dialect's port (2111 CoLa-A, 2112 CoLa-B).
    #[arg(long, value_name = "HOST:PORT")]
    pub listen: Option<String>,
    /// Time stamps are divided by this: 2 serves the sweep twice as fast.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Start the sweep again after its last telegram (stamps and counters repeat).
    #[arg(long = "loop")]
    pub looping: bool,
    /// Fault: close the connection after N scan telegrams of a subscription.
    #[arg(long, value_name = "N")]
    pub close_after: Option<u64>,
    /// Fault: after N scan telegrams, send and answer nothing (the connection stays open).
    #[arg(long, value_name = "N")]
    pub stall_after: Option<u64>,
    /// Fault: corrupt the scan telegram of 0-based index K of every subscription.
    #[arg(long, value_name = "K")]
    pub corrupt_telegram: Option<u64>,
    /// Fault: refuse every login (SetAccessMode answers 0).
    #[arg(long)]
    pub refuse_login: bool,
    /// Fault: answer a command with an sFA error code, e.g. `LMCstartmeas=1` (repeatable).
    #[arg(long = "fail", value_name = "COMMAND=CODE", value_parser = parse_fail)]
    pub fail: Vec<(String, u16)>,
    /// Fault: never answer this command, e.g. `SCdevicestate` (repeatable).
    #[arg(long = "ignore", value_name = "COMMAND")]
    pub ignore: Vec<String>,
    /// Answer DeviceIdent with this device name.
    #[arg(long)]
    pub device_name: Option<String>,
    /// Seconds SCdevicestate reads "busy" after Run or LMCstartmeas.
    #[arg(long, default_value_t = 0.0)]
    pub ready_delay_s: f64,
    /// Connections served at once.
    #[arg(long, default_value_t = 8)]
    pub max_connections: usize,
}

fn parse_fail(s: &str) -> Result<(String, u16), String> {
    let (name, code) = s
        .split_once('=')
        .ok_or_else(|| format!("`{s}`: give COMMAND=CODE, e.g. LMCstartmeas=1"))?;
    let code = code
        .parse()
        .map_err(|_| format!("`{code}`: the sFA code is a number 0-65535"))?;
    if name.is_empty() {
        return Err(format!("`{s}`: the command name is empty"));
    }
    Ok((name.to_string(), code))
}

pub fn run(args: Args) -> Result<(), Failure> {
    if !(args.ready_delay_s.is_finite() && args.ready_delay_s >= 0.0) {
        return Err(Failure::invalid("--ready-delay-s must be a number of seconds >= 0"));
    }
    if !(args.speed.is_finite() && args.speed > 0.0) {
        return Err(Failure::invalid(format!("--speed must be a positive number, not {}", args.speed)));
    }
    let recording = Recording::load(&args.capture).map_err(Failure::invalid)?;
    let listen = args.listen.clone().unwrap_or_else(|| {
        let port = match recording.dialect {
            Dialect::ColaA => PORT_COLA_A,
            Dialect::ColaB => PORT_COLA_B,
        };
        format!("127.0.0.1:{port}")
    });
    let options = EmulatorOptions {
        speed: args.speed,
        looping: args.looping,
        faults: Faults {
            close_after: args.close_after,
            stall_after: args.stall_after,
            corrupt_telegram: args.corrupt_telegram,
            refuse_login: args.refuse_login,
            sfa: args.fail,
            ignore: args.ignore,
        },
        max_connections: args.max_connections.max(1),
        ready_delay: Duration::from_secs_f64(args.ready_delay_s),
        device_name: args.device_name,
    };
    let stop = crate::stop_on_signals()?;
    let (scans, dialect, seconds) = (
        recording.scans.len(),
        recording.dialect,
        recording.duration_us() as f64 / 1e6,
    );
    let emulator = Emulator::start(Arc::new(recording), &listen, options).map_err(Failure::run)?;
    // The first line names the address (tests and scripts read the port from it).
    let mut stdout = std::io::stdout();
    let _ = writeln!(stdout, "listening on {}", emulator.addr());
    let _ = writeln!(
        stdout,
        "serving {} ({scans} scan telegrams, {dialect:?}, {:.2} s at speed {}{}); Ctrl-C stops",
        args.capture.display(),
        seconds / args.speed,
        args.speed,
        if args.looping { ", looping" } else { "" }
    );
    let _ = stdout.flush();
    while !stop.load(Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(50));
    }
    let stats = emulator.stats();
    emulator.shutdown();
    let _ = writeln!(
        std::io::stdout(),
        "stopped: {} connections, {} subscriptions, {} scan telegrams sent",
        stats.connections,
        stats.subscriptions,
        stats.scan_telegrams_sent
    );
    Ok(())
}
