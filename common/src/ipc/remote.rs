//! Samplers on other hosts: the zenoh side of a run (feature `remote`).
//!
//! Every zenoh call of metastep is in this file, as every iceoryx2 call is in its parent.
//! A [`Link`] is a zenoh session tied to one run: its keys are all under
//! `metastep/<run id>/`, so two runs on one zenoh network never see each other's messages.
//! What travels is what travels over shared memory on one host, packed into
//! [`wire::encode_frame`] frames so that one network message carries many tuples:
//!
//! | key | from → to | payload |
//! | --- | --- | --- |
//! | `tuples/<host>` | remote → head | frames of encoded tuples and sampler messages |
//! | `acks` | head → remotes | the newest acknowledgement table |
//! | `models` | head → remotes | a model file, as the learner wrote it |
//! | `model` (queryable) | head → a remote that asks | the newest model file |
//! | `stats/<id>` | remote → head | a remote sampler's `samplers/<id>.json` |
//! | `join` (queryable) | a remote → head | [`wire::JoinMessage`] request and answer |
//! | `alive/<host>` (liveliness) | remote | held while the host's bridge runs |
//!
//! Every put is reliable (zenoh's default) with congestion control `Block`: zenoh does not drop a message
//! under load, and what a link loses when it breaks is sent again by the samplers'
//! outboxes (nothing is acknowledged before the learner holds it).
//!
//! Multicast scouting and gossip are off: a link talks only to the endpoint it was given.

use crate::error::IpcError;
use crate::wire::{self, JoinMessage};
use std::path::Path;
use std::time::Duration;
use zenoh::handlers::FifoChannelHandler;
use zenoh::qos::CongestionControl;
use zenoh::query::{Query, Queryable};
use zenoh::sample::{Sample, SampleKind};
use zenoh::{Session, Wait};

fn zerr(action: impl Into<String>) -> impl FnOnce(zenoh::Error) -> IpcError {
    let action = action.into();
    move |e| IpcError {
        action,
        detail: e.to_string(),
    }
}

/// How a link authenticates.
#[derive(Debug, Clone, Default)]
pub struct Credentials {
    /// On the head: a zenoh user/password dictionary (`user:password` per line); a remote
    /// must present one of its pairs.
    pub dictionary: Option<std::path::PathBuf>,
    /// On a remote: the user and password it presents.
    pub user: Option<(String, String)>,
    /// A zenoh configuration file laid under ours (TLS certificates, say); our settings of
    /// mode, endpoints and scouting win over it.
    pub zenoh_config: Option<std::path::PathBuf>,
}

/// Whether `endpoint` (`tcp/HOST:PORT`, `tls/HOST:PORT`) names this machine only.
pub fn is_loopback(endpoint: &str) -> bool {
    let addr = endpoint.split_once('/').map_or(endpoint, |(_, a)| a);
    let host = addr.rsplit_once(':').map_or(addr, |(h, _)| h);
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host == "localhost"
        || host == "::1"
        || host
            .parse::<std::net::Ipv4Addr>()
            .is_ok_and(|ip| ip.is_loopback())
}

/// A head that listens beyond this machine must authenticate its remotes: TLS (a `tls/`
/// endpoint with certificates in the zenoh config) or a user/password dictionary.
pub fn check_listen_is_authenticated(endpoint: &str, creds: &Credentials) -> Result<(), IpcError> {
    let tls = endpoint.starts_with("tls/") && creds.zenoh_config.is_some();
    if is_loopback(endpoint) || tls || creds.dictionary.is_some() {
        return Ok(());
    }
    Err(IpcError {
        action: format!("listen on {endpoint}"),
        detail: "an endpoint beyond this machine needs authentication: give --credentials \
                 FILE (user:password lines), or a tls/ endpoint with --zenoh-config naming \
                 the certificates"
            .into(),
    })
}

/// Which side of a run a link is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Side {
    /// The host of the learner: listens.
    Head,
    /// A host of samplers: connects.
    Remote,
}

