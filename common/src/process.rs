//! What every metastep process binary shares at its edge: its command line's run settings,
//! logging and the exit code.

use crate::run::RunDir;
use crate::Error;
use std::path::PathBuf;
use std::process::ExitCode;

/// The run a process serves: the command-line arguments every process of a job takes, one
/// struct flattened into each process's own arguments (`#[command(flatten)]`), so that the
/// sampler, the learner and the evaluator name and read the run one way.
#[derive(Debug, Clone, PartialEq, Eq, clap::Args)]
pub struct RunArgs {
    /// The run folder (made by `metastep run`).
    #[arg(long = "run")]
    pub dir: PathBuf,
}

impl RunArgs {
    /// The run folder, opened: an error naming it if it is no run folder.
    pub fn open(&self) -> crate::Result<RunDir> {
        RunDir::open(&self.dir)
    }
}

/// What every metastep process does first: handle SIGINT and SIGTERM (so that a signal
/// from here on stops it in order), make its files private, and log.
pub fn start() {
    crate::ipc::handle_termination_signals();
    file_size_limit_is_an_error();
    private_files();
    init_logging();
}

/// The file name of this executable: `metastep`, or the name of a user's own binary made
/// with `metastep::main_with`, so that the commands a process suggests are ones that run.
pub fn program_name() -> &'static str {
    static NAME: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    NAME.get_or_init(|| {
        std::env::current_exe()
            .ok()
            .and_then(|p| p.file_stem().map(|s| s.to_string_lossy().into_owned()))
            .unwrap_or_else(|| "metastep".into())
    })
}

/// A write past the file-size limit (`RLIMIT_FSIZE`) fails with `EFBIG`, an error naming the
/// file, instead of the default `SIGXFSZ`, which would kill the process before it could
/// say which file or flush what it holds.
pub fn file_size_limit_is_an_error() {
    // SAFETY: setting a signal's disposition to "ignore" has no handler to run.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
    }
}

/// Makes every file and folder this process (and every child it starts) creates private to
/// its user, whatever umask it was started with: a run folder holds the same tuples and
/// models as the run's shared memory, which iceoryx2 already keeps `0600`.
pub fn private_files() {
    // SAFETY: umask(2) only sets the process's file-mode creation mask; it cannot fail.
    unsafe {
        libc::umask(0o077);
    }
}

/// Logs to standard error, filtered by `RUST_LOG` (default `info`), for the processes.
///
/// iceoryx2's own messages arrive through `tracing` too (its `tracing` logger; the target is
/// `iceoryx2_bb_loggers`): by default its warnings go where a process's log goes when that is
/// a file (the children's `logs/*.log`), and only its errors reach a terminal; `RUST_LOG`
/// sets any level, e.g. `RUST_LOG=info,iceoryx2_bb_loggers=debug`. Colours only on a
/// terminal, so that log files stay plain text.
pub fn init_logging() {
    use std::io::IsTerminal;
    let terminal = std::io::stderr().is_terminal();
    // zenoh (feature `remote`) logs every session it opens at info: warnings only.
    let default = if terminal {
        "info,iceoryx2_bb_loggers=error,zenoh=warn"
    } else {
        "info,iceoryx2_bb_loggers=warn,zenoh=warn"
    };
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| default.into());
    // iceoryx2 drops messages below its own level before they reach `tracing`: let through
    // what the filter may want, warnings at least.
    crate::ipc::set_transport_log_level(filter.max_level_hint());
    use tracing_subscriber::prelude::*;
    let fmt = tracing_subscriber::fmt::layer()
        .with_ansi(terminal)
        .with_writer(std::io::stderr)
        .with_filter(filter);
    let registry = tracing_subscriber::registry().with(fmt);
    // zenoh reports a refused credential only in its log (see `ipc::remote`).
    #[cfg(feature = "remote")]
    let registry = registry.with(crate::ipc::remote::auth_refusal_layer());
    let _ = registry.try_init();
}

/// The process exit code for an error: 2 for an invalid configuration (the message names the
/// field, or the config file and line of a TOML error), 130 for a stop by SIGINT or SIGTERM (as shells report Ctrl-C), 1 for everything
/// else.
pub fn exit_code(error: &anyhow::Error) -> u8 {
    use metastep_method::Error as MethodError;
    // The method's error reaches here bare (a config validated at the edge) or wrapped.
    let method =
        error
            .downcast_ref::<MethodError>()
            .or_else(|| match error.downcast_ref::<Error>() {
                Some(Error::Method(m)) => Some(m),
                _ => None,
            });
    match (method, error.downcast_ref::<Error>()) {
        (Some(MethodError::Config { .. }), _) => 2,
        (_, Some(Error::Stopped)) => 130,
        _ => 1,
    }
}

/// Ends the process `name`: success, or the error's chain on standard error and its exit code.
pub fn finish(name: &str, result: anyhow::Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{name}: {e:#}");
            ExitCode::from(exit_code(&e))
        }
    }
}

/// A test's hold at a named moment of a process (`METASTEP_HOLD_AT=moment`): the process
/// marks it with the file `hold.{moment}` in the run folder and waits there until it is
/// asked to stop (at most two minutes), so that a test can signal it at exactly that moment
/// (the final score, the summary) instead of guessing with sleeps. Unset, nothing happens.
pub fn hold_at(run_root: &std::path::Path, moment: &str) {
    if std::env::var("METASTEP_HOLD_AT").ok().as_deref() != Some(moment) {
        return;
    }
    let mark = run_root.join(format!("hold.{moment}"));
    let _ = std::fs::write(&mark, std::process::id().to_string());
    tracing::info!(moment, "holding until asked to stop (METASTEP_HOLD_AT)");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    while !crate::ipc::termination_requested() && std::time::Instant::now() < deadline {
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    let _ = std::fs::remove_file(&mark);
}
