//! Helpers for the multi-process tests: a launcher in its own process group that is always
//! killed and reaped, waits on real events with generous bounds, and per-run cleanup checks.

#![allow(dead_code)] // each test file uses a part of this module

use metastep_common::ipc;
use metastep_common::run::{read_json, RunDir, SamplerStats, Summary, Who};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// Generous bound for anything a test waits on (2 busy cores, debug build).
pub const PATIENCE: Duration = Duration::from_secs(240);

/// The launcher binary of the package under test: `metastep`, or the example crate's
/// `lqr-metastep` (a user's own binary, which shares these helpers).
pub fn metastep() -> Command {
    Command::new(metastep_bin())
}

/// The path of [`metastep`]'s binary.
pub fn metastep_bin() -> &'static str {
    option_env!("CARGO_BIN_EXE_metastep")
        .or(option_env!("CARGO_BIN_EXE_lqr-metastep"))
        .expect("a test of a package with a metastep binary")
}

/// `metastep attach` of one sampler with `meta_episodes` meta-episodes to the job `run`.
pub fn attach_one_sampler(run: &RunDir, meta_episodes: u64) -> Command {
    let mut c = metastep();
    c.args([
        "attach",
        "--run",
        run.root().to_str().unwrap(),
        "--samplers",
        "1",
    ])
    .args(["--meta-episodes", &meta_episodes.to_string()]);
    c
}

/// Runs `metastep ARGS` to its end and asserts that it succeeded, showing its stderr if not.
pub fn metastep_ok(args: &[&str]) -> std::process::Output {
    let out = metastep().args(args).output().expect("run metastep");
    assert!(
        out.status.success(),
        "metastep {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Every file below `root` with its bytes, by path: what a command that must change nothing
/// is checked against.
pub fn snapshot(root: &Path) -> std::collections::BTreeMap<PathBuf, Vec<u8>> {
    let mut files = std::collections::BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).unwrap().flatten() {
            let path = e.path();
            if path.is_dir() {
                stack.push(path);
            } else {
                files.insert(path.clone(), std::fs::read(&path).unwrap());
            }
        }
    }
    files
}

/// The folder a launcher made under `base/runs` (a test's launcher makes one).
pub fn made_folder(base: &Path) -> PathBuf {
    std::fs::read_dir(base.join("runs"))
        .unwrap()
        .flatten()
        .next()
        .expect("the launcher made a folder")
        .path()
}