fn zenoh_config(
    side: Side,
    endpoint: &str,
    creds: &Credentials,
) -> Result<zenoh::Config, IpcError> {
    let mut c = match &creds.zenoh_config {
        Some(path) => zenoh::Config::from_file(path)
            .map_err(zerr(format!("read zenoh config {}", path.display())))?,
        None => zenoh::Config::default(),
    };
    let quoted = serde_json::to_string(endpoint).expect("a string serializes");
    let mut set = |key: &str, value: String| {
        c.insert_json5(key, &value).map_err(|e| IpcError {
            action: format!("set zenoh {key}"),
            detail: e.to_string(),
        })
    };
    match side {
        Side::Head => {
            set("mode", "\"router\"".into())?;
            set("listen/endpoints", format!("[{quoted}]"))?;
        }
        Side::Remote => {
            set("mode", "\"client\"".into())?;
            set("connect/endpoints", format!("[{quoted}]"))?;
        }
    }
    set("scouting/multicast/enabled", "false".into())?;
    set("scouting/gossip/enabled", "false".into())?;
    if let Some(dict) = &creds.dictionary {
        let path = serde_json::to_string(&dict.to_string_lossy()).expect("a string serializes");
        set("transport/auth/usrpwd/dictionary_file", path)?;
    }
    if let Some((user, password)) = &creds.user {
        let user = serde_json::to_string(user).expect("a string serializes");
        let password = serde_json::to_string(password).expect("a string serializes");
        set("transport/auth/usrpwd/user", user)?;
        set("transport/auth/usrpwd/password", password)?;
    }
    Ok(c)
}

/// Opens a zenoh session on `side` of `endpoint`. A remote whose credential the head refuses
/// gets an error here (its one connection attempt fails).
fn open_session(side: Side, endpoint: &str, creds: &Credentials) -> Result<Session, IpcError> {
    let config = zenoh_config(side, endpoint, creds)?;
    zenoh::open(config).wait().map_err(|e| IpcError {
        action: match side {
            Side::Head => format!("listen on {endpoint}"),
            Side::Remote => format!("connect to {endpoint}"),
        },
        detail: format!(
            "{e} (a refused user or password, or no head listening there, look the same \
             from this side)"
        ),
    })
}

/// A host name that is one chunk of a key: letters, digits, `-` and `_` only.
pub fn key_chunk(name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if s.is_empty() {
        "host".into()
    } else {
        s
    }
}

/// The run ids whose heads answer on `session` (one, unless several runs listen there): a
/// join query without a payload is a probe, which a head answers with an empty reply.
fn find_runs(session: &Session, timeout: Duration) -> Result<Vec<String>, IpcError> {
    let replies = session
        .get("metastep/*/join")
        .timeout(timeout)
        .wait()
        .map_err(zerr("ask for runs"))?;
    let mut runs = Vec::new();
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            let key = sample.key_expr().as_str();
            if let Some(run) = key
                .strip_prefix("metastep/")
                .and_then(|k| k.strip_suffix("/join"))
            {
                runs.push(run.to_string());
            }
        }
    }
    runs.sort();
    runs.dedup();
    Ok(runs)
}

/// One run's keys on a zenoh session.
pub struct Link {
    session: Session,
    root: String,
}

/// A subscription that is read by polling.
pub type Inbox = zenoh::pubsub::Subscriber<FifoChannelHandler<Sample>>;

impl Link {
    fn new(session: Session, run_id: &str) -> Link {
        Link {
            session,
            root: format!("metastep/{}", key_chunk(run_id)),
        }
    }

    /// The head's link of run `run_id`, listening on `endpoint`; refuses an endpoint beyond
    /// this machine without authentication.
    pub fn listen(endpoint: &str, creds: &Credentials, run_id: &str) -> Result<Link, IpcError> {
        check_listen_is_authenticated(endpoint, creds)?;
        Ok(Link::new(
            open_session(Side::Head, endpoint, creds)?,
            run_id,
        ))
    }

