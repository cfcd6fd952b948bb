//! `bedscan record --scanner HOST[:PORT] --out FILE [--dialect auto|cola-a|cola-b]
//! [--telegrams N | --seconds S | --until-alpha-deg A]`: records a scanner's byte stream.
//!
//! The file holds every byte the scanner sent, exactly as sent, from its first answer of the
//! start-up to the last telegram before the connection closed: the start-up answers keep the
//! device's identity in the file (the decoder counts and skips them, the emulator replays
//! them), so `bedscan run` on the file is the same as processing live. It is written to a
//! hidden temporary file beside FILE and renamed into place at the end; Ctrl-C (or SIGTERM,
//! SIGHUP) ends the recording cleanly (unsubscribe, stop, close) and keeps what was recorded;
//! a second one ends it at once and writes nothing (the temporary file removed).

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use bedscan_scanner::{
    Client, ClientOptions, DialectChoice, Login, ReceivedFrame, ScanDataConfig, ScannerError,
};
use bedscan_pipeline::atomic::StagedFile;
use bedscan_sick::Telegram;

use crate::Failure;

pub const ABOUT: &str =
    "Record a scanner's byte stream over TCP (SOPAS start-up, LMDscandata) into a capture file";

#[derive(clap::Args)]
pub struct Args {
    /// The scanner: HOST[:PORT]; without a port 2111 (CoLa-A) or 2112 (CoLa-B).
    #[arg(long, value_name = "HOST[:PORT]")]
    pub scanner: String,
    /// The capture file to write (raw byte stream; `.cola` by convention).
    #[arg(long)]
    pub out: PathBuf,
    /// auto (ask in both dialects, speak the device's), cola-a or cola-b.
    #[arg(long, default_value = "auto")]
    pub dialect: DialectChoice,
    /// Stop after this many scan telegrams.
    #[arg(long, conflicts_with_all = ["seconds", "until_alpha_deg"])]
    pub telegrams: Option<u64>,
    /// Stop this many seconds after the first scan telegram.
    #[arg(long, conflicts_with = "until_alpha_deg")]
    pub seconds: Option<f64>,
    /// Stop when the platform has turned this far since the first scan (encoder block; needs
    /// --ticks-per-rev).
    #[arg(long, requires = "ticks_per_rev")]
    pub until_alpha_deg: Option<f64>,
    /// Encoder ticks per platform revolution: shows the platform angle in the progress line.
    #[arg(long)]
    pub ticks_per_rev: Option<f64>,
    /// Do not ask for the encoder block in LMDscandatacfg (no encoder wired).
    #[arg(long)]
    pub no_encoder: bool,
    /// Do not ask for the remission (RSSI) channel.
    #[arg(long)]
    pub no_remission: bool,
    /// Leave the device's LMDscandatacfg as it is.
    #[arg(long, conflicts_with_all = ["no_encoder", "no_remission"])]
    pub keep_config: bool,
    /// Also write the configuration to the device's permanent memory (mEEwriteall).
    #[arg(long, conflicts_with = "keep_config")]
    pub persist_config: bool,
    /// SetAccessMode user level (3 = authorised client).
    #[arg(long, default_value_t = 3)]
    pub access_level: u8,
    /// SetAccessMode password hash, 8 hex digits (F4724744 = SICK's default for level 3).
    #[arg(long, default_value = "F4724744", value_parser = parse_hash)]
    pub password_hash: u32,
    /// Leave the laser and motor running at the end (no LMCstopmeas).
    #[arg(long)]
    pub keep_measuring: bool,
    /// Seconds without a telegram before the stream counts as stalled.
    #[arg(long, default_value_t = 2.0)]
    pub stall_timeout_s: f64,
    /// Seconds to wait for each answer during the start-up.
    #[arg(long, default_value_t = 5.0)]
    pub answer_timeout_s: f64,
    /// On a failure (connection lost, stall) keep what was recorded instead of nothing.
    #[arg(long)]
    pub keep_partial: bool,
}

