//! The station as the robot and the bay screen see it: the HTTP API on 127.0.0.1 (a free
//! port), the real TCP link against `bedscan-scanner`'s emulator serving a simulated truck,
//! and the operator page in a real headless browser (Debian's chromium).

mod common;

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use bedscan_scanner::{Emulator, EmulatorOptions, Faults, Recording};
use bedscan_station::tcp::TcpLink;
use bedscan_station::{Station, StationConfig};
use common::*;

/// Polls `GET /measurements/{id}` until the record is final (and has its pictures, when done).
fn wait_http(addr: SocketAddr, id: u64) -> serde_json::Value {
    let t0 = Instant::now();
    loop {
        let (code, body) = http(addr, "GET", &format!("/measurements/{id}"), "");
        assert_eq!(code, 200, "{body}");
        let r = json(&body);
        let status = r["status"].as_str().unwrap();
        if status == "failed" || (status == "done" && !r["times"]["pictures_unix_s"].is_null()) {
            return r;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(300),
            "measurement {id} did not end: {r:#}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

struct Served {
    addr: SocketAddr,
    station: Arc<Station>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    server: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Served {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        self.station.shutdown();
        if let Some(s) = self.server.take() {
            let _ = s.join();
        }
    }
}

fn serve(config: StationConfig) -> Served {
    let link = TcpLink::new(&config);
    let station = Arc::new(Station::start(config, Box::new(link)).unwrap());
    let runtime = runtime();
    let listener = runtime
        .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
        .unwrap();
    let addr = listener.local_addr().unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let (s, for_stop) = (station.clone(), station.clone());
    let server = std::thread::spawn(move || {
        runtime
            .block_on(bedscan_station::http::serve(s, listener, async move {
                let _ = stopped.await;
                let _ = tokio::task::spawn_blocking(move || for_stop.shutdown()).await;
            }))
            .unwrap();
    });
    Served {
        addr,
        station,
        stop: Some(stop),
        server: Some(server),
    }
}

#[test]
fn the_api_measures_a_truck_served_by_the_emulator_and_reports_faults() {
    let recording = Arc::new(Recording::from_bytes(&bay().capture, "bay-light-truck").unwrap());
    let options = EmulatorOptions {
        speed: 20.0,
        ..Default::default()
    };
    let emulator = Emulator::start(recording, "127.0.0.1:0", options).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let served = serve_against(&emulator, dir.path());
    let addr = served.addr;

    // Bad requests: 400 with the reason, nothing started.
    for (body, reason) in [
        ("", "the body is empty"),
        ("{truck_type: light}", "not a valid request"),
        (r#"{"truck": "light"}"#, "unknown field `truck`"),
        (r#"{"truck_type": 3}"#, "invalid type"),
        (
            r#"{"truck_type": "tipper"}"#,
            "unknown truck type `tipper`: the station knows heavy, light",
        ),
    ] {
        let (code, text) = http(addr, "POST", "/measurements", body);
        assert_eq!(code, 400, "{body}: {text}");
        let e = json(&text);
        assert!(
            e["error"].as_str().unwrap().contains(reason),
            "{body}: {text}"
        );
        assert_eq!(e["truck_types"], serde_json::json!(["heavy", "light"]));
    }
    assert_eq!(http(addr, "GET", "/measurements/latest", "").0, 404);
    assert_eq!(http(addr, "GET", "/measurements/abc", "").0, 400);
    assert_eq!(http(addr, "GET", "/measurements/99", "").0, 404);
    assert_eq!(http(addr, "GET", "/measurements?limit=0", "").0, 400);
    assert_eq!(http(addr, "GET", "/measurements?lmit=3", "").0, 400);
    assert_eq!(
        http(addr, "GET", "/measurements/latest?status=finished", "").0,
        400
    );
    assert_eq!(http(addr, "GET", "/nothing", "").0, 404);

    // The scanner is connected through the real SOPAS start-up.
    let t0 = Instant::now();
    while json(&http(addr, "GET", "/health", "").1)["scanner"]["state"] != "connected" {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "{}",
            http(addr, "GET", "/health", "").1
        );
        std::thread::sleep(Duration::from_millis(20));
    }

    // A measurement: 202 with its id, 409 while it runs, then done with the figures.
    let (code, text) = http(addr, "POST", "/measurements", r#"{"truck_type": "light"}"#);
    assert_eq!(code, 202, "{text}");
    let id = json(&text)["id"].as_u64().unwrap();
    let (code, text) = http(addr, "POST", "/measurements", r#"{"truck_type": "light"}"#);
    assert_eq!(code, 409, "{text}");
    assert_eq!(json(&text)["running"], id);
    assert!(json(&http(addr, "GET", "/health", "").1)["busy"]
        .as_bool()
        .unwrap());
    let record = wait_http(addr, id);
    assert_eq!(record["status"], "done", "{record:#}");
    assert_close_to_truth(&record["measurement"], &bay().truth);
    // The archived capture holds every byte received from the subscription on (the
    // `sEA LMDscandata 1` answer, then the scan telegrams, byte for byte as served).
    let capture = std::fs::read(dir.path().join(format!("archive/{id:06}/capture.cola"))).unwrap();
    let frames: Vec<&[u8]> = capture.split_inclusive(|&b| b == 0x03).collect();
    assert_eq!(frames[0], b"\x02sEA LMDscandata 1\x03");
    let scans: Vec<&[u8]> = frames
        .iter()
        .copied()
        .filter(|f| f.starts_with(b"\x02sSN LMDscandata "))
        .collect();
    assert_eq!(
        scans.len() as u64,
        record["sweep"]["scans"].as_u64().unwrap()
    );
    assert!(scans.len() > bay().frames.len() * 9 / 10);
    for (i, (got, sent)) in scans.iter().zip(bay().frames.iter()).enumerate() {
        assert!(got == sent, "scan telegram {i} differs from the served one");
    }
    assert_eq!(
        json(&http(addr, "GET", "/measurements/latest", "").1)["id"],
        id
    );
    let list = json(&http(addr, "GET", "/measurements?limit=5", "").1);
    assert_eq!(list["measurements"].as_array().unwrap().len(), 1);
    let (code, svg) = http(
        addr,
        "GET",
        &format!("/measurements/{id}/files/bed-top.svg"),
        "",
    );
    assert_eq!(code, 200);
    assert!(svg.contains("<svg"), "{}", &svg[..svg.len().min(200)]);
    assert_eq!(
        http(
            addr,
            "GET",
            &format!("/measurements/{id}/files/..%2Fstation.yaml"),
            ""
        )
        .0,
        404
    );
    let (code, page) = http(addr, "GET", "/", "");
    assert_eq!(code, 200);
    assert!(page.contains("bedscan station") && page.contains("/events"));

    operator_page_shows(addr, &record);
}

#[test]
fn a_connection_the_emulator_closes_mid_sweep_fails_that_measurement_and_the_next_reconnects() {
    let recording = Arc::new(Recording::from_bytes(&bay().capture, "bay-light-truck").unwrap());
    let options = EmulatorOptions {
        speed: 20.0,
        faults: Faults {
            close_after: Some(40),
            ..Default::default()
        },
        ..Default::default()
    };
    let emulator = Emulator::start(recording, "127.0.0.1:0", options).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let served = serve_against(&emulator, dir.path());
    let addr = served.addr;
    let (code, text) = http(addr, "POST", "/measurements", r#"{"truck_type": "light"}"#);
    assert_eq!(code, 202, "{text}");
    let r = wait_http(addr, json(&text)["id"].as_u64().unwrap());
    assert_eq!(r["status"], "failed", "{r:#}");
    assert!(r["error"].as_str().unwrap().contains("lost"), "{r:#}");
    assert!(r["measurement"].is_null());
    assert!(
        r["files"]
            .as_array()
            .unwrap()
            .iter()
            .any(|f| f == "capture.partial.cola"),
        "{r:#}"
    );
    // The faults apply to new connections: the station reconnects after the loss, maybe
    // before the faults are lifted, so one more sweep may be cut; the one after is clean.
    emulator.set_faults(Faults::default());
    let mut done = false;
    for _ in 0..2 {
        let (code, text) = http(addr, "POST", "/measurements", r#"{"truck_type": "light"}"#);
        assert_eq!(code, 202, "{text}");
        let r = wait_http(addr, json(&text)["id"].as_u64().unwrap());
        if r["status"] == "done" {
            done = true;
            break;
        }
        assert!(r["error"].as_str().unwrap().contains("lost"), "{r:#}");
    }
    assert!(
        done,
        "the station did not recover after the connection loss"
    );
    assert!(emulator.stats().connections >= 2);
}

/// The operator page, rendered by a real browser, shows the finished measurement's figures
/// and its top-view picture.
fn operator_page_shows(addr: SocketAddr, record: &serde_json::Value) {
    let chromium = ["chromium", "chromium-browser", "google-chrome"]
        .into_iter()
        .find(|c| {
            std::process::Command::new(c)
                .arg("--version")
                .output()
                .is_ok_and(|o| o.status.success())
        });
    let Some(chromium) = chromium else {
        let message = "NO BROWSER: chromium is not installed, so the operator page was NOT tested in a browser (apt-get install chromium; .ci/run installs it)";
        assert!(std::env::var_os("CI").is_none(), "{message}");
        eprintln!("\n!!!!! {message} !!!!!\n");
        return;
    };
    let profile = tempfile::tempdir().unwrap();
    // `events=0`: no event stream, which would hold the browser's virtual time forever.
    let browse = |what: &str| {
        std::process::Command::new("timeout")
            .arg("120")
            .arg(chromium)
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--virtual-time-budget=5000",
                "--hide-scrollbars",
                "--window-size=1280,900",
                what,
            ])
            .arg(format!("--user-data-dir={}", profile.path().display()))
            .arg(format!("http://{addr}/?events=0"))
            .output()
            .unwrap()
    };
    let out = browse("--dump-dom");
    let dom = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "chromium failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let m = &record["measurement"];
    let shown = |id: &str| -> String {
        let at = dom
            .find(&format!("id=\"{id}\""))
            .unwrap_or_else(|| panic!("no #{id} in the page:\n{dom}"));
        let rest = &dom[at..];
        let start = rest.find('>').unwrap() + 1;
        let end = rest[start..].find('<').unwrap() + start;
        rest[start..end].to_string()
    };
    assert_eq!(
        shown("fig-length"),
        format!("{:.1}", m["length_mm"].as_f64().unwrap()),
        "{dom}"
    );
    assert_eq!(
        shown("fig-width"),
        format!("{:.1}", m["width_mm"].as_f64().unwrap())
    );
    assert_eq!(
        shown("fig-omega"),
        format!("{:.3}", m["omega_deg"].as_f64().unwrap())
    );
    let a: Vec<String> = (0..3)
        .map(|i| format!("{:.1}", m["a_mm"][i].as_f64().unwrap()))
        .collect();
    assert_eq!(shown("fig-a"), a.join(", "));
    assert!(shown("latest-status").starts_with("DONE"), "{dom}");
    let at = dom.find("id=\"top-view\"").unwrap();
    let img = &dom[dom[..at].rfind("<img").unwrap()..];
    let img = &img[..img.find('>').unwrap()];
    assert!(
        img.contains(&format!("/measurements/{}/files/bed-top.svg", record["id"]))
            && img.contains("data-loaded=\"true\""),
        "the top view is not shown: {img}"
    );

    // What a person sees: a screenshot that is not blank (the page drew text, figures and
    // the picture, not one flat colour).
    let shot = profile.path().join("operator.png");
    let out = browse(&format!("--screenshot={}", shot.display()));
    assert!(
        out.status.success() && shot.is_file(),
        "chromium took no screenshot: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (width, height, pixels) = rgb_pixels(&shot);
    assert!(width >= 640 && height >= 480, "{width}x{height}");
    let mut counts = std::collections::HashMap::new();
    for p in &pixels {
        *counts.entry(*p).or_insert(0usize) += 1;
    }
    let background = counts.values().copied().max().unwrap();
    let drawn = 1.0 - background as f64 / pixels.len() as f64;
    assert!(
        drawn > 0.02 && counts.len() > 16,
        "the screenshot looks blank: {:.2}% of the pixels differ from the background, {} colours",
        100.0 * drawn,
        counts.len()
    );
    // The left and right halves both hold something (the figures and the picture).
    let column_drawn = |range: std::ops::Range<usize>| {
        pixels
            .chunks(width as usize)
            .flat_map(|row| &row[range.clone()])
            .filter(|p| counts[*p] != background)
            .count()
    };
    let half = width as usize / 2;
    assert!(column_drawn(0..half) > 1000 && column_drawn(half..width as usize) > 1000);
}

/// A PNG's size and its pixels as RGB.
fn rgb_pixels(path: &std::path::Path) -> (u32, u32, Vec<[u8; 3]>) {
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.bit_depth, png::BitDepth::Eight, "{info:?}");
    let step = match info.color_type {
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        other => panic!("unexpected PNG colour type {other:?}"),
    };
    let pixels = buf[..info.buffer_size()]
        .chunks(step)
        .map(|p| [p[0], p[1], p[2]])
        .collect();
    (info.width, info.height, pixels)
}

/// A station served against an emulator with `faults` (the station file's `sweep` block and
/// `extra` keys as given).
fn serve_emulated(
    dir: &std::path::Path,
    faults: Faults,
    sweep: &str,
    extra: &str,
) -> (Emulator, Served) {
    let recording = Arc::new(Recording::from_bytes(&bay().capture, "bay-light-truck").unwrap());
    let options = EmulatorOptions {
        speed: 20.0,
        faults,
        ..Default::default()
    };
    let emulator = Emulator::start(recording, "127.0.0.1:0", options).unwrap();
    let file = station_file(dir, sweep, extra);
    let text = std::fs::read_to_string(&file)
        .unwrap()
        .replace("127.0.0.1:2111", &emulator.addr().to_string());
    std::fs::write(&file, text).unwrap();
    let served = serve(StationConfig::load(&file).unwrap());
    (emulator, served)
}

#[test]
fn a_scanner_unplugged_while_idle_shows_in_health_before_the_next_request() {
    let dir = tempfile::tempdir().unwrap();
    let (emulator, served) = serve_emulated(dir.path(), Faults::default(), UNTIL_ALPHA, "");
    wait_health(&served.station, "connected", |h| {
        h["scanner"]["state"] == "connected"
    });
    let pings = |e: &Emulator| {
        e.stats()
            .requests
            .get("sRN SCdevicestate")
            .copied()
            .unwrap_or(0)
    };
    // The idle check is a harmless read, every check_interval_s (0.2 s here).
    let before = pings(&emulator);
    let t0 = Instant::now();
    while pings(&emulator) < before + 2 {
        assert!(t0.elapsed() < Duration::from_secs(20), "no idle check");
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(
        served.station.health()["scanner"]["state"],
        "connected",
        "a healthy scanner stays connected"
    );
    // Unplugged: every connection closes, nothing listens any more.
    emulator.shutdown();
    let h = wait_health(&served.station, "retrying", |h| {
        h["scanner"]["state"] == "retrying"
    });
    assert_eq!(h["status"], "degraded", "{h:#}");
    // The failed check, or (on a slow machine, read later) the reconnection attempt after it.
    let last_error = h["scanner"]["last_error"].as_str().unwrap();
    assert!(
        last_error.contains("connection to the scanner lost")
            || last_error.contains("scanner unreachable"),
        "{h:#}"
    );
    assert!(
        served.station.latest(None).is_none(),
        "noticed without a request"
    );
}

#[test]
fn a_corrupt_telegram_mid_sweep_fails_that_measurement_naming_its_place_and_the_next_succeeds() {
    let corrupt = Faults {
        corrupt_telegram: Some(10),
        ..Default::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let (emulator, served) = serve_emulated(dir.path(), corrupt, UNTIL_ALPHA, "");
    let id = served.station.trigger("light").unwrap();
    let r = wait_final(&served.station, id, false);
    // The truck pipelines decode with `on_error: fail`: the measurement fails, naming the
    // telegram and its byte offset in the archived capture, and publishes nothing.
    assert_eq!(r.status, bedscan_station::Status::Failed, "{r:#?}");
    assert_eq!(r.failure, Some(bedscan_station::FailureKind::Pipeline));
    assert!(r.measurement.is_none());
    assert_eq!(r.sweep.bad_frames, 1, "{:?}", r.sweep);
    assert_eq!(r.sweep.scans_missing, 0, "counted once, as unreadable");
    let capture = std::fs::read(dir.path().join(format!("archive/{id:06}/capture.cola"))).unwrap();
    assert_eq!(capture.len() as u64, r.sweep.bytes);
    let offline = match bedscan_sick::decode_stream(&capture) {
        Err(bedscan_sick::CaptureError::Telegram(d)) => d,
        other => panic!("the archived capture decodes without error: {other:?}"),
    };
    let place = format!(
        "telegram {} at byte offset {}",
        offline.telegram_index, offline.byte_offset
    );
    let e = r.error.as_deref().unwrap();
    assert!(
        e.contains(&place) && e.contains("capture.cola"),
        "{e}\noffline: {offline}"
    );
    // The station saw the same place while recording.
    let seen = r.sweep.first_bad_frame.as_deref().unwrap();
    assert!(seen.starts_with(&place), "{seen} vs {place}");
    // The fault gone, the next sweep on the same connection succeeds.
    emulator.set_faults(Faults::default());
    let next = served.station.trigger("light").unwrap();
    let ok = wait_final(&served.station, next, false);
    assert_eq!(ok.status, bedscan_station::Status::Done, "{ok:#?}");
    assert_eq!(ok.sweep.bad_frames, 0);
    assert!(ok.sweep.first_bad_frame.is_none());
    assert_close_to_truth(ok.measurement.as_ref().unwrap(), &bay().truth);
}

#[test]
fn a_hung_scanner_fails_the_sweep_as_stalled_and_the_connection_is_reopened() {
    let dir = tempfile::tempdir().unwrap();
    let hung = Faults {
        stall_after: Some(30),
        ..Default::default()
    };
    let (emulator, served) = serve_emulated(dir.path(), hung, UNTIL_ALPHA, "");
    wait_health(&served.station, "connected", |h| {
        h["scanner"]["state"] == "connected"
    });
    let connections = emulator.stats().connections;
    let id = served.station.trigger("light").unwrap();
    // This sweep's subscription has started with the fault; the next ones are clean.
    let t0 = Instant::now();
    while emulator.stats().scan_telegrams_sent < 30 {
        assert!(t0.elapsed() < Duration::from_secs(60), "no sweep started");
        std::thread::sleep(Duration::from_millis(10));
    }
    emulator.set_faults(Faults::default());
    let r = wait_final(&served.station, id, false);
    assert_eq!(r.status, bedscan_station::Status::Failed, "{r:#?}");
    assert_eq!(r.failure, Some(bedscan_station::FailureKind::Stalled));
    let e = r.error.as_deref().unwrap();
    assert!(e.contains("stalled") && e.contains("re-opened"), "{e}");
    assert_eq!(r.sweep.scans, 30, "{:?}", r.sweep);
    // Re-opened at once, without waiting for a request; the service is up and measures.
    wait_health(&served.station, "connected again", |h| {
        h["scanner"]["state"] == "connected"
    });
    assert!(emulator.stats().connections > connections);
    let next = served.station.trigger("light").unwrap();
    let ok = wait_final(&served.station, next, false);
    assert_eq!(ok.status, bedscan_station::Status::Done, "{ok:#?}");
}

/// A station on the light-truck station file, its scanner being `emulator`.
fn serve_against(emulator: &Emulator, dir: &std::path::Path) -> Served {
    let file = station_file(dir, UNTIL_ALPHA, "");
    let text = std::fs::read_to_string(&file)
        .unwrap()
        .replace("127.0.0.1:2111", &emulator.addr().to_string());
    std::fs::write(&file, text).unwrap();
    serve(StationConfig::load(&file).unwrap())
}