    /// A remote's link to the head at `endpoint`, of run `run_id` or else of the one run
    /// that answers there.
    pub fn connect(
        endpoint: &str,
        creds: &Credentials,
        run_id: Option<&str>,
    ) -> Result<Link, IpcError> {
        let session = open_session(Side::Remote, endpoint, creds)?;
        let run_id = match run_id {
            Some(id) => id.to_string(),
            None => {
                let runs = find_runs(&session, Duration::from_secs(10))?;
                match runs.as_slice() {
                    [one] => one.clone(),
                    other => {
                        let _ = session.close().wait();
                        return Err(IpcError {
                            action: format!("find the run at {endpoint}"),
                            detail: if other.is_empty() {
                                "no run answers (is `metastep run --listen` running there?)".into()
                            } else {
                                format!(
                                    "several runs answer ({}): name one with --run-id",
                                    other.join(", ")
                                )
                            },
                        });
                    }
                }
            }
        };
        Ok(Link::new(session, &run_id))
    }

    /// The run id of the link's keys.
    pub fn run_id(&self) -> &str {
        self.root.trim_start_matches("metastep/")
    }

    fn key(&self, tail: &str) -> String {
        format!("{}/{tail}", self.root)
    }

    /// Puts `bytes` on `tail`, reliably (zenoh's default reliability, which its stable API
    /// does not let a put change), blocking while the network is congested.
    pub fn put(&self, tail: &str, bytes: Vec<u8>) -> Result<(), IpcError> {
        self.session
            .put(self.key(tail), bytes)
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(zerr(format!("put {tail}")))
    }

    /// Subscribes to `tail` (which may end in `*`), read by [`Link::poll`].
    pub fn subscribe(&self, tail: &str) -> Result<Inbox, IpcError> {
        self.session
            .declare_subscriber(self.key(tail))
            .wait()
            .map_err(zerr(format!("subscribe to {tail}")))
    }

    /// Every message waiting in `inbox`: the last chunk of its key and its payload.
    pub fn poll(inbox: &Inbox, mut f: impl FnMut(&str, Vec<u8>)) -> usize {
        let mut n = 0;
        while let Ok(Some(sample)) = inbox.try_recv() {
            if sample.kind() == SampleKind::Put {
                let key = sample.key_expr().as_str();
                let last = key.rsplit('/').next().unwrap_or_default();
                f(last, sample.payload().to_bytes().into_owned());
                n += 1;
            }
        }
        n
    }

    /// Answers queries on `tail` (polled with [`Link::queries`]).
    pub fn queryable(&self, tail: &str) -> Result<Queryable<FifoChannelHandler<Query>>, IpcError> {
        self.session
            .declare_queryable(self.key(tail))
            .wait()
            .map_err(zerr(format!("serve {tail}")))
    }

    /// Every query waiting on `queryable` (declared on `tail`), answered with what `answer`
    /// makes of its payload (`None`: no answer). Answers carry the queryable's own key, as
    /// a query may have asked with wildcards.
    pub fn queries(
        &self,
        tail: &str,
        queryable: &Queryable<FifoChannelHandler<Query>>,
        mut answer: impl FnMut(&[u8]) -> Option<Vec<u8>>,
    ) -> usize {
        let key = self.key(tail);
        let mut n = 0;
        while let Ok(Some(query)) = queryable.try_recv() {
            let payload = query
                .payload()
                .map(|p| p.to_bytes().into_owned())
                .unwrap_or_default();
            if let Some(bytes) = answer(&payload) {
                let _ = query.reply(key.as_str(), bytes).wait();
            }
            n += 1;
        }
        n
    }