fn parse_hash(s: &str) -> Result<u32, String> {
    if s.len() != 8 {
        return Err(format!("`{s}`: a password hash has 8 hex digits"));
    }
    u32::from_str_radix(s, 16).map_err(|_| format!("`{s}` is not 8 hex digits"))
}

fn seconds(name: &str, s: f64) -> Result<Duration, Failure> {
    if s.is_finite() && s > 0.0 {
        Ok(Duration::from_secs_f64(s))
    } else {
        Err(Failure::invalid(format!("--{name} must be a positive number of seconds, not {s}")))
    }
}

/// The platform angle from the encoder block of a scan telegram, relative to the first.
struct Angle {
    ticks_per_rev: Option<f64>,
    first: Option<u32>,
    degrees: Option<f64>,
}

impl Angle {
    fn update(&mut self, frame: &ReceivedFrame) {
        let Some(tpr) = self.ticks_per_rev else { return };
        if let Ok((_, Telegram::Scan(s))) = bedscan_sick::decode_frame(&frame.bytes) {
            if let Some(e) = s.encoders.first() {
                let first = *self.first.get_or_insert(e.position);
                // Ticks as a wrapping u32 counter, signed difference.
                let d = e.position.wrapping_sub(first) as i32 as f64;
                self.degrees = Some(d / tpr * 360.0);
            }
        }
    }
}

