//! The bridge in a build without the feature `remote`: the same names as the real one, with
//! its flags hidden, each saying how to get the feature when given.

use super::needs_remote_feature;
use clap::Args;
use metastep_common::run::RunDir;

/// `metastep run --listen`, which this build cannot do.
#[derive(Debug, Clone, Args, Default)]
pub struct ListenArgs {
    /// Only to say how to get the feature.
    #[arg(long, hide = true)]
    pub listen: Option<String>,
}

impl ListenArgs {
    /// Refuses `--listen`: this build has no bridge.
    pub fn check(&self, _experiment: bool) -> anyhow::Result<()> {
        match &self.listen {
            Some(_) => Err(needs_remote_feature("--listen")),
            None => Ok(()),
        }
    }

    /// Never: this build has no bridge.
    pub fn listens(&self) -> bool {
        false
    }

    /// No remote samplers to wait for.
    pub fn wait_for_remote(&self) -> usize {
        0
    }
}

/// No head bridge can exist in this build.
pub enum HeadBridge {}

impl HeadBridge {
    /// Refuses: this build has no bridge.
    pub fn start(_: &RunDir, _: &ListenArgs) -> anyhow::Result<HeadBridge> {
        Err(needs_remote_feature("--listen"))
    }
}

/// `metastep attach --connect`, which this build cannot do.
#[derive(Debug, Clone, Args)]
pub struct ConnectArgs {
    /// Only to say how to get the feature.
    #[arg(long, hide = true)]
    pub connect: Option<String>,
}

/// The remote attach's own flags: none in this build.
#[derive(Debug, Clone, Args)]
pub struct RemoteAttachArgs {}

/// Refuses `--connect`: this build has no bridge.
pub fn attach_remote(
    _: &RemoteAttachArgs,
    _: &ConnectArgs,
    _: usize,
    _: Option<u64>,
) -> anyhow::Result<()> {
    Err(needs_remote_feature("--connect"))
}

/// `metastep bridge`, which this build cannot be.
#[derive(Debug, Clone, Args)]
pub struct BridgeArgs {}

/// Refuses: this build has no bridge.
pub fn bridge(_: BridgeArgs) -> anyhow::Result<()> {
    Err(needs_remote_feature("metastep bridge"))
}
