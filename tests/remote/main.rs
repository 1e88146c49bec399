//! Samplers on another host, proved on one machine as if it were two (feature `remote`):
//! the head is `metastep run --listen` on loopback TCP, the "remote" host is `metastep
//! attach --connect` in a user and mount namespace of its own with a private /dev/shm and
//! iceoryx2 directory, so that the two sides share nothing but the TCP connection. Where
//! user namespaces cannot be made, the remote runs beside the head under its own iceoryx2
//! prefix (its mirror's run id), which also shares nothing but zenoh.

#![cfg(feature = "remote")]

#[path = "../support/mod.rs"]
mod support;

use metastep_common::run::{read_json, RunDir, SamplerStats, Summary, Who};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use support::*;

mod admission;
mod recovery;

/// A loopback TCP port for a head to listen on: free now, and below the kernel's range of
/// ephemeral ports, so that no connection's own end (the remotes' and other tests') can
/// take it before the head binds it, as a port the kernel picked for `:0` could be. Each
/// test of this binary takes the next one from a base of its own process.
fn free_port() -> u16 {
    static NEXT: std::sync::atomic::AtomicU16 = std::sync::atomic::AtomicU16::new(0);
    let range = std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range").unwrap();
    let first_ephemeral: u16 = range.split_whitespace().next().unwrap().parse().unwrap();
    let base = 20_000 + (std::process::id() % 400) as u16 * 16;
    loop {
        let port = base + NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        assert!(
            port < first_ephemeral,
            "no port left below the ephemeral range"
        );
        if std::net::TcpListener::bind(("127.0.0.1", port)).is_ok() {
            return port;
        }
    }
}

/// iceoryx2's directory (node and service files), private to the remote's namespace.
const ICEORYX2_ROOT: &str = "/tmp/iceoryx2";

/// Whether this machine can make an unprivileged user and mount namespace.
fn namespaces_available() -> bool {
    Command::new("unshare")
        .args(["-Urm", "true"])
        .output()
        .is_ok_and(|o| o.status.success())
}

/// `metastep attach --connect …` as a remote host: killed with its process group and
/// reaped when dropped. In a namespace it writes, as it ends, the shared-memory files it
/// left (none, if it cleaned up) to `left`.
struct Remote {
    child: Child,
    log: PathBuf,
    left: PathBuf,
    namespaced: bool,
    status: Option<ExitStatus>,
}

