//! `--config FILE`: a TOML file of flags for any command (docs/OPERATIONS.md). Each top-level key
//! is a flag of the command it is given to — `deadline_ms = 20` is `--deadline-ms 20`, `spin =
//! true` is `--spin`, an array repeats the flag — and the flags are put where `--config`
//! stood, so flags after it on the command line override the file and flags before it are
//! overridden. Clap then parses the whole line as usual: an unknown key is an unknown flag,
//! refused with exit code 2. A table is a nested configuration, which `vigil router` takes
//! through `--set`: `[deadlines]` with `step_ns = 400` becomes `--set deadlines.step_ns=400`
//! (a command without `--set` refuses it as an unknown flag).

use std::ffi::OsString;

/// Why a config file could not be expanded into flags.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("--config needs a file")]
    NoFile,
    #[error("{path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Parse {
        path: String,
        source: toml::de::Error,
    },
    #[error("{path}: `{key}` is an array of tables; a config file holds flags (key = value) and tables of settings")]
    Table { path: String, key: String },
}

fn scalar(v: &toml::Value) -> Option<String> {
    match v {
        toml::Value::String(s) => Some(s.clone()),
        toml::Value::Integer(i) => Some(i.to_string()),
        toml::Value::Float(f) => Some(f.to_string()),
        toml::Value::Datetime(d) => Some(d.to_string()),
        _ => None,
    }
}

/// The flags `text` (the file at `path`) stands for.
pub fn flags(path: &str, text: &str) -> Result<Vec<OsString>, ConfigError> {
    let table: toml::Table = toml::from_str(text).map_err(|source| ConfigError::Parse {
        path: path.into(),
        source,
    })?;
    let mut out = Vec::new();
    for (key, value) in &table {
        if let toml::Value::Table(t) = value {
            settings(path, key, t, &mut out)?;
            continue;
        }
        let flag = format!("--{}", key.replace('_', "-"));
        let values: Vec<&toml::Value> = match value {
            toml::Value::Array(items) => items.iter().collect(),
            v => vec![v],
        };
        for v in values {
            match v {
                toml::Value::Boolean(true) => out.push(OsString::from(&flag)),
                // A flag that is off is what leaving it out says.
                toml::Value::Boolean(false) => {}
                toml::Value::Table(_) | toml::Value::Array(_) => {
                    return Err(ConfigError::Table {
                        path: path.into(),
                        key: key.clone(),
                    })
                }
                v => {
                    out.push(OsString::from(&flag));
                    out.push(OsString::from(scalar(v).unwrap_or_default()));
                }
            }
        }
    }
    Ok(out)
}

/// A table's settings as `--set path.key=value` (values in TOML syntax, so strings keep
/// their quotes), nested tables by dotted paths.
fn settings(
    path: &str,
    prefix: &str,
    table: &toml::Table,
    out: &mut Vec<OsString>,
) -> Result<(), ConfigError> {
    for (key, value) in table {
        let at = format!("{prefix}.{key}");
        match value {
            toml::Value::Table(t) => settings(path, &at, t, out)?,
            toml::Value::Array(items) if items.iter().any(toml::Value::is_table) => {
                return Err(ConfigError::Table {
                    path: path.into(),
                    key: at,
                })
            }
            v => {
                out.push(OsString::from("--set"));
                out.push(OsString::from(format!("{at}={v}")));
            }
        }
    }
    Ok(())
}

/// `args` with every `--config FILE` (or `--config=FILE`) followed by the file's flags.
pub fn expand(args: Vec<OsString>) -> Result<Vec<OsString>, ConfigError> {
    let mut out = Vec::with_capacity(args.len());
    let mut it = args.into_iter();
    while let Some(a) = it.next() {
        let text = a.to_string_lossy().into_owned();
        let path = if text == "--config" {
            out.push(a);
            let p = it.next().ok_or(ConfigError::NoFile)?;
            out.push(p.clone());
            p.to_string_lossy().into_owned()
        } else if let Some(p) = text.strip_prefix("--config=") {
            out.push(a.clone());
            p.to_string()
        } else {
            // Everything after `--` is positional.
            let end = text == "--";
            out.push(a);
            if end {
                out.extend(it);
                break;
            }
            continue;
        };
        let body = std::fs::read_to_string(&path).map_err(|source| ConfigError::Read {
            path: path.clone(),
            source,
        })?;
        out.extend(flags(&path, &body)?);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn strings(v: &[OsString]) -> Vec<String> {
        v.iter().map(|s| s.to_string_lossy().into_owned()).collect()
    }

    #[test]
    fn keys_become_flags_in_file_order() {
        let f = flags(
            "c.toml",
            "models = \"m\"\ndeadline_ms = 20\nspin = true\njson = false\nwait_for = [\"a\", \"b\"]\n",
        )
        .expect("flags");
        // toml's table is sorted by key.
        assert_eq!(
            strings(&f),
            [
                "--deadline-ms",
                "20",
                "--models",
                "m",
                "--spin",
                "--wait-for",
                "a",
                "--wait-for",
                "b"
            ]
        );
        assert_eq!(
            strings(&flags("c.toml", "[a]\nx = 1\ny = \"s\"\n[a.b]\nz = true\n").expect("flags")),
            // Sorted by key within a table: `b` before `x`.
            [
                "--set",
                "a.b.z=true",
                "--set",
                "a.x=1",
                "--set",
                "a.y=\"s\""
            ]
        );
        assert!(matches!(
            flags("c.toml", "[[router]]\nx = 1"),
            Err(ConfigError::Table { .. })
        ));
        assert!(matches!(
            flags("c.toml", "x = "),
            Err(ConfigError::Parse { .. })
        ));
    }
}