/// A folder of its own for one test: removed when the test that made it passes, kept (and
/// named on stderr) when it fails, so that its run folders can be read.
pub fn scratch(name: &str) -> Scratch {
    let dir = std::env::temp_dir().join(format!("metastep-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    Scratch(dir)
}

/// The folder [`scratch`] made; it derefs to its path. Declare it before the launches that
/// use it: locals drop in reverse order, so the processes are reaped before it is removed.
#[derive(Debug)]
pub struct Scratch(PathBuf);

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("test scratch folder kept: {}", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// A small Nav2D configuration for tests: `batch_size` trajectories per batch (which sets
/// how long a sampler works per tuple) and `extra` TOML sections appended.
pub fn write_config(dir: &Path, batch_size: usize, extra: &str) -> PathBuf {
    write_config_for("nav2d", dir, batch_size, extra)
}

/// [`write_config`] for the registered environment `env`.
pub fn write_config_for(env: &str, dir: &Path, batch_size: usize, extra: &str) -> PathBuf {
    let path = dir.join("test.toml");
    let text = format!(
        "env = \"{env}\"\n\
         [npg]\nbatch_size = {batch_size}\n\
         [data]\nmeta_horizon = 5\n\
         [fqi]\niterations = 2\n[fqi.trees]\nn_trees = 8\n\
         [eval]\ncontexts = 4\nmeta_horizon = 5\n\
         {extra}\n"
    );
    std::fs::write(&path, text).unwrap();
    path
}

/// Polls `f` until it is `Some`, up to [`PATIENCE`]; the condition is a real event (a file
/// the processes write, a process state), the poll interval only bounds the latency.
pub fn wait_until<T>(what: &str, mut f: impl FnMut() -> Option<T>) -> T {
    let deadline = Instant::now() + PATIENCE;
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(25));
    }
}

/// A running `metastep run`, in its own process group: dropping it kills the whole group
/// (launcher and children) and removes the run's shared-memory files, also when a test fails.
pub struct Launch {
    child: Child,
    pub base: PathBuf,
    status: Option<ExitStatus>,
    /// The scratch folder a helper made for this launch alone ([`Launch::owning`]): a field
    /// drops after [`Drop::drop`], so the group is reaped before the folder goes.
    scratch: Option<Scratch>,
}

impl Launch {
    pub fn start(base: &Path, args: &[&str]) -> Launch {
        Launch::start_env(base, args, &[])
    }

    /// [`Launch::start`] with more environment variables for the launcher and its children
    /// (e.g. `METASTEP_HOLD_AT`).
    pub fn start_env(base: &Path, args: &[&str], env: &[(&str, &str)]) -> Launch {
        let mut command = metastep();
        command.arg("run").args(args).envs(env.iter().copied());
        Launch::spawn(base, command)
    }

    /// `metastep run ARGS` inside a mount namespace of its own whose /dev/shm is a fresh
    /// tmpfs of `mib` MiB; `None` (with the reason) where no such namespace can be made
    /// (it needs root or unprivileged user namespaces).
    pub fn in_small_shm(base: &Path, mib: u32, args: &[&str]) -> Result<Launch, String> {
        let unshare = ["--mount", "--propagation", "private"];
        let probe = Command::new("unshare").args(unshare).arg("true").output();
        match probe {
            Ok(out) if out.status.success() => {}
            Ok(out) => return Err(String::from_utf8_lossy(&out.stderr).trim().to_string()),
            Err(e) => return Err(format!("unshare: {e}")),
        }
        let script =
            format!("mount -t tmpfs -o size={mib}m,mode=1777 tmpfs /dev/shm && exec \"$@\"");
        let mut command = Command::new("unshare");
        command
            .args(unshare)
            .args(["--", "sh", "-c", &script, "sh", metastep_bin(), "run"])
            .args(args);
        Ok(Launch::spawn(base, command))
    }

    fn spawn(base: &Path, mut command: Command) -> Launch {
        let child = command
            .arg("--out")
            .arg(base.join("runs"))
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(base.join("launcher.log")).unwrap())
            .process_group(0)
            .spawn()
            .expect("start metastep run");
        Launch {
            child,
            base: base.to_path_buf(),
            status: None,
            scratch: None,
        }
    }

    /// This launch, owning the scratch folder it runs in (for helpers that make both).
    pub fn owning(mut self, scratch: Scratch) -> Launch {
        self.scratch = Some(scratch);
        self
    }

    /// `metastep run --config CONFIG --meta-episodes N` plus `extra` arguments.
    pub fn with_config(base: &Path, config: &Path, meta_episodes: u64, extra: &[&str]) -> Launch {
        Launch::with_config_env(base, config, meta_episodes, extra, &[])
    }

    /// [`Launch::with_config`] with more environment variables ([`Launch::start_env`]).
    pub fn with_config_env(
        base: &Path,
        config: &Path,
        meta_episodes: u64,
        extra: &[&str],
        env: &[(&str, &str)],
    ) -> Launch {
        let n = meta_episodes.to_string();
        let mut args = vec!["--config", config.to_str().unwrap(), "--meta-episodes", &n];
        args.extend_from_slice(extra);
        Launch::start_env(base, &args, env)
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The run folder, once the launcher has made it.
    pub fn run_dir(&self) -> RunDir {
        let runs = self.base.join("runs");
        wait_until("the run folder", || {
            let entry = std::fs::read_dir(&runs).ok()?.flatten().next()?;
            RunDir::open(&entry.path()).ok()
        })
    }

    /// Waits for the launcher to exit (bounded).
    pub fn wait(&mut self) -> ExitStatus {
        if let Some(s) = self.status {
            return s;
        }
        let status = wait_until("the launcher to exit", || self.child.try_wait().unwrap());
        self.status = Some(status);
        status
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(self.base.join("launcher.log")).unwrap_or_default()
    }
}

impl Drop for Launch {
    fn drop(&mut self) {
        // SAFETY: killpg on the group we created for the launcher.
        unsafe {
            libc::killpg(self.child.id() as libc::pid_t, libc::SIGKILL);
        }
        let _ = self.child.wait();
        // After a failure the run may not have cleaned up after itself: remove what it left.
        if std::thread::panicking() {
            // Run folders, and the run folders inside an experiment folder.
            let entries = |dir: &Path| -> Vec<PathBuf> {
                std::fs::read_dir(dir)
                    .map(|d| d.flatten().map(|e| e.path()).collect())
                    .unwrap_or_default()
            };
            for entry in entries(&self.base.join("runs")) {
                for dir in std::iter::once(entry.clone()).chain(entries(&entry)) {
                    if let Ok(run) = RunDir::open(&dir) {
                        ipc::remove_run_files(run.run_id());
                    }
                }
            }
        }
    }
}

/// The summary of a finished run.
pub fn summary(run: &RunDir) -> Summary {
    read_json(&run.summary_path()).expect("summary.json")
}

/// A sampler's stats file.
pub fn sampler_stats(run: &RunDir, id: u32) -> Option<SamplerStats> {
    read_json(&run.stats_path(Who::Sampler(id))).ok()
}

/// Asserts that nothing of the run's prefix is left in /dev/shm or iceoryx2's directory.
pub fn assert_no_leftovers(run: &RunDir) {
    let left = ipc::leftover_files(run.run_id());
    assert!(left.is_empty(), "files of the run left behind: {left:?}");
}

/// The pid of the run's process `role` (`learner`, `evaluator`), found by its command line.
pub fn pid_of(role: &str, run: &RunDir) -> Option<u32> {
    let want = run.root().to_string_lossy().to_string();
    std::fs::read_dir("/proc").ok()?.flatten().find_map(|e| {
        let pid: u32 = e.file_name().to_str()?.parse().ok()?;
        let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
        let args: Vec<String> = cmd
            .split(|&b| b == 0)
            .map(|a| String::from_utf8_lossy(a).to_string())
            .collect();
        (args.get(1).map(String::as_str) == Some(role) && args.contains(&want)).then_some(pid)
    })
}

/// Sends `signal` to `pid`.
pub fn signal(pid: u32, signal: i32) {
    // SAFETY: kill(2) with a pid of this test's own run.
    assert_eq!(
        unsafe { libc::kill(pid as libc::pid_t, signal) },
        0,
        "kill({pid}, {signal})"
    );
}

/// A child process that is killed and reaped when dropped (also when a test fails); its own
/// children are told when it dies.
pub struct Reaped(pub Child);

impl Drop for Reaped {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A valid Nav2D meta-tuple (meta state of 14 features) of `sampler_id` with sequence `seq`.
pub fn nav2d_tuple(sampler_id: u32, seq: u64) -> metastep_method::tuple::MetaTuple {
    metastep_method::tuple::MetaTuple {
        x: vec![0.5; 14],
        h: 1.0,
        x_next: vec![0.5; 14],
        reward: 0.0,
        j_next: -1.0,
        guarded: false,
        provenance: metastep_method::tuple::Provenance {
            sampler_id,
            meta_episode: 0,
            step: (seq % 1000) as u32,
            seq,
            model_version: None,
        },
    }
}

/// The usual start of a crash test: its own folder, batches of 150 trajectories (so samplers
/// work for seconds), `extra` TOML, and a launch of `meta_episodes` meta-episodes.
pub fn start_heavy(name: &str, extra: &str, meta_episodes: u64) -> (Launch, RunDir) {
    let base = scratch(name);
    let config = write_config(&base, 150, extra);
    let launch = Launch::with_config(&base, &config, meta_episodes, &[]).owning(base);
    let run = launch.run_dir();
    (launch, run)
}

/// A test that cannot run here for want of a capability of the machine (a mount namespace,
/// `prlimit`): outside CI it says so and the caller returns; under `CI=true` it fails, so
/// that CI cannot go green having skipped what it is there to check.
pub fn skip_unless_ci(why: &str) {
    if std::env::var_os("CI").is_some_and(|v| v == "true") {
        panic!("CI must run this test, but it cannot here: {why}");
    }
    eprintln!("skipped: {why}");
}
