//! `bedscan station STATION.yaml [--check]`: the station service of one bay (docs/station.md).

use std::path::PathBuf;
use std::sync::Arc;

use bedscan_station::{Station, StationConfig};

use crate::Failure;

pub const ABOUT: &str =
    "Run the station service: record sweeps from the scanner, measure trucks on request, serve the results over HTTP";

#[derive(clap::Args)]
pub struct Args {
    /// The station file (listen, scanner, calibration, trucks, params, sweep, platform, archive).
    pub station: PathBuf,
    /// Only check the station file and every truck pipeline with the station's params; exit
    /// code 2 on any error.
    #[arg(long)]
    pub check: bool,
}

/// Loads the station file and validates every truck pipeline with its params.
pub fn check(path: &std::path::Path) -> Result<StationConfig, Failure> {
    let config = StationConfig::load(path)?;
    let warnings = config.check_trucks(&bedscan_stages::builtin_registry())?;
    for w in &warnings {
        eprintln!("warning: {w}");
    }
    Ok(config)
}

/// The line a good station file gets: `FILE: ok (2 truck types: heavy, light)`.
pub fn summary(path: &std::path::Path, config: &StationConfig) -> String {
    format!(
        "{}: ok ({} truck type{}: {})",
        path.display(),
        config.trucks.len(),
        if config.trucks.len() == 1 { "" } else { "s" },
        config.trucks.keys().cloned().collect::<Vec<_>>().join(", ")
    )
}

pub fn run(args: Args) -> Result<(), Failure> {
    let config = check(&args.station)?;
    if args.check {
        println!("{}", summary(&args.station, &config));
        return Ok(());
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| Failure::run(format!("cannot start the async runtime: {e}")))?;
    // Installed before anything starts: a signal never finds the default action.
    let stop = crate::stop_on_signals()?;
    let listen = config.listen;
    let link = bedscan_station::tcp::TcpLink::new(&config);
    runtime.block_on(async move {
        // Bind first: a taken port is an error before anything connects to the scanner.
        let listener = tokio::net::TcpListener::bind(listen)
            .await
            .map_err(|e| Failure::run(format!("cannot listen on {listen}: {e} (`listen:` in {})", args.station.display())))?;
        let address = listener.local_addr().map_err(Failure::run)?;
        let modbus = match config.modbus.clone() {
            Some(m) => {
                let l = tokio::net::TcpListener::bind(m.listen).await.map_err(|e| {
                    Failure::run(format!("cannot listen on {}: {e} (`modbus.listen:` in {})", m.listen, args.station.display()))
                })?;
                Some((m, l))
            }
            None => None,
        };
        let opcua = match config.opcua.clone() {
            Some(o) => {
                let l = tokio::net::TcpListener::bind(o.listen).await.map_err(|e| {
                    Failure::run(format!("cannot listen on {}: {e} (`opcua.endpoint:` in {})", o.listen, args.station.display()))
                })?;
                Some((o, l))
            }
            None => None,
        };
        let station = Arc::new(Station::start(config, Box::new(link)).map_err(Failure::run)?);
        println!("bedscan station: http://{address}/ (API: /measurements, /health); Ctrl-C stops");
        let (modbus_stop, modbus_stopped) = tokio::sync::oneshot::channel::<()>();
        if let Some((settings, listener)) = modbus {
            println!(
                "bedscan station: Modbus TCP on {} (unit {}; docs/robot-interface.md)",
                listener.local_addr().map_err(Failure::run)?,
                settings.unit_id
            );
            let served = bedscan_station::modbus::serve(station.clone(), settings, listener, async move {
                let _ = modbus_stopped.await;
            });
            tokio::spawn(async move {
                if let Err(e) = served.await {
                    eprintln!("bedscan station: the Modbus server failed: {e}");
                }
            });
        }
        let (opcua_stop, opcua_stopped) = tokio::sync::oneshot::channel::<()>();
        if let Some((settings, listener)) = opcua {
            let settings = settings.bound_to(&listener);
            println!(
                "bedscan station: OPC UA on {} ({}; docs/robot-interface.md)",
                settings.url(),
                settings.describe()
            );
            let served = bedscan_station::opcua::serve(station.clone(), settings, listener, async move {
                let _ = opcua_stopped.await;
            });
            tokio::spawn(async move {
                if let Err(e) = served.await {
                    eprintln!("bedscan station: the OPC UA server failed: {e}");
                }
            });
        }
        let stopping = station.clone();
        let shutdown = async move {
            wait_for_signal(stop).await;
            eprintln!("bedscan station: stopping");
            // Fails a running sweep, joins the worker; ends the event streams.
            let _ = tokio::task::spawn_blocking(move || stopping.shutdown()).await;
        };
        bedscan_station::http::serve(station.clone(), listener, shutdown)
            .await
            .map_err(|e| Failure::run(format!("the HTTP server failed: {e}")))?;
        let _ = modbus_stop.send(());
        let _ = opcua_stop.send(());
        station.shutdown();
        Ok(())
    })
}

/// Ctrl-C, SIGTERM (what systemd sends) or SIGHUP; a second one ends the process at once
/// ([`crate::stop_on_signals`]).
async fn wait_for_signal(stop: Arc<std::sync::atomic::AtomicBool>) {
    while !stop.load(std::sync::atomic::Ordering::SeqCst) {
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
}