impl Remote {
    fn start(
        base: &Path,
        endpoint: &str,
        samplers: u32,
        meta_episodes: u64,
        extra: &[&str],
        env: &[(&str, &str)],
    ) -> Remote {
        let log = base.join("remote.log");
        let left = base.join("remote.left");
        let workdir = base.join("remote");
        let mut args: Vec<String> = [
            "attach",
            "--connect",
            endpoint,
            "--samplers",
            &samplers.to_string(),
            "--meta-episodes",
            &meta_episodes.to_string(),
            "--workdir",
            workdir.to_str().unwrap(),
            "--host",
            "far",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        args.extend(extra.iter().map(|s| s.to_string()));
        let namespaced = namespaces_available();
        let mut command = if namespaced {
            let script = format!(
                "mount -t tmpfs tmpfs /dev/shm && mkdir -p {ICEORYX2_ROOT} && \
                 mount -t tmpfs tmpfs {ICEORYX2_ROOT} && \"$@\"; rc=$?; \
                 find /dev/shm {ICEORYX2_ROOT} -type f > \"{}\"; exit $rc",
                left.display()
            );
            let mut c = Command::new("unshare");
            c.args([
                "-Urm",
                "--",
                "sh",
                "-c",
                &script,
                "sh",
                env!("CARGO_BIN_EXE_metastep"),
            ]);
            c.args(&args);
            c
        } else {
            eprintln!(
                "no user namespaces here: the remote runs beside the head under its own prefix"
            );
            let mut c = metastep();
            c.args(&args);
            c
        };
        command.envs(env.iter().copied());
        let child = command
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .process_group(0)
            .spawn()
            .expect("start metastep attach");
        Remote {
            child,
            log,
            left,
            namespaced,
            status: None,
        }
    }

    fn wait(&mut self) -> ExitStatus {
        if let Some(s) = self.status {
            return s;
        }
        let status = wait_until("the remote attach to exit", || {
            self.child.try_wait().unwrap()
        });
        self.status = Some(status);
        status
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// The mirror run folder the remote made.
    fn mirror(&self, base: &Path) -> RunDir {
        let dir = base.join("remote");
        wait_until("the remote's mirror folder", || {
            let entry = std::fs::read_dir(&dir).ok()?.flatten().next()?;
            RunDir::open(&entry.path()).ok()
        })
    }

    /// Asserts that the remote host kept no shared memory of the run.
    fn assert_no_leftovers(&self, base: &Path) {
        if self.namespaced {
            let left = std::fs::read_to_string(&self.left).expect("the namespace's leftover list");
            assert!(
                left.trim().is_empty(),
                "the remote left shared memory: {left}"
            );
        } else {
            assert_no_leftovers(&self.mirror(base));
        }
    }
}

impl Drop for Remote {
    fn drop(&mut self) {
        // SAFETY: killpg on the group made for this child.
        unsafe {
            libc::killpg(self.child.id() as libc::pid_t, libc::SIGKILL);
        }
        let _ = self.child.wait();
    }
}

/// A head of one local sampler that waits for `remote` remote samplers, listening on a
/// fresh loopback port; `extra` more flags.
fn head(
    base: &Path,
    batch_size: usize,
    meta_episodes: u64,
    remote: u32,
    extra: &[&str],
) -> (Launch, RunDir, String) {
    head_on("tcp", base, batch_size, meta_episodes, remote, extra)
}

/// [`head`] on a `scheme` endpoint (`tcp`, `tls`).
fn head_on(
    scheme: &str,
    base: &Path,
    batch_size: usize,
    meta_episodes: u64,
    remote: u32,
    extra: &[&str],
) -> (Launch, RunDir, String) {
    let config = write_config(
        base,
        batch_size,
        "[run]\nrefit_every = 200\nack_timeout_s = 120",
    );
    let endpoint = format!("{scheme}/127.0.0.1:{}", free_port());
    let remote = remote.to_string();
    let mut args = vec![
        "--samplers",
        "1",
        "--listen",
        &endpoint,
        "--wait-for-remote",
        &remote,
    ];
    args.extend_from_slice(extra);
    let launch = Launch::with_config(base, &config, meta_episodes, &args);
    let run = launch.run_dir();
    // Ready when the head's bridge has written its stats (its queryables are declared).
    wait_until("the head's bridge", || {
        run.root().join("bridge.json").exists().then_some(())
    });
    (launch, run, endpoint)
}

/// Exact accounting over both hosts: each sampler's acked = sent, the learner's accepted =
/// their sum, every remote sampler finished with `per_remote` tuples, the final model scored.
fn assert_exact(run: &RunDir, remote_ids: &[u32], per_remote: u64) -> Summary {
    let s = summary(run);
    let sent: u64 = s.samplers.iter().map(|x| x.tuples_sent).sum();
    for x in &s.samplers {
        assert_eq!(x.tuples_acked, x.tuples_sent, "sampler {}: {x:?}", x.id);
    }
    assert_eq!(s.learner.tuples_accepted, sent, "{s:?}");
    for &id in remote_ids {
        let stats: SamplerStats = read_json(&run.stats_path(Who::Sampler(id))).unwrap();
        assert!(stats.finished, "remote sampler {id}: {stats:?}");
        assert_eq!(stats.tuples_sent, per_remote, "remote sampler {id}");
        assert_eq!(run.remote_sampler(id), Some(("far".to_string(), false)));
    }
    assert!(s.evaluator.finished, "{s:?}");
    let last = run.latest_model_version().expect("a model");
    let scored = metastep_common::run::read_scores(&run.root().join("scores.csv")).unwrap();
    assert!(
        scored.iter().any(|r| r.version == Some(last)),
        "the final model v{last} is not scored"
    );
    s
}

/// The head's bridge forwarded every tuple the remote samplers `ids` sent, and no copy beyond
/// what they put on the bridge: each tuple once and each resend (a tuple whose
/// acknowledgement took longer than the resend delay, as on 2 busy cores). A resend still on
/// its way when the job ends is not forwarded, so with resends the count lies between.
fn assert_forwarded(run: &RunDir, ids: &[u32]) {
    let bridge: serde_json::Value = read_json(&run.root().join("bridge.json")).unwrap();
    let forwarded = bridge["forwarded"].as_u64().expect("a count");
    let (mut sent, mut resends) = (0, 0);
    for &id in ids {
        let s = read_json::<SamplerStats>(&run.stats_path(Who::Sampler(id))).unwrap();
        sent += s.tuples_sent;
        resends += s.resends;
    }
    assert!(
        (sent..=sent + resends).contains(&forwarded),
        "sent {sent}, resent {resends}: {bridge}"
    );
}

#[test]
fn a_head_and_a_remote_host_of_two_samplers_complete_with_exact_accounting() {
    let base = scratch("remote-exact");
    let (mut launch, run, endpoint) = head(&base, 10, 40, 2, &[]);
    let mut remote = Remote::start(&base, &endpoint, 2, 20, &[], &[]);
    assert!(remote.wait().success(), "{}", remote.log());
    assert!(launch.wait().success(), "{}", launch.log());
    let s = assert_exact(&run, &[1, 2], 20 * 5);
    assert_eq!(s.samplers.len(), 3);
    assert_forwarded(&run, &[1, 2]);
    let bridge: serde_json::Value = read_json(&run.root().join("bridge.json")).unwrap();
    assert_eq!(
        bridge["hosts"]["far"],
        serde_json::json!([1, 2]),
        "{bridge}"
    );
    assert_remote_metrics_on_the_head(&run, &remote.mirror(&base), &[1, 2], 20);
    assert_no_leftovers(&run);
    remote.assert_no_leftovers(&base);
}

/// The remote samplers' metrics reached the head's run folder: their rows in its
/// `metrics.csv` exactly as the mirror has them (each once, in order), and their TensorBoard
/// series in `tb/sampler-{id}/`, ending at `meta_episodes`.
fn assert_remote_metrics_on_the_head(
    run: &RunDir,
    mirror: &RunDir,
    ids: &[u32],
    meta_episodes: u64,
) {
    use metastep_common::run::read_metrics;
    use metastep_common::run::tfevents::read_event_file;
    let (head, _) = read_metrics(&run.metrics_path()).unwrap();
    let (there, _) = read_metrics(&mirror.metrics_path()).unwrap();
    for id in ids {
        let process = format!("sampler/{id}");
        let of = |rows: &[metastep_common::run::MetricRow]| -> Vec<_> {
            rows.iter()
                .filter(|r| r.process == process)
                .cloned()
                .collect()
        };
        let (ours, theirs) = (of(&head), of(&there));
        assert!(!theirs.is_empty(), "the mirror has no rows of {process}");
        assert_eq!(ours, theirs, "{process}");
        let tb = run.tb_dir(&process);
        let files: Vec<_> = std::fs::read_dir(&tb).unwrap().flatten().collect();
        let scalars: Vec<_> = files
            .iter()
            .flat_map(|f| read_event_file(&f.path()).unwrap())
            .filter(|s| s.tag == format!("{process}/meta_episodes"))
            .collect();
        assert_eq!(
            scalars.last().map(|s| s.value),
            Some(meta_episodes as f32),
            "{process} in {}",
            tb.display()
        );
    }
}

#[test]
fn two_runs_on_one_zenoh_network_never_exchange_a_message() {
    let (base_a, base_b) = (scratch("remote-two-a"), scratch("remote-two-b"));
    let (mut head_a, run_a, endpoint_a) = head(&base_a, 10, 20, 1, &[]);
    // Head B's router connects to head A's: one zenoh network of two runs.
    let port_a = endpoint_a.rsplit(':').next().unwrap();
    let joined = base_b.join("zenoh.json5");
    std::fs::write(
        &joined,
        format!("{{ connect: {{ endpoints: [\"tcp/127.0.0.1:{port_a}\"] }} }}"),
    )
    .unwrap();
    let (mut head_b, run_b, _) = head(
        &base_b,
        10,
        20,
        1,
        &["--zenoh-config", joined.to_str().unwrap()],
    );
    // Through A's endpoint both runs answer: a remote must say which it joins.
    let ask = base_a.join("ask");
    std::fs::create_dir_all(&ask).unwrap();
    let mut unnamed = Remote::start(&ask, &endpoint_a, 1, 5, &[], &[]);
    assert!(!unnamed.wait().success());
    assert!(
        unnamed.log().contains("several runs answer"),
        "{}",
        unnamed.log()
    );
    // One remote for each run, both through A's endpoint: B's first. B's remote reaches head B
    // only through A's router, which goes when run A ends; run A cannot end before its own
    // remote has joined and finished, so B's is done while A's router is sure to be up.
    for (run, dir, n) in [(&run_b, "for-b", 11), (&run_a, "for-a", 7)] {
        let base = base_a.join(dir);
        std::fs::create_dir_all(&base).unwrap();
        let mut r = Remote::start(&base, &endpoint_a, 1, n, &["--run-id", run.run_id()], &[]);
        assert!(r.wait().success(), "{}", r.log());
    }
    assert!(head_a.wait().success(), "{}", head_a.log());
    assert!(head_b.wait().success(), "{}", head_b.log());
    // Each run holds its own remote's tuples and nothing of the other's.
    assert_exact(&run_a, &[1], 7 * 5);
    assert_exact(&run_b, &[1], 11 * 5);
    for (run, n) in [(&run_a, 7 * 5), (&run_b, 11 * 5)] {
        assert_forwarded(run, &[1]);
        assert_eq!(summary(run).learner.tuples_accepted, 20 * 5 + n);
    }
}

/// A head of one local sampler of 10 meta-episodes on `config` that waits for one remote
/// sampler, listening on a fresh loopback port, once its bridge is up.
fn head_waiting_for_one(base: &Path, config: &Path) -> (Launch, RunDir, String) {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let args = [
        "--samplers",
        "1",
        "--listen",
        &endpoint,
        "--wait-for-remote",
        "1",
    ];
    let launch = Launch::with_config(base, config, 10, &args);
    let run = launch.run_dir();
    wait_until("the head's bridge", || {
        run.root().join("bridge.json").exists().then_some(())
    });
    (launch, run, endpoint)
}

#[test]
fn a_remote_that_joins_late_acts_with_the_newest_model_from_its_start() {
    // ε = 0: with a model every h is greedy and names its model; without one, uniform.
    let base = scratch("remote-late");
    let config = write_config(
        &base,
        150,
        "[run]\nrefit_every = 50\nexplore = \"epsilon-greedy:0\"\nack_timeout_s = 120",
    );
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut launch = Launch::with_config(
        &base,
        &config,
        100_000,
        &["--samplers", "1", "--listen", &endpoint],
    );
    let run = launch.run_dir();
    // A model is published before the remote joins: its notice went out before then, so
    // the remote can only have it from the head's answer to its model query.
    let first = wait_until("a published model", || run.latest_model_version());
    wait_until("the head's bridge", || {
        run.root().join("bridge.json").exists().then_some(())
    });
    let mut remote = Remote::start(&base, &endpoint, 1, 20, &[], &[]);
    assert!(remote.wait().success(), "{}", remote.log());
    signal(launch.pid(), libc::SIGINT);
    assert_eq!(launch.wait().code(), Some(130), "{}", launch.log());
    let logged = metastep_common::run::read_tuple_log(&run.tuple_log()).unwrap();
    let versions: Vec<Option<u64>> = logged
        .tuples
        .iter()
        .filter(|t| t.provenance.sampler_id == 1)
        .map(|t| t.provenance.model_version)
        .collect();
    assert_eq!(versions.len(), 100);
    assert!(versions.iter().all(|v| *v >= Some(first)), "{versions:?}");
    assert_no_leftovers(&run);
    remote.assert_no_leftovers(&base);
}
