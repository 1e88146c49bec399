//! Child processes of the launcher and of `metastep attach`: spawned from this same binary,
//! logged to the run folder, restarted when they die (a bounded number of times), and always
//! reaped — on success, on error, and when the launcher unwinds.

use anyhow::{bail, Context};
use metastep_common::run::{read_json, RunDir, SamplerStats, Who};
use std::ffi::OsStr;
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// One child process.
pub struct Proc {
    child: Child,
    status: Option<ExitStatus>,
}

impl Proc {
    /// Spawns `metastep <args>` with standard error into `log`.
    pub fn spawn(name: &str, args: &[&std::ffi::OsStr], log: &Path) -> anyhow::Result<Proc> {
        let exe = std::env::current_exe().context("locating the metastep binary")?;
        // Appended to: a restarted process continues the log of the one before it.
        let log_file = metastep_common::run::private_file(
            log,
            std::fs::OpenOptions::new().create(true).append(true),
        )?;
        let mut command = Command::new(exe);
        // SAFETY: prctl is async-signal-safe; it runs in the child between fork and exec.
        // The child gets SIGTERM when the launcher dies, even of a SIGKILL: no orphans.
        unsafe {
            command.pre_exec(|| {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let child = command
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log_file)
            .spawn()
            .with_context(|| format!("starting {name}"))?;
        Ok(Proc {
            child,
            status: None,
        })
    }

    /// The process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Its exit status, if it has exited (reaping it).
    pub fn poll(&mut self) -> Option<ExitStatus> {
        if self.status.is_none() {
            self.status = self.child.try_wait().ok().flatten();
        }
        self.status
    }

    /// Asks it to stop (SIGTERM): it flushes what it holds and exits.
    pub fn terminate(&mut self) {
        if self.poll().is_none() {
            // SAFETY: kill(2) on a child we have not reaped, so the pid is still ours.
            unsafe {
                libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM);
            }
        }
    }

    /// Waits up to `timeout` for it to exit; then kills it. Returns the status.
    pub fn wait_or_kill(&mut self, timeout: Duration) -> ExitStatus {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if let Some(s) = self.poll() {
                return s;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let status = self.child.wait().expect("waiting for a killed child");
        self.status = Some(status);
        status
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if self.poll().is_none() {
            self.terminate();
            self.wait_or_kill(Duration::from_secs(3));
        }
    }
}

pub(crate) fn os(s: &str) -> &OsStr {
    OsStr::new(s)
}

/// Starts sampler `id` of `run` as a child.
fn spawn_sampler(
    run: &RunDir,
    id: u32,
    meta_episodes: Option<u64>,
    resume: bool,
) -> anyhow::Result<Proc> {
    let id_s = id.to_string();
    let n_s = meta_episodes.map(|n| n.to_string());
    let mut args = vec![
        os("sampler"),
        os("--run"),
        run.root().as_os_str(),
        os("--id"),
        os(&id_s),
    ];
    if let Some(n) = &n_s {
        args.extend([os("--meta-episodes"), os(n)]);
    }
    if resume {
        args.push(os("--resume"));
    }
    let p = Proc::spawn(
        &format!("sampler-{id}"),
        &args,
        &run.log_path(&format!("sampler-{id}")),
    )?;
    run.record_sampler_pid(id, p.pid())?;
    Ok(p)
}

/// A sampler this process (the launcher or `metastep attach`) started, restarted with its id
/// (continuing its sequence) when it dies of a signal, up to the configured number of times.
pub struct OwnSampler {
    /// The sampler id.
    pub id: u32,
    /// The process.
    pub proc: Proc,
    restarts: u32,
    meta_episodes: Option<u64>,
}

impl OwnSampler {
    /// Starts sampler `id`, for `meta_episodes` (default: the run's per-sampler share).
    pub fn start(run: &RunDir, id: u32, meta_episodes: Option<u64>) -> anyhow::Result<Self> {
        Ok(OwnSampler {
            id,
            proc: spawn_sampler(run, id, meta_episodes, false)?,
            restarts: 0,
            meta_episodes,
        })
    }

    /// Starts sampler `id` again, continuing its sequence where the learner says, with the
    /// budget it recorded (an attached or a remote sampler's own `--meta-episodes`; the
    /// run's share for one that recorded none).
    pub fn resume(run: &RunDir, id: u32) -> anyhow::Result<Self> {
        let budget = read_json::<SamplerStats>(&run.stats_path(Who::Sampler(id)))
            .ok()
            .map(|s| s.meta_episodes_budget)
            .filter(|&b| b > 0);
        Self::resume_for(run, id, budget)
    }

    /// [`OwnSampler::resume`] of a sampler that runs `meta_episodes` in all.
    pub fn resume_for(run: &RunDir, id: u32, meta_episodes: Option<u64>) -> anyhow::Result<Self> {
        Ok(OwnSampler {
            id,
            proc: spawn_sampler(run, id, meta_episodes, true)?,
            restarts: 0,
            meta_episodes,
        })
    }

    /// Restarts it if a signal killed it, at most `max` times.
    pub fn restart_if_crashed(&mut self, run: &RunDir, max: u32) -> anyhow::Result<()> {
        use std::os::unix::process::ExitStatusExt;
        let Some(status) = self.proc.poll() else {
            return Ok(());
        };
        // A sampler that exited on its own (done, or given up with a message) stays ended.
        if status.signal().is_none() || self.restarts >= max {
            return Ok(());
        }
        // One that the launcher's own stop signal reached (a terminal's Ctrl-C goes to the
        // whole process group) is part of the stop.
        stopping()?;
        tracing::warn!(sampler = self.id, status = %describe(status), "restarting sampler");
        self.restarts += 1;
        self.proc = spawn_sampler(run, self.id, self.meta_episodes, true)?;
        Ok(())
    }
}

/// Fails naming each of `samplers` that has exited unsuccessfully (all have exited).
pub fn check_samplers_ended_well(samplers: &mut [OwnSampler]) -> anyhow::Result<()> {
    let failed: Vec<String> = samplers
        .iter_mut()
        .filter_map(|p| {
            p.proc
                .poll()
                .filter(|s| !s.success())
                .map(|s| format!("sampler {} {}", p.id, describe(s)))
        })
        .collect();
    if !failed.is_empty() {
        bail!("{}", failed.join("; "));
    }
    Ok(())
}

/// Times the learner or the evaluator is started again after it died, before the run fails.
pub const MAX_RESTARTS: u32 = 3;

/// The learner or the evaluator, started again when it dies (a bounded number of times):
/// the learner resumes from the tuple log, the evaluator continues its scores.
pub struct Supervised {
    /// The process.
    pub proc: Proc,
    /// `learner` or `evaluator`.
    pub role: &'static str,
    /// Times it was started again.
    pub restarts: u32,
}

impl Supervised {
    fn spawn(run: &RunDir, role: &'static str) -> anyhow::Result<Proc> {
        let p = Proc::spawn(
            role,
            &[os(role), os("--run"), run.root().as_os_str()],
            &run.log_path(role),
        )?;
        run.record_pid(role, p.pid())?;
        Ok(p)
    }

    /// Starts the `role` process of `run`.
    pub fn start(run: &RunDir, role: &'static str) -> anyhow::Result<Self> {
        Ok(Supervised {
            proc: Self::spawn(run, role)?,
            role,
            restarts: 0,
        })
    }

    /// Starts it again if it has ended; fails the run after [`MAX_RESTARTS`].
    pub fn keep_alive(&mut self, run: &RunDir) -> anyhow::Result<()> {
        let Some(status) = self.proc.poll() else {
            return Ok(());
        };
        // Ended by the launcher's own stop signal (a terminal's Ctrl-C reaches the whole
        // process group): part of the stop, never a crash to restart.
        stopping()?;
        if self.restarts >= MAX_RESTARTS {
            bail!(
                "the {} ended ({}) and was restarted {} times already; see {}",
                self.role,
                describe(status),
                self.restarts,
                run.log_path(self.role).display()
            );
        }
        tracing::warn!(role = self.role, status = %describe(status), "restarting");
        self.restarts += 1;
        self.proc = Self::spawn(run, self.role)?;
        Ok(())
    }
}

/// Fails with [`Error::Stopped`] once SIGINT or SIGTERM has reached this process: a child
/// that has ended since is part of the stop.
pub(crate) fn stopping() -> anyhow::Result<()> {
    if metastep_common::ipc::termination_requested() {
        return Err(metastep_common::Error::Stopped.into());
    }
    Ok(())
}

/// Describes an exit status for reports.
pub fn describe(status: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(0), _) => "exited normally".into(),
        (Some(c), _) => format!("exited with code {c}"),
        (None, Some(s)) => format!("killed by signal {s}"),
        _ => "ended".into(),
    }
}

