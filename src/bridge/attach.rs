//! `metastep attach --connect`: samplers on this host for a job running on another.

use super::{save_model, ConnectArgs, RemoteAttachArgs};
use crate::children::{self, OwnSampler, Proc};
use anyhow::bail;
use metastep_common::ipc::remote::{self, Link};
use metastep_common::ipc::{self, Bus};
use metastep_common::run::{RunDir, Who};
use metastep_common::wire::{self, JoinMessage};
use std::time::Duration;

/// Joins the run behind `link_args`, runs `samplers` samplers in a mirror folder with a
/// bridge beside them (restarted if it dies), and cleans this host's shared memory at the
/// end.
pub fn attach_remote(
    args: &RemoteAttachArgs,
    link_args: &ConnectArgs,
    samplers: usize,
    meta_episodes: Option<u64>,
) -> anyhow::Result<()> {
    let host = remote::key_chunk(&args.host.clone().unwrap_or_else(host_name));
    let link = Link::connect(
        link_args.endpoint()?,
        &link_args.credentials()?,
        args.run_id.as_deref(),
    )?;
    let run_id = link.run_id().to_string();
    let (config_toml, ids, resume) =
        match link.join(&host, samplers as u32, Duration::from_secs(10))? {
            JoinMessage::Accepted {
                config_toml,
                sampler_ids,
                resume,
                ..
            } => (config_toml, sampler_ids, resume),
            JoinMessage::Refused { reason } => bail!("the head refused the join: {reason}"),
            JoinMessage::Request { .. } => bail!("the head answered a join with a join"),
        };
    let resumed: Vec<u32> = resume.iter().map(|(id, _)| *id).collect();
    eprintln!("metastep attach: joined run {run_id} as {host} with samplers {ids:?} (resuming {resumed:?})");
    let local_id = format!("{run_id}r{:x}", std::process::id());
    let root = metastep_common::run::unused_path(&args.workdir, &format!("{run_id}__{host}"));
    metastep_common::run::private_dir(&args.workdir)?;
    let mirror = RunDir::create_mirror(&root, &local_id, &config_toml)?;
    // A resumed sampler continues its counts from its last stats on the head.
    for (id, last) in &resume {
        if !last.is_empty() {
            metastep_common::run::write_atomic(
                &mirror.stats_path(Who::Sampler(*id)),
                last.as_bytes(),
            )?;
        }
    }
    // A late joiner acts with the newest model from its start, as a local one does.
    if let Some(bytes) = link.ask("model", Vec::new(), Duration::from_secs(10))? {
        save_model(&mirror, &bytes)?;
    }
    link.close();
    let config = mirror.config()?;
    ipc::check_shm_space(samplers, wire::max_tuple_bytes(config.meta_state_dim()))?;
    let bus = Bus::join(mirror.run_id(), "attach")?;
    let services = bus.create_services()?;
    let result = supervise_remote(
        &mirror,
        &run_id,
        &host,
        &ids,
        &resumed,
        link_args,
        meta_episodes,
    );
    drop(services);
    drop(bus);
    let removed = ipc::remove_run_files(mirror.run_id());
    tracing::debug!(removed, "this host's shared memory of the run removed");
    result
}

pub(super) fn supervise_remote(
    mirror: &RunDir,
    run_id: &str,
    host: &str,
    ids: &[u32],
    resumed: &[u32],
    link_args: &ConnectArgs,
    meta_episodes: Option<u64>,
) -> anyhow::Result<()> {
    let config = mirror.config()?;
    let ids_s = ids.iter().map(u32::to_string).collect::<Vec<_>>().join(",");
    let mut bridge_args: Vec<std::ffi::OsString> = vec![
        "bridge".into(),
        "--run".into(),
        mirror.root().as_os_str().into(),
        "--head-run-id".into(),
        run_id.into(),
        "--host".into(),
        host.into(),
        "--ids".into(),
        ids_s.into(),
    ];
    bridge_args.extend(link_args.to_args());
    let spawn_bridge = || -> anyhow::Result<Proc> {
        let args: Vec<&std::ffi::OsStr> = bridge_args.iter().map(|a| a.as_os_str()).collect();
        let p = Proc::spawn("bridge", &args, &mirror.log_path("bridge"))?;
        metastep_common::run::write_atomic(
            &mirror.root().join("bridge.pid"),
            p.pid().to_string().as_bytes(),
        )?;
        Ok(p)
    };
    let mut bridge = spawn_bridge()?;
    let mut samplers = ids
        .iter()
        .map(|&id| match resumed.contains(&id) {
            true => OwnSampler::resume_for(mirror, id, meta_episodes),
            false => OwnSampler::start(mirror, id, meta_episodes),
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut bridge_restarts = 0u32;
    while !samplers.iter_mut().all(|p| p.proc.poll().is_some()) {
        if ipc::termination_requested() {
            return Err(metastep_common::Error::Stopped.into());
        }
        for p in &mut samplers {
            p.restart_if_crashed(mirror, config.run.sampler_restarts)?;
        }
        if let Some(status) = bridge.poll() {
            if bridge_restarts >= children::MAX_RESTARTS {
                bail!(
                    "the bridge ended ({}) and was restarted {bridge_restarts} times; see {}",
                    children::describe(status),
                    mirror.log_path("bridge").display()
                );
            }
            tracing::warn!(status = %children::describe(status), "restarting the bridge");
            bridge_restarts += 1;
            bridge = spawn_bridge()?;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    // The bridge forwards the samplers' last stats as it stops.
    bridge.terminate();
    bridge.wait_or_kill(Duration::from_secs(10));
    children::check_samplers_ended_well(&mut samplers)
}

pub(super) fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_else(|_| "remote".into())
}
