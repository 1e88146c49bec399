//! Samplers on another host, proved on one machine as if it were two (feature `remote`):
//! the head is `metastep run --listen` on loopback TCP, the "remote" host is `metastep
//! attach --connect` in a user and mount namespace of its own with a private /dev/shm and
//! iceoryx2 directory, so that the two sides share nothing but the TCP connection. Where
//! user namespaces cannot be made, the remote runs beside the head under its own iceoryx2
//! prefix (its mirror's run id), which also shares nothing but zenoh.

#![cfg(feature = "remote")]

mod support;

use metastep_common::run::{read_json, RunDir, SamplerStats, Summary, Who};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use support::*;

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
fn a_killed_remote_bridge_and_dropped_frames_lose_nothing_acknowledged() {
    let base = scratch("remote-kill");
    // Heavy batches keep the remote samplers busy for seconds; every third frame is
    // dropped on its way out, and the bridge is killed once tuples flow.
    let (mut launch, run, endpoint) = head(&base, 150, 60, 2, &[]);
    let mut remote = Remote::start(
        &base,
        &endpoint,
        2,
        60,
        &[],
        &[("METASTEP_BRIDGE_DROP_EVERY", "3")],
    );
    let mirror = remote.mirror(&base);
    wait_until("remote tuples acknowledged on the head", || {
        let s: SamplerStats = read_json(&run.stats_path(Who::Sampler(1))).ok()?;
        (s.tuples_acked > 0 && !s.finished).then_some(())
    });
    let pid: u32 = std::fs::read_to_string(mirror.root().join("bridge.pid"))
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    signal(pid, libc::SIGKILL);
    assert!(remote.wait().success(), "{}", remote.log());
    assert!(launch.wait().success(), "{}", launch.log());
    assert!(
        remote.log().contains("restarting the bridge"),
        "{}",
        remote.log()
    );
    assert_exact(&run, &[1, 2], 60 * 5);
    let resends: u64 = [1, 2]
        .iter()
        .map(|&id| {
            read_json::<SamplerStats>(&run.stats_path(Who::Sampler(id)))
                .unwrap()
                .resends
        })
        .sum();
    assert!(resends > 0, "dropped frames must have been resent");
    assert_no_leftovers(&run);
    remote.assert_no_leftovers(&base);
}

/// A remote presenting `bad` (flags of `attach`) cannot connect, is counted in the head's
/// `bridge.json` and claims no id; then one presenting `good` joins with one sampler of 5
/// meta-episodes, and the job completes with exact accounting.
fn refused_then_admitted(
    base: &Path,
    mut launch: Launch,
    run: &RunDir,
    endpoint: &str,
    bad: &[&str],
    good: &[&str],
) {
    let bad_base = base.join("refused");
    std::fs::create_dir_all(&bad_base).unwrap();
    let mut refused = Remote::start(&bad_base, endpoint, 1, 5, bad, &[]);
    assert!(
        !refused.wait().success(),
        "a wrong credential must be refused"
    );
    assert!(
        refused.log().contains(&format!("connect to {endpoint}")),
        "{}",
        refused.log()
    );
    wait_until("the refusal counted", || {
        let b: serde_json::Value = read_json(&run.root().join("bridge.json")).ok()?;
        (b["auth_refused"].as_u64()? > 0).then_some(())
    });
    // No id was claimed for it: only the head's own sampler.
    assert_eq!(run.claimed_samplers().unwrap().len(), 1);
    let good_base = base.join("admitted");
    std::fs::create_dir_all(&good_base).unwrap();
    let mut admitted = Remote::start(&good_base, endpoint, 1, 5, good, &[]);
    assert!(admitted.wait().success(), "{}", admitted.log());
    assert!(launch.wait().success(), "{}", launch.log());
    assert_exact(run, &[1], 5 * 5);
}