/// Waits up to `timeout` until none of the processes `run` has recorded (its learner,
/// evaluator and samplers) is alive, saying so once if it has to wait; fails naming those
/// still alive at the deadline. A recorded pid counts only while its command line is still
/// `metastep <role> …`, so a reused pid does not hold the run up.
pub fn wait_for_run_processes(run: &RunDir, timeout: Duration) -> anyhow::Result<()> {
    let deadline = Instant::now() + timeout;
    let mut said = false;
    loop {
        let live: Vec<String> = run
            .recorded_pids()?
            .into_iter()
            .filter(|(role, pid)| alive(*pid) && runs_as(*pid, role))
            .map(|(role, pid)| format!("{role} {pid}"))
            .collect();
        if live.is_empty() {
            return Ok(());
        }
        if Instant::now() >= deadline {
            anyhow::bail!(
                "processes of the interrupted run are still running ({}); stop them, or wait \
                 for them to end, and resume again",
                live.join(", ")
            );
        }
        if !said {
            eprintln!(
                "metastep: waiting for the processes of the interrupted run to end ({})",
                live.join(", ")
            );
            said = true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Whether process `pid` runs `metastep <role> …`.
fn runs_as(pid: u32, role: &str) -> bool {
    std::fs::read(format!("/proc/{pid}/cmdline"))
        .is_ok_and(|cmd| cmd.split(|&b| b == 0).nth(1) == Some(role.as_bytes()))
}

/// Whether process `pid` is alive (not a zombie), for samplers another launcher started.
pub fn alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        // The state follows the parenthesized command name: "pid (comm) S …".
        Ok(stat) => stat
            .rsplit_once(')')
            .is_some_and(|(_, rest)| !rest.trim_start().starts_with(['Z', 'X'])),
        Err(_) => false,
    }
}