pub fn run(args: Args) -> Result<(), Failure> {
    let stall = seconds("stall-timeout-s", args.stall_timeout_s)?;
    let answer = seconds("answer-timeout-s", args.answer_timeout_s)?;
    let limit_time = args.seconds.map(|s| seconds("seconds", s)).transpose()?;
    if let Some(t) = args.ticks_per_rev {
        if !(t.is_finite() && t != 0.0) {
            return Err(Failure::invalid("--ticks-per-rev must be a non-zero number"));
        }
    }
    if args.telegrams == Some(0) {
        return Err(Failure::invalid("--telegrams must be at least 1"));
    }
    let out = &args.out;
    if out.is_dir() {
        return Err(Failure::invalid(format!("--out {}: is a directory; give a file name", out.display())));
    }
    let dir = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir)
        .map_err(|e| Failure::run(format!("{}: cannot create the directory: {e}", dir.display())))?;
    // Named like every temporary file of bedscan: a second Ctrl-C removes it, and a later
    // run removes it once this process is dead (SIGKILL, power cut).
    let temp = StagedFile::create(out).map_err(|e| Failure::run(format!("{e} (directory {})", dir.display())))?;
    let interrupted = crate::stop_on_signals()?;

    let mut options = ClientOptions::new(&args.scanner);
    options.dialect = args.dialect;
    options.stall_timeout = stall;
    options.answer_timeout = answer;
    options.login = Login {
        level: args.access_level,
        password_hash: args.password_hash,
    };
    options.scan_config = (!args.keep_config).then(|| ScanDataConfig {
        encoder: if args.no_encoder { [0, 0] } else { [1, 0] },
        remission: !args.no_remission as u8,
        ..ScanDataConfig::default()
    });
    options.persist_config = args.persist_config;
    options.stop_measurement = !args.keep_measuring;
    options.cancel = Some(interrupted.clone());

    let mut client = match Client::connect(&options) {
        Ok(c) => c,
        Err(ScannerError::Cancelled { during }) => {
            return Err(Failure::run(format!(
                "interrupted during the start-up (waiting for {during}); nothing written"
            )))
        }
        Err(e) => return Err(Failure::run(e)),
    };
    let device = client.device().clone();
    eprintln!("connected to {} ({:?})", device.label(), device.dialect);

    let mut writer = std::io::BufWriter::new(temp.file());
    let mut bytes = 0u64;
    let write_err = |e: std::io::Error| Failure::run(format!("{}: cannot write: {e}", out.display()));
    for f in client.startup_frames() {
        writer.write_all(&f.bytes).map_err(write_err)?;
        bytes += f.bytes.len() as u64;
    }

    let progress = if std::io::stderr().is_terminal() {
        indicatif::ProgressBar::new_spinner()
    } else {
        indicatif::ProgressBar::hidden()
    };
    let mut angle = Angle {
        ticks_per_rev: args.ticks_per_rev,
        first: None,
        degrees: None,
    };
    let (mut scans, mut frames) = (0u64, 0u64);
    let mut first_scan: Option<Instant> = None;
    let mut failure = None;
    let mut no_encoder = false;
    if let Err(e) = client.subscribe() {
        failure = Some(e);
    }
    while failure.is_none() {
        if interrupted.load(Ordering::SeqCst) {
            break;
        }
        let done = args.telegrams.is_some_and(|n| scans >= n)
            || limit_time.is_some_and(|t| first_scan.is_some_and(|s| s.elapsed() >= t))
            || args
                .until_alpha_deg
                .is_some_and(|a| angle.degrees.is_some_and(|d| d.abs() >= a.abs()));
        if done {
            break;
        }
        match client.next_frame() {
            Ok(f) => {
                writer.write_all(&f.bytes).map_err(write_err)?;
                bytes += f.bytes.len() as u64;
                frames += 1;
                if f.is_scan() {
                    scans += 1;
                    first_scan.get_or_insert(f.received_instant);
                    angle.update(&f);
                    if args.until_alpha_deg.is_some() && angle.degrees.is_none() && scans >= 10 {
                        no_encoder = true;
                        break;
                    }
                    if scans % 5 == 0 {
                        let alpha = angle
                            .degrees
                            .map(|d| format!(", platform {d:.1} deg"))
                            .unwrap_or_default();
                        progress.set_message(format!("{scans} scans, {frames} telegrams, {bytes} bytes{alpha}"));
                        progress.tick();
                    }
                }
            }
            Err(ScannerError::Cancelled { .. }) => break,
            Err(e) => failure = Some(e),
        }
    }
    progress.finish_and_clear();
    // A clean stop in every case where the connection still works.
    let stop_result = client.stop();
    match (&failure, stop_result) {
        (None, Ok(trailing)) => {
            for f in &trailing {
                writer.write_all(&f.bytes).map_err(write_err)?;
                bytes += f.bytes.len() as u64;
                scans += f.is_scan() as u64;
            }
        }
        (None, Err(e)) => eprintln!("warning: the scanner did not stop cleanly: {e}"),
        (Some(_), _) => {}
    }
    writer.flush().map_err(write_err)?;
    drop(writer);
    let summary = format!(
        "{scans} scan telegrams, {bytes} bytes from {} in {:.1} s",
        device.label(),
        first_scan.map_or(0.0, |s| s.elapsed().as_secs_f64())
    );
    if no_encoder {
        return Err(Failure::run(format!(
            "--until-alpha-deg needs the telegrams' encoder block, and {scans} telegrams came without one \
             (is the encoder wired and enabled?); use --seconds or --telegrams instead. Nothing written"
        )));
    }
    if let Some(e) = failure {
        if args.keep_partial && scans > 0 {
            commit(temp, out)?;
            return Err(Failure::run(format!(
                "{e}\nkept the partial recording ({summary}) in {}",
                out.display()
            )));
        }
        return Err(Failure::run(format!(
            "{e}\nnothing written ({summary} recorded; --keep-partial keeps them)"
        )));
    }
    if scans == 0 {
        return Err(Failure::run(format!(
            "no scan telegram arrived ({summary}); nothing written"
        )));
    }
    commit(temp, out)?;
    let how = if interrupted.load(Ordering::SeqCst) {
        " (interrupted)"
    } else {
        ""
    };
    let _ = writeln!(std::io::stdout(), "recorded {summary}{how} -> {}", out.display());
    Ok(())
}

fn commit(temp: StagedFile, out: &Path) -> Result<(), Failure> {
    temp.file()
        .sync_all()
        .map_err(|e| Failure::run(format!("{}: cannot write: {e}", out.display())))?;
    temp.commit().map_err(Failure::run)
}