#[test]
fn a_wrong_credential_is_refused_and_counted_and_the_right_one_joins() {
    let base = scratch("remote-auth");
    let dictionary = base.join("users.txt");
    std::fs::write(&dictionary, "alice:right-horse\n").unwrap();
    let (wrong, right) = (base.join("wrong.txt"), base.join("right.txt"));
    std::fs::write(&wrong, "alice:battery-staple\n").unwrap();
    std::fs::write(&right, "alice:right-horse\n").unwrap();
    let (launch, run, endpoint) = head(
        &base,
        10,
        20,
        1,
        &["--credentials", dictionary.to_str().unwrap()],
    );
    refused_then_admitted(
        &base,
        launch,
        &run,
        &endpoint,
        &["--user-file", wrong.to_str().unwrap()],
        &["--user-file", right.to_str().unwrap()],
    );
}

#[test]
fn a_run_in_rounds_does_not_listen_for_remote_samplers() {
    let base = scratch("remote-rounds");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let out = metastep()
        .args(["run", "--rounds", "2", "--listen", &endpoint, "--out"])
        .arg(base.join("runs"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--listen") && err.contains("`run.rounds` = 2"),
        "{err}"
    );
    assert!(
        !base.join("runs").exists(),
        "no run folder for a run that cannot start"
    );
}

#[test]
fn a_head_beyond_loopback_without_credentials_does_not_start() {
    let base = scratch("remote-open");
    let out = metastep()
        .args(["run", "--listen", "tcp/0.0.0.0:1", "--out"])
        .arg(base.join("runs"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--credentials"), "{err}");
    assert!(
        !base.join("runs").exists(),
        "no run folder for a run that cannot start"
    );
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
fn a_remote_host_that_dies_is_marked_lost_and_the_job_completes() {
    let base = scratch("remote-lost");
    let config = write_config(&base, 150, "[run]\nrefit_every = 200\nack_timeout_s = 10");
    let (mut launch, run, endpoint) = head_waiting_for_one(&base, &config);
    let remote = Remote::start(&base, &endpoint, 1, 100_000, &[], &[]);
    wait_until("the remote sampler's stats on the head", || {
        let s: SamplerStats = read_json(&run.stats_path(Who::Sampler(1))).ok()?;
        (s.tuples_acked > 0).then_some(())
    });
    drop(remote); // the whole remote host, bridge and samplers, killed
    assert!(launch.wait().success(), "{}", launch.log());
    assert_eq!(run.remote_sampler(1), Some(("far".to_string(), true)));
    let s = summary(&run);
    // What the lost sampler had acknowledged is in the dataset; nothing more is claimed.
    let lost = s.samplers.iter().find(|x| x.id == 1).unwrap();
    assert!(!lost.finished && lost.tuples_acked > 0, "{lost:?}");
    assert!(
        s.learner.tuples_accepted >= 10 * 5 + lost.tuples_acked,
        "{s:?}"
    );
    assert_no_leftovers(&run);
}

#[test]
fn loopback_endpoints_need_no_credentials_and_others_do() {
    use metastep_common::ipc::remote::{check_listen_is_authenticated, is_loopback, Credentials};
    for e in [
        "tcp/127.0.0.1:7447",
        "tcp/localhost:1",
        "tcp/[::1]:7447",
        "tls/127.0.0.2:9",
    ] {
        assert!(is_loopback(e), "{e}");
        assert!(check_listen_is_authenticated(e, &Credentials::default()).is_ok());
    }
    let wide = "tcp/0.0.0.0:7447";
    assert!(!is_loopback(wide));
    let e = check_listen_is_authenticated(wide, &Credentials::default()).unwrap_err();
    assert!(e.to_string().contains("--credentials"), "{e}");
    let with_dict = Credentials {
        dictionary: Some("users.txt".into()),
        ..Credentials::default()
    };
    assert!(check_listen_is_authenticated(wide, &with_dict).is_ok());
}

#[test]
fn a_host_name_becomes_one_key_chunk() {
    use metastep_common::ipc::remote::key_chunk;
    assert_eq!(key_chunk("node-1.lab/x*"), "node-1_lab_x_");
    assert_eq!(key_chunk(""), "host");
}

/// A certificate authority and, signed by it, a certificate for `who` (valid for
/// 127.0.0.1 and localhost), made with the `openssl` command as README's setup does.
fn certificates(dir: &Path, who: &[&str]) {
    std::fs::create_dir_all(dir).unwrap();
    let openssl = |args: &[&str]| {
        let out = Command::new("openssl")
            .args(args)
            .current_dir(dir)
            .output()
            .expect("the openssl command (Debian package openssl) makes the test's certificates");
        assert!(
            out.status.success(),
            "openssl {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    openssl(&[
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca-key.pem",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        "/CN=metastep-ca",
    ]);
    std::fs::write(
        dir.join("san.ext"),
        "subjectAltName=DNS:localhost,IP:127.0.0.1\n",
    )
    .unwrap();
    for w in who {
        let (key, csr, pem) = (
            format!("{w}-key.pem"),
            format!("{w}.csr"),
            format!("{w}.pem"),
        );
        openssl(&[
            "req",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            &key,
            "-out",
            &csr,
            "-subj",
            &format!("/CN={w}"),
        ]);
        openssl(&[
            "x509",
            "-req",
            "-in",
            &csr,
            "-CA",
            "ca.pem",
            "-CAkey",
            "ca-key.pem",
            "-CAcreateserial",
            "-out",
            &pem,
            "-days",
            "2",
            "-extfile",
            "san.ext",
        ]);
    }
}

/// A zenoh configuration for mutual TLS: `side` is `listen` or `connect`, with the
/// certificate of `who` from `certs` and the authority of `trusted`.
fn tls_config(path: &Path, certs: &Path, trusted: &Path, side: &str, who: &str) {
    let (d, ca) = (certs.display(), trusted.display());
    std::fs::write(
        path,
        format!(
            "{{ transport: {{ link: {{ tls: {{ {side}_private_key: \"{d}/{who}-key.pem\", \
             {side}_certificate: \"{d}/{who}.pem\", root_ca_certificate: \"{ca}/ca.pem\", \
             enable_mtls: true }} }} }} }}"
        ),
    )
    .unwrap();
}

#[test]
fn over_mutual_tls_a_trusted_remote_joins_and_a_foreign_certificate_is_refused() {
    let base = scratch("remote-tls");
    let (ours, foreign) = (base.join("certs"), base.join("foreign"));
    certificates(&ours, &["head", "remote"]);
    certificates(&foreign, &["remote"]);
    let (head_cfg, good_cfg, bad_cfg) = (
        base.join("head.json5"),
        base.join("good.json5"),
        base.join("bad.json5"),
    );
    tls_config(&head_cfg, &ours, &ours, "listen", "head");
    tls_config(&good_cfg, &ours, &ours, "connect", "remote");
    // Trusts the head, but presents a certificate of another authority.
    tls_config(&bad_cfg, &foreign, &ours, "connect", "remote");
    let (launch, run, endpoint) = head_on(
        "tls",
        &base,
        10,
        20,
        1,
        &["--zenoh-config", head_cfg.to_str().unwrap()],
    );
    refused_then_admitted(
        &base,
        launch,
        &run,
        &endpoint,
        &["--zenoh-config", bad_cfg.to_str().unwrap()],
        &["--zenoh-config", good_cfg.to_str().unwrap()],
    );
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

#[test]
fn a_remote_host_that_comes_back_resumes_its_samplers_and_the_budget_holds() {
    let base = scratch("remote-back");
    let (mut launch, run, endpoint) = head(&base, 150, 40, 2, &[]);
    let first = Remote::start(&base, &endpoint, 2, 400, &[], &[]);
    // Sampler 2 well short of its budget when the host goes, so it is resumed. Sampler 1 may
    // have finished by then on busy cores (it starts first): a finished id is not run again,
    // and the host gets a new id in its place.
    wait_until("remote tuples acknowledged on the head", || {
        let s: SamplerStats = read_json(&run.stats_path(Who::Sampler(2))).ok()?;
        (s.tuples_acked > 0 && s.tuples_acked < 1000 && !s.finished).then_some(())
    });
    drop(first); // the whole host: attach, bridge and samplers
                 // Its bridge's liveliness token is gone before the host joins again.
    wait_until("the head to see the host gone", || {
        let b: serde_json::Value = read_json(&run.root().join("bridge.json")).ok()?;
        let alive = b["alive"].as_array()?;
        alive.is_empty().then_some(())
    });
    let again = base.join("again");
    std::fs::create_dir_all(&again).unwrap();
    let mut second = Remote::start(&again, &endpoint, 2, 400, &[], &[]);
    assert!(second.wait().success(), "{}", second.log());
    let resumed = resumed_ids(&second.log());
    assert!(
        resumed.contains(&2) && resumed.iter().all(|id| [1, 2].contains(id)),
        "{}",
        second.log()
    );
    assert!(launch.wait().success(), "{}", launch.log());
    // Every remote id made exactly its budget across both hosts' lives.
    let ids: Vec<u32> = (1..=4 - resumed.len() as u32).collect();
    assert_exact(&run, &ids, 400 * 5);
    assert_eq!(run.claimed_samplers().unwrap().len(), 1 + ids.len());
    for id in ids {
        assert_dense(&run, id, 2000);
    }
    assert_no_leftovers(&run);
    second.assert_no_leftovers(&again);
}

/// The ids an attach says it resumes: `… (resuming [2, 3])` in its log.
fn resumed_ids(log: &str) -> Vec<u32> {
    let start = log
        .find("(resuming [")
        .expect("the attach says what it resumes")
        + 11;
    let end = start + log[start..].find(']').expect("a closed list");
    log[start..end]
        .split(", ")
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().expect("an id"))
        .collect()
}

#[test]
fn a_remote_cannot_speak_for_a_sampler_it_does_not_hold_and_garbage_is_counted() {
    use metastep_common::ipc::remote::{Credentials, Link};
    use metastep_common::wire;
    let base = scratch("remote-forged");
    let (mut launch, run, endpoint) = head(&base, 10, 20, 1, &[]);
    // A host that never joined puts, on the run's own key, a well-formed tuple of the
    // head's sampler 0 and bytes that are no message at all.
    let link = Link::connect(&endpoint, &Credentials::default(), Some(run.run_id())).unwrap();
    let forged = wire::encode_tuple(&nav2d_tuple(0, 0));
    let frame = wire::encode_frame([forged.as_slice(), b"not a message at all".as_slice()]);
    link.put("tuples/intruder", frame).unwrap();
    link.put("tuples/intruder", b"not a frame".to_vec())
        .unwrap();
    let kinds = wait_until("the forged payloads counted", || {
        let b: serde_json::Value = read_json(&run.root().join("bridge.json")).ok()?;
        let kinds = b["rejected"]["by_kind"].clone();
        (kinds["foreign_sampler"] == 1 && kinds["bad_magic"] == 2).then_some(kinds)
    });
    link.close();
    // A real remote completes the job: nothing forged is in its dataset.
    let mut remote = Remote::start(&base, &endpoint, 1, 5, &[], &[]);
    assert!(remote.wait().success(), "{}", remote.log());
    assert!(launch.wait().success(), "{}", launch.log());
    let s = assert_exact(&run, &[1], 5 * 5);
    assert_eq!(s.learner.tuples_accepted, 20 * 5 + 5 * 5, "{kinds}");
}

/// A head of one local sampler and a remote host of one sampler ([`REMOTE_SHARE`]
/// meta-episodes of heavy batches), stopped by Ctrl-C while the remote is well short of its budget, its host
/// killed with it. Returns the run and the scratch folder.
/// Long enough (about 8 s on 2 idle cores) that the stop finds it well short of its end.
const REMOTE_SHARE: u64 = 2000;

fn stopped_with_a_remote_share(name: &str, ack_timeout_s: u32) -> (RunDir, Scratch) {
    let base = scratch(name);
    let config = write_config(
        &base,
        150,
        &format!("[run]\nrefit_every = 200\nack_timeout_s = {ack_timeout_s}"),
    );
    let (mut launch, run, endpoint) = head_waiting_for_one(&base, &config);
    let first = Remote::start(&base, &endpoint, 1, REMOTE_SHARE, &[], &[]);
    wait_until("remote tuples acknowledged on the head", || {
        let s: SamplerStats = read_json(&run.stats_path(Who::Sampler(1))).ok()?;
        // Well short: under half of its tuples (the stats come every 500 ms).
        (s.tuples_acked > 0 && s.tuples_acked < REMOTE_SHARE * 5 / 2).then_some(())
    });
    signal(launch.pid(), libc::SIGINT);
    assert_eq!(launch.wait().code(), Some(130), "{}", launch.log());
    drop(first); // the whole host
    (run, base)
}

/// The resume of `run` listening on a fresh port, its launcher's files under `base/name`.
fn resume_listening(run: &RunDir, base: &Path, name: &str) -> (Launch, String) {
    let dir = base.join(name);
    std::fs::create_dir_all(&dir).unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let root = run.root().to_str().unwrap();
    let launch = Launch::start(&dir, &["--resume", root, "--listen", &endpoint]);
    (launch, endpoint)
}

/// Sampler `id` made exactly `n` tuples, sequences 0..n, each logged once.
fn assert_dense(run: &RunDir, id: u32, n: u64) {
    let logged = metastep_common::run::read_tuple_log(&run.tuple_log()).unwrap();
    let mut seqs: Vec<u64> = logged
        .tuples
        .iter()
        .filter(|t| t.provenance.sampler_id == id)
        .map(|t| t.provenance.seq)
        .collect();
    seqs.sort();
    assert_eq!(seqs, (0..n).collect::<Vec<_>>(), "sampler {id}");
}

#[test]
fn a_resumed_head_waits_for_its_remote_host_which_resumes_its_sampler() {
    let (run, base) = stopped_with_a_remote_share("remote-resume-back", 120);
    let (mut resumed, endpoint) = resume_listening(&run, &base, "resume");
    wait_until("the resumed head to wait for the host", || {
        resumed.log().contains("waiting up to 120 s").then_some(())
    });
    let again = base.join("again");
    std::fs::create_dir_all(&again).unwrap();
    let mut host = Remote::start(&again, &endpoint, 1, REMOTE_SHARE, &[], &[]);
    assert!(host.wait().success(), "{}", host.log());
    assert_eq!(resumed_ids(&host.log()), [1], "{}", host.log());
    assert!(resumed.wait().success(), "{}", resumed.log());
    assert!(
        !resumed.log().contains("did not rejoin"),
        "{}",
        resumed.log()
    );
    assert_exact(&run, &[1], REMOTE_SHARE * 5);
    assert_dense(&run, 1, REMOTE_SHARE * 5);
    assert_eq!(run.claimed_samplers().unwrap().len(), 2);
    assert_no_leftovers(&run);
    host.assert_no_leftovers(&again);
}

#[test]
fn a_resumed_head_runs_the_samplers_of_a_host_that_does_not_come_back() {
    let (run, base) = stopped_with_a_remote_share("remote-resume-gone", 10);
    let (mut resumed, _) = resume_listening(&run, &base, "resume");
    assert!(resumed.wait().success(), "{}", resumed.log());
    let log = resumed.log();
    assert!(log.contains("waiting up to 10 s"), "{log}");
    assert!(
        log.contains("host far did not rejoin within 10 s of the resume: its sampler 1 runs here"),
        "{log}"
    );
    // Its own budget (the attach's meta-episodes, not the run's share), every tuple once.
    let stats: SamplerStats = read_json(&run.stats_path(Who::Sampler(1))).unwrap();
    assert!(stats.finished, "{stats:?}");
    assert_eq!(stats.meta_episodes_budget, REMOTE_SHARE);
    assert_dense(&run, 1, REMOTE_SHARE * 5);
    let s = summary(&run);
    assert_eq!(
        s.learner.tuples_accepted,
        10 * 5 + REMOTE_SHARE * 5,
        "{s:?}"
    );
    assert_eq!(run.remote_sampler(1), None, "the sampler ran here");
    assert_no_leftovers(&run);
}
