//! A run's resolved configuration as TensorBoard hyperparameters (the hparams plugin), so
//! that `tensorboard --logdir runs` can filter and compare runs by any field of their
//! `config.toml` in its HParams tab, with every process's scalars as the session's metrics.
//!
//! The session lives in `tb/` itself, above the processes' folders (`tb/learner/`, …): the
//! plugin takes a scalar in a folder below a session's as that session's metric, grouped
//! by the subfolder. Its file is rewritten whole (atomically) when the run ends, adding the
//! session's end, and again without it on `--resume`; its name comes from the run's
//! creation, so a run has exactly one.

use super::metrics::host_name;
use super::tfevents::{self, EventWriter, HParamValue, SessionStatus};
use super::{write_atomic, RunDir};
use crate::{Error, Result};
use metastep_method::config::Config;
use std::collections::BTreeMap;

/// The configuration's fields by dotted name (`npg.batch_size`, `fqi.trees.n_trees`):
/// numbers and booleans as themselves, strings as strings, and arrays (a grid, a box) as
/// their TOML text, which the plugin can still filter by.
pub fn config_hparams(config: &Config) -> Result<BTreeMap<String, HParamValue>> {
    let value =
        toml::Value::try_from(config).map_err(|e| Error::config("config", e.to_string()))?;
    let mut out = BTreeMap::new();
    flatten("", &value, &mut out);
    Ok(out)
}

fn flatten(prefix: &str, value: &toml::Value, out: &mut BTreeMap<String, HParamValue>) {
    use toml::Value as V;
    let leaf = match value {
        V::Table(table) => {
            for (key, v) in table {
                let name = if prefix.is_empty() {
                    key.clone()
                } else {
                    format!("{prefix}.{key}")
                };
                flatten(&name, v, out);
            }
            return;
        }
        V::Integer(i) => HParamValue::Number(*i as f64),
        V::Float(x) => HParamValue::Number(*x),
        V::Boolean(b) => HParamValue::Bool(*b),
        V::String(s) => HParamValue::Text(s.clone()),
        V::Array(_) | V::Datetime(_) => HParamValue::Text(value.to_string()),
    };
    out.insert(prefix.to_string(), leaf);
}

/// Writes the run's hparams session: its start (the configuration, the run folder's name
/// as the session group, the run's creation time) and, for a run that ended, its end.
pub fn write_session(run: &RunDir, config: &Config, end: Option<SessionStatus>) -> Result<()> {
    let created = run.info()?.created_unix;
    let dir = run.root().join("tb");
    super::private_dir(&dir)?;
    let path = dir.join(tfevents::file_name(created, &host_name(), "hparams"));
    let name = run
        .root()
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let start = created as f64;
    let mut w = EventWriter::new(Vec::new(), start).map_err(Error::io(&path))?;
    let start_event = tfevents::session_start_event(start, &name, start, &config_hparams(config)?);
    w.event(&start_event).map_err(Error::io(&path))?;
    if let Some(status) = end {
        let now = super::unix_now();
        w.event(&tfevents::session_end_event(now, status, now))
            .map_err(Error::io(&path))?;
    }
    write_atomic(&path, &w.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;
    use metastep_method::env::EnvKind;

    #[test]
    fn every_field_of_the_config_is_a_hyperparameter_by_its_dotted_name() {
        let mut config = Config::for_env(EnvKind::Nav2d);
        config.npg.batch_size = 31;
        let hp = config_hparams(&config).unwrap();
        assert_eq!(hp["env"], HParamValue::Text("nav2d".into()));
        assert_eq!(hp["npg.batch_size"], HParamValue::Number(31.0));
        assert_eq!(hp["policy.sigma"], HParamValue::Number(config.policy.sigma));
        assert_eq!(
            hp["fqi.trees.n_trees"],
            HParamValue::Number(config.fqi.trees.n_trees as f64)
        );
        // A grid is one value, its TOML text.
        let HParamValue::Text(alphas) = &hp["eval.fixed_alphas"] else {
            panic!("{:?}", hp["eval.fixed_alphas"]);
        };
        assert!(alphas.starts_with('[') && alphas.ends_with(']'), "{alphas}");
        // Every leaf of config.toml and nothing else.
        let text = toml::to_string(&config).unwrap();
        let leaves = text
            .lines()
            .filter(|l| l.contains(" = ") && !l.starts_with('['))
            .count();
        assert_eq!(hp.len(), leaves, "{text}");
    }

    #[test]
    fn a_run_holds_one_session_that_its_end_completes_and_a_resume_reopens() {
        let base = std::env::temp_dir().join(format!("metastep-hparams-{}", std::process::id()));
        let config = Config::for_env(EnvKind::Minigolf);
        let run = RunDir::create(&base, "t", &config).unwrap();
        let files = || -> Vec<_> {
            std::fs::read_dir(run.root().join("tb"))
                .unwrap()
                .map(|e| e.unwrap().path())
                .collect()
        };
        let [file] = files().try_into().expect("one hparams file");
        let started = std::fs::read(&file).unwrap();
        let name = run.root().file_name().unwrap().to_str().unwrap();
        let created = run.info().unwrap().created_unix as f64;
        let start = tfevents::session_start_event(
            created,
            name,
            created,
            &config_hparams(&config).unwrap(),
        );
        let mut w = EventWriter::new(Vec::new(), created).unwrap();
        w.event(&start).unwrap();
        assert_eq!(started, w.into_inner());
        write_session(&run, &config, Some(SessionStatus::Success)).unwrap();
        let ended = std::fs::read(&file).unwrap();
        assert!(ended.len() > started.len() && ended.starts_with(&started));
        let end = &ended[started.len()..];
        // The end record's SessionEndInfo: status 1 (success).
        let tag = b"_hparams_/session_end_info";
        assert!(end.windows(tag.len()).any(|w| w == tag));
        write_session(&run, &config, None).unwrap();
        assert_eq!(std::fs::read(&file).unwrap(), started);
        assert_eq!(files().len(), 1);
        std::fs::remove_dir_all(&base).unwrap();
    }
}
