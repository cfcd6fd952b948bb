//! The `bedscan` command line (thin: parsing arguments, calling the crates, exit codes).
//!
//! Every subcommand is one file `src/cmd/<name>.rs` with `ABOUT`, an `Args` struct (clap) and
//! `run(Args) -> Result<(), Failure>`; add one line to `commands!` below to register it.
//!
//! Exit codes:
//! - 0: success
//! - 1: the run failed (a stage failed, an output could not be written)
//! - 2: bad command line, or an invalid pipeline file (`validate` errors)
//! - on SIGINT, SIGTERM or SIGHUP the temporary files of outputs not yet committed are
//!   removed and the program dies of the signal (status 128 + N in a shell); `record`,
//!   `emulate` and `station` stop cleanly instead, and die so on a second signal;
//! - a closed stdout (`bedscan stages | head -1`) ends the program quietly with 0, like `ls`.
//!
//! Commands print with `outln!` / `out!` (not `println!`), which end the program that way.

use std::io::Write;
use std::process::ExitCode;

use clap::Parser;

/// `println!` for commands: a closed stdout ends the program quietly ([`stdout_failed`]).
macro_rules! outln {
    ($($arg:tt)*) => { $crate::write_stdout(format_args!("{}\n", format_args!($($arg)*))) };
}

/// `print!` for commands (see [`outln!`]).
macro_rules! out {
    ($($arg:tt)*) => { $crate::write_stdout(format_args!($($arg)*)) };
}

mod pipeline_args;

/// Writes to stdout; on failure ends the program ([`stdout_failed`]).
pub fn write_stdout(args: std::fmt::Arguments) {
    let mut stdout = std::io::stdout().lock();
    if let Err(e) = stdout.write_fmt(args) {
        stdout_failed(&e);
    }
}

/// Stdout cannot be written: nobody reads it any more (a closed pipe: exit 0 quietly, as `ls
/// | head` does) or it failed (exit 1 with the reason). Outputs not yet committed are
/// removed first: the run did not finish.
fn stdout_failed(e: &std::io::Error) -> ! {
    bedscan_pipeline::atomic::remove_own_temp_files();
    if e.kind() == std::io::ErrorKind::BrokenPipe {
        std::process::exit(0);
    }
    eprintln!("error: cannot write to stdout: {e}");
    std::process::exit(1);
}

/// A `println!` anywhere (a library, a command not yet using `outln!`) panics on a closed
/// stdout; that panic ends the program like [`stdout_failed`] instead of exit 101.
fn quiet_on_closed_stdout() {
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let message = info
            .payload()
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| info.payload().downcast_ref::<&str>().copied())
            .unwrap_or("");
        if message.starts_with("failed printing to stdout") && message.contains("Broken pipe") {
            bedscan_pipeline::atomic::remove_own_temp_files();
            std::process::exit(0);
        }
        default_hook(info)
    }));
}

/// On SIGINT, SIGTERM or SIGHUP: remove the temporary files of the outputs not yet committed,
/// then die of the signal as if it were not handled.
fn clean_up_on_signals() {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    let Ok(mut signals) = signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGHUP]) else {
        return; // no handler: the signal ends the program; a later run removes its files
    };
    std::thread::spawn(move || {
        if let Some(signal) = signals.forever().next() {
            bedscan_pipeline::atomic::remove_own_temp_files();
            let _ = signal_hook::low_level::emulate_default_handler(signal);
            std::process::exit(128 + signal);
        }
    });
}

/// For commands that stop cleanly on a signal (`record`, `emulate`, `station`): the first
/// SIGINT, SIGTERM or SIGHUP sets the returned flag (the command finishes what it has and
/// exits); a second one does what [`clean_up_on_signals`] does, for a stop that hangs.
pub fn stop_on_signals() -> Result<std::sync::Arc<std::sync::atomic::AtomicBool>, Failure> {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    use std::sync::atomic::{AtomicBool, Ordering};
    let stop = std::sync::Arc::new(AtomicBool::new(false));
    let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGHUP])
        .map_err(|e| Failure::run(format!("cannot install the Ctrl-C handler: {e}")))?;
    let flag = stop.clone();
    std::thread::spawn(move || {
        for signal in signals.forever() {
            if !flag.swap(true, Ordering::SeqCst) {
                continue;
            }
            bedscan_pipeline::atomic::remove_own_temp_files();
            let _ = signal_hook::low_level::emulate_default_handler(signal);
            std::process::exit(128 + signal);
        }
    });
    Ok(stop)
}

/// A failed command: the message for stderr and the exit code.
#[derive(Debug)]
pub struct Failure {
    pub code: u8,
    pub message: String,
}

impl Failure {
    /// The run failed (exit code 1).
    pub fn run(message: impl std::fmt::Display) -> Self {
        Failure {
            code: 1,
            message: message.to_string(),
        }
    }
    /// The input is invalid: command line or pipeline file (exit code 2).
    pub fn invalid(message: impl std::fmt::Display) -> Self {
        Failure {
            code: 2,
            message: message.to_string(),
        }
    }
}

impl From<bedscan_pipeline::config::ConfigErrors> for Failure {
    fn from(e: bedscan_pipeline::config::ConfigErrors) -> Self {
        Failure::invalid(e)
    }
}

macro_rules! commands {
    ($($module:ident => $variant:ident),* $(,)?) => {
        mod cmd {
            $(pub mod $module;)*
        }

        #[derive(clap::Subcommand)]
        enum Command {
            $(
                #[command(about = cmd::$module::ABOUT)]
                $variant(cmd::$module::Args),
            )*
        }

        impl Command {
            fn run(self) -> Result<(), Failure> {
                match self {
                    $(Command::$variant(args) => cmd::$module::run(args),)*
                }
            }
        }
    };
}

// One line per subcommand.
commands! {
    run => Run,
    validate => Validate,
    graph => Graph,
    stages => Stages,
    simulate => Simulate,
    demo => Demo,
    evaluate => Evaluate,
    record => Record,
    emulate => Emulate,
    station => Station,
}

/// bedscan: measure a truck's cargo bed from one sweep of a rotating SICK LMS1xx.
#[derive(Parser)]
#[command(name = "bedscan", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// The hidden first argument that makes `bedscan` an isolated plugin's worker process
/// (`isolation: process` of the `plugin` stage starts `bedscan __plugin-worker`).
#[cfg(unix)]
const PLUGIN_WORKER_ARG: &str = "__plugin-worker";

fn main() -> ExitCode {
    // Relative BEDSCAN_PLUGIN_PATH entries are from here (docs/writing-a-plugin.md).
    let _ = bedscan_pipeline::plugin_host::start_dir();
    #[cfg(unix)]
    {
        use bedscan_pipeline::plugin_host::{isolated, worker};
        if std::env::args_os()
            .nth(1)
            .is_some_and(|a| a == PLUGIN_WORKER_ARG)
        {
            return worker::main();
        }
        if let Ok(program) = std::env::current_exe() {
            isolated::set_worker_command(isolated::WorkerCommand {
                program,
                args: vec![PLUGIN_WORKER_ARG.into()],
            });
        }
    }
    quiet_on_closed_stdout();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("BEDSCAN_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .init();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    // `record`, `emulate` and `station` stop cleanly on a signal themselves
    // ([`stop_on_signals`]): a recording keeps what it has, the station its archive.
    if !matches!(
        cli.command,
        Command::Record(_) | Command::Emulate(_) | Command::Station(_)
    ) {
        clean_up_on_signals();
    }
    match cli.command.run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(f) => {
            eprintln!("{}", f.message);
            ExitCode::from(f.code)
        }
    }
}
