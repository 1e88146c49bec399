//! The command-line flags of the bridge: the head's (`run --listen`), how a remote reaches
//! the head (`attach --connect`, `bridge`), and the remote half's own.

use anyhow::{bail, Context};
use clap::Args;
use metastep_common::ipc::remote::{self, Credentials};
use std::path::PathBuf;

/// The zenoh flags of the head: `metastep run --listen`.
#[derive(Debug, Clone, Args, Default)]
pub struct ListenArgs {
    /// Let samplers on other hosts join this run through a zenoh endpoint, e.g.
    /// `tcp/0.0.0.0:7447` (anything beyond loopback needs `--credentials` or TLS).
    #[arg(long)]
    pub listen: Option<String>,
    /// A zenoh user/password dictionary, `user:password` per line: remotes must present
    /// one of its pairs.
    #[arg(long, requires = "listen")]
    pub credentials: Option<PathBuf>,
    /// A zenoh configuration file laid under ours (TLS certificates, say).
    #[arg(long, requires = "listen")]
    pub zenoh_config: Option<PathBuf>,
    /// Do not end the sampling phase before this many remote samplers have joined.
    #[arg(long, default_value_t = 0, requires = "listen")]
    pub wait_for_remote: usize,
}

impl ListenArgs {
    /// Whether the job listens for remote samplers.
    pub fn listens(&self) -> bool {
        self.listen.is_some()
    }

    /// Remote samplers the sampling phase waits for.
    pub fn wait_for_remote(&self) -> usize {
        self.wait_for_remote
    }

    /// Refuses, before anything is made, a listen the run could not honour: an
    /// experiment's (its runs are one after another), or one beyond loopback without
    /// authentication.
    pub fn check(&self, experiment: bool) -> anyhow::Result<()> {
        let Some(endpoint) = &self.listen else {
            return Ok(());
        };
        if experiment {
            bail!("--listen applies to a single run, not to an experiment (--preset, --seeds)");
        }
        remote::check_listen_is_authenticated(endpoint, &self.credentials())?;
        Ok(())
    }

    pub(super) fn credentials(&self) -> Credentials {
        Credentials {
            dictionary: self.credentials.clone(),
            user: None,
            zenoh_config: self.zenoh_config.clone(),
        }
    }
}

/// How a remote reaches the head: the flags `attach --connect` and `bridge` share.
#[derive(Debug, Clone, Args)]
pub struct ConnectArgs {
    /// Join the job whose head listens at this zenoh endpoint (`metastep run --listen`),
    /// e.g. `tcp/head.example:7447`, instead of one in a local folder.
    #[arg(long)]
    pub connect: Option<String>,
    /// A file with one line `user:password`, presented to the head.
    #[arg(long)]
    pub user_file: Option<PathBuf>,
    /// A zenoh configuration file laid under ours (TLS certificates, say).
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
}

impl ConnectArgs {
    pub(super) fn endpoint(&self) -> anyhow::Result<&str> {
        self.connect
            .as_deref()
            .context("--connect ENDPOINT is needed")
    }

    pub(super) fn credentials(&self) -> anyhow::Result<Credentials> {
        Ok(Credentials {
            dictionary: None,
            user: self
                .user_file
                .as_deref()
                .map(remote::read_user_password)
                .transpose()?,
            zenoh_config: self.zenoh_config.clone(),
        })
    }

    pub(super) fn to_args(&self) -> Vec<std::ffi::OsString> {
        let mut out: Vec<std::ffi::OsString> = Vec::new();
        if let Some(e) = &self.connect {
            out.extend(["--connect".into(), e.into()]);
        }
        if let Some(f) = &self.user_file {
            out.extend(["--user-file".into(), f.clone().into_os_string()]);
        }
        if let Some(f) = &self.zenoh_config {
            out.extend(["--zenoh-config".into(), f.clone().into_os_string()]);
        }
        out
    }
}

/// `metastep bridge`: the remote half, for the mirror folder `attach --connect` made.
#[derive(Debug, Clone, Args)]
pub struct BridgeArgs {
    /// The mirror run folder.
    #[arg(long)]
    pub run: PathBuf,
    /// The run id on the head (the keys' prefix).
    #[arg(long)]
    pub head_run_id: String,
    /// This host's name, as it joined.
    #[arg(long)]
    pub host: String,
    /// The sampler ids this host holds.
    #[arg(long, value_delimiter = ',')]
    pub ids: Vec<u32>,
    #[command(flatten)]
    pub link: ConnectArgs,
}

/// `metastep attach --connect`: samplers on this host for a job running on another.
#[derive(Debug, Clone, Args)]
pub struct RemoteAttachArgs {
    /// Where the mirror of the run is made (models, samplers' stats and logs).
    #[arg(long, default_value = "remote-runs")]
    pub workdir: PathBuf,
    /// This host's name, as the head records it (default: the machine's host name).
    #[arg(long)]
    pub host: Option<String>,
    /// The run to join, when the endpoint serves more than one.
    #[arg(long)]
    pub run_id: Option<String>,
}
