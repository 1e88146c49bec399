//! Who may join a head: credentials, mutual TLS, endpoints beyond loopback, runs in rounds, and ids a host does not hold.

use super::*;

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