    /// Asks the queryable on `tail` with `payload`; the first answer, if one comes in
    /// `timeout`.
    pub fn ask(
        &self,
        tail: &str,
        payload: Vec<u8>,
        timeout: Duration,
    ) -> Result<Option<Vec<u8>>, IpcError> {
        let replies = self
            .session
            .get(self.key(tail))
            .payload(payload)
            .timeout(timeout)
            .wait()
            .map_err(zerr(format!("ask {tail}")))?;
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                return Ok(Some(sample.payload().to_bytes().into_owned()));
            }
        }
        Ok(None)
    }

    /// Joins the run with `samplers` samplers of `host`: the head's answer.
    pub fn join(
        &self,
        host: &str,
        samplers: u32,
        timeout: Duration,
    ) -> Result<JoinMessage, IpcError> {
        let request = wire::encode_join(&JoinMessage::Request {
            host: host.to_string(),
            samplers,
        });
        let answer = self
            .ask("join", request, timeout)?
            .ok_or_else(|| IpcError {
                action: "join the run".into(),
                detail: format!(
                    "no answer from its head within {:.0} s",
                    timeout.as_secs_f64()
                ),
            })?;
        wire::decode_join(&answer).map_err(|e| IpcError {
            action: "join the run".into(),
            detail: format!("the head's answer: {e}"),
        })
    }

    /// Declares that `host` is alive for as long as the returned token is held (zenoh
    /// withdraws it when the session ends, also when the process is killed).
    pub fn alive_token(&self, host: &str) -> Result<zenoh::liveliness::LivelinessToken, IpcError> {
        self.session
            .liveliness()
            .declare_token(self.key(&format!("alive/{}", key_chunk(host))))
            .wait()
            .map_err(zerr("declare liveliness"))
    }

    /// The hosts whose bridges are alive now.
    pub fn alive_hosts(&self, timeout: Duration) -> Result<Vec<String>, IpcError> {
        let replies = self
            .session
            .liveliness()
            .get(self.key("alive/*"))
            .timeout(timeout)
            .wait()
            .map_err(zerr("ask liveliness"))?;
        let mut hosts = Vec::new();
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                if let Some(h) = sample.key_expr().as_str().rsplit('/').next() {
                    hosts.push(h.to_string());
                }
            }
        }
        Ok(hosts)
    }

    /// Ends the session.
    pub fn close(self) {
        let _ = self.session.close().wait();
    }
}

static AUTH_REFUSALS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Remote connections this process's zenoh refused for a wrong or missing user or password,
/// or a client certificate it does not trust.
pub fn auth_refusals() -> u64 {
    AUTH_REFUSALS.load(std::sync::atomic::Ordering::Relaxed)
}

/// A `tracing` layer that counts the connections zenoh refuses for their credentials.
///
/// zenoh says so only in its log: its acceptor logs the handshake's error ("Invalid user."
/// or "Invalid password.") at debug level and closes the link, and its TLS link logs a
/// client certificate it does not trust ("invalid peer certificate") as a warning. The
/// layer takes only those events of those two modules (its own filter), whatever the log
/// level; the tests of a wrong password and of a foreign certificate pin the wording, so a
/// zenoh that changed it fails there.
pub fn auth_refusal_layer<S>() -> impl tracing_subscriber::Layer<S>
where
    S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>,
{
    use tracing_subscriber::Layer;
    struct Count;
    struct Message(bool);
    impl tracing::field::Visit for Message {
        fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
            if field.name() == "message" {
                let text = format!("{value:?}");
                self.0 |= [
                    "Invalid user.",
                    "Invalid password.",
                    "invalid peer certificate",
                ]
                .iter()
                .any(|refusal| text.contains(refusal));
            }
        }
    }
    impl<S: tracing::Subscriber> Layer<S> for Count {
        fn on_event(
            &self,
            event: &tracing::Event<'_>,
            _: tracing_subscriber::layer::Context<'_, S>,
        ) {
            let mut m = Message(false);
            event.record(&mut m);
            if m.0 {
                AUTH_REFUSALS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
        }
    }
    let targets = tracing_subscriber::filter::Targets::new()
        .with_target(
            "zenoh_transport::unicast::establishment",
            tracing::Level::DEBUG,
        )
        .with_target("zenoh_link_tls::unicast", tracing::Level::WARN);
    Count.with_filter(targets)
}

/// Reads a user/password file for a remote: one `user:password` line.
pub fn read_user_password(path: &Path) -> Result<(String, String), IpcError> {
    let text = std::fs::read_to_string(path).map_err(|e| IpcError {
        action: format!("read {}", path.display()),
        detail: e.to_string(),
    })?;
    let line = text
        .lines()
        .find(|l| !l.trim().is_empty())
        .unwrap_or_default();
    match line.trim().split_once(':') {
        Some((u, p)) if !u.is_empty() && !p.is_empty() => Ok((u.to_string(), p.to_string())),
        _ => Err(IpcError {
            action: format!("read {}", path.display()),
            detail: "expected one line `user:password`".into(),
        }),
    }
}
