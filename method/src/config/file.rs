//! Configuration files and presets: TOML tables laid over the environment's defaults, and
//! errors that name the file and the line of a bad field.

use super::Config;
use crate::registry;
use crate::{Error, Result};
use std::path::{Path, PathBuf};

/// The built-in presets: name and TOML text (partial configurations laid over the
/// environment's defaults; each file says why it chose what the thesis leaves open).
pub const PRESETS: [(&str, &str); 3] = [
    (
        "thesis-nav2d",
        include_str!("../../presets/thesis-nav2d.toml"),
    ),
    (
        "thesis-minigolf",
        include_str!("../../presets/thesis-minigolf.toml"),
    ),
    (
        "thesis-cartpole",
        include_str!("../../presets/thesis-cartpole.toml"),
    ),
];

/// Lays `over` onto `base`, table by table: how a preset, then a config file, refine the
/// environment's defaults.
pub(super) fn merge_tables(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge_tables(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// A configuration file a user wrote: its table, and its text to find a field's line in.
#[derive(Debug, Clone)]
pub struct ConfigFile {
    /// Where it was read from.
    pub path: PathBuf,
    text: String,
    pub(super) table: toml::Table,
}

impl ConfigFile {
    /// Reads and parses `path`: an error names the file (and the line of a TOML error).
    pub fn read(path: &Path) -> Result<ConfigFile> {
        let text = std::fs::read_to_string(path).map_err(Error::io(path))?;
        // A TOML error is a configuration error too (exit code 2), named by file and line.
        let table = toml::from_str(&text).map_err(|e: toml::de::Error| {
            let line = e.span().map_or(0, |s| {
                text[..s.start.min(text.len())].lines().count().max(1)
            });
            Error::config(
                path.display().to_string(),
                format!("line {line}: {}", e.message()),
            )
        })?;
        Ok(ConfigFile {
            path: path.to_path_buf(),
            text,
            table,
        })
    }

    /// The registered environment the file names, if it names one.
    pub fn env(&self) -> Result<Option<String>> {
        match self.table.get("env") {
            None => Ok(None),
            Some(v) => {
                let name = v
                    .as_str()
                    .ok_or_else(|| self.locate(Error::config("env", "must be a string")))?;
                registry::lookup(name).map_err(|e| self.locate(e))?;
                Ok(Some(name.to_string()))
            }
        }
    }

    /// The line that sets the dotted `field` (`npg.batch_size`: the key `batch_size` under
    /// `[npg]`), if the file sets it.
    pub fn line_of(&self, field: &str) -> Option<usize> {
        let (section, key) = field.rsplit_once('.').unwrap_or(("", field));
        let mut current = String::new();
        for (n, line) in self.text.lines().enumerate() {
            let line = line.split('#').next().unwrap_or("").trim();
            if let Some(header) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
                current = header.trim().to_string();
            } else if current == section
                && line
                    .split_once('=')
                    .is_some_and(|(k, _)| k.trim().trim_matches('"') == key)
            {
                return Some(n + 1);
            }
        }
        None
    }

    /// A config error about a field this file sets, with the file and the line added.
    pub fn locate(&self, error: Error) -> Error {
        match error {
            Error::Config { field, message } => match self.line_of(&field) {
                Some(line) => {
                    let message = message.replace(&format!(" (in {})", self.path.display()), "");
                    let at = format!("{}, line {line}", self.path.display());
                    Error::config(field, format!("{message} (set in {at})"))
                }
                None => Error::Config { field, message },
            },
            other => other,
        }
    }
}

/// The configuration of preset `name`: its TOML laid over the defaults of its environment.
pub fn preset_config(name: &str) -> Result<Config> {
    let over: toml::Table = toml::from_str(preset(name)?)
        .map_err(|e| Error::config(format!("preset {name}"), e.to_string()))?;
    let env = over
        .get("env")
        .and_then(|v| v.as_str())
        .ok_or_else(|| Error::config(format!("preset {name}"), "names no env"))?;
    let config = Config::for_registered(env)?.layered(over, &format!("preset {name}"))?;
    config.validate()?;
    Ok(config)
}

/// The TOML text of preset `name`, or an error listing the presets.
pub fn preset(name: &str) -> Result<&'static str> {
    PRESETS
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, text)| *text)
        .ok_or_else(|| {
            let names: Vec<&str> = PRESETS.iter().map(|(n, _)| *n).collect();
            Error::config(
                "--preset",
                format!("must be one of {}, got `{name}`", names.join(", ")),
            )
        })
}
