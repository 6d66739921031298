//! Setting config fields by their dotted paths (`train.lr`): the one way the command
//! line changes a config, used by `imitate run`'s overrides (`--set FIELD=VALUE`, and
//! `--actors`, `--seed`, ... which name a field each) and by `imitate sweep --set`. A value
//! is TOML (a bare word is a string), and the result goes through the same
//! deserialisation and checks as a file: an unknown field, a wrong type or a bad value is
//! refused with the field named.

use std::path::Path;

use crate::{Config, ConfigError};

/// A command-line value as TOML: `3e-4`, `[64, 64]`, `true`, `"a,b"`; anything that does
/// not parse as TOML (a bare word such as `gaussian`) is that string.
pub fn parse_value(raw: &str) -> toml::Value {
    match format!("v = {raw}").parse::<toml::Table>() {
        Ok(mut t) => t
            .remove("v")
            .unwrap_or_else(|| toml::Value::String(raw.to_owned())),
        Err(_) => toml::Value::String(raw.to_owned()),
    }
}

/// `FIELD=VALUE` split, the field checked to be a dotted path.
pub fn parse_assignment(arg: &str) -> Result<(String, toml::Value), String> {
    let Some((field, raw)) = arg.split_once('=') else {
        return Err(format!("`{arg}`: expected FIELD=VALUE, e.g. train.lr=3e-4"));
    };
    let field = field.trim();
    if field.is_empty() || field.split('.').any(str::is_empty) {
        return Err(format!(
            "`{arg}`: `{field}` is not a dotted config field such as train.lr"
        ));
    }
    let raw = raw.trim();
    if raw.is_empty() {
        return Err(format!("`{arg}`: an empty value"));
    }
    Ok((field.to_owned(), parse_value(raw)))
}

impl Config {
    /// This config with each `(field, value)` set, checked once after all of them as a
    /// config file is (`path` names the file in messages).
    pub fn with_fields(
        &self,
        fields: &[(&str, toml::Value)],
        path: &Path,
    ) -> Result<Config, ConfigError> {
        if fields.is_empty() {
            return Ok(self.clone());
        }
        let parse = |message: String| ConfigError::Parse {
            path: path.to_owned(),
            message,
        };
        let mut table = toml::Table::try_from(self).map_err(|e| parse(e.to_string()))?;
        // Naming the env anew replaces it (and a URDF robot's task and end effector): one
        // of env.id, env.gymnasium, env.factory, env.urdf; another end effector gives the
        // URDF env another id.
        let which = ["env.id", "env.gymnasium", "env.factory", "env.urdf"];
        if let Some(toml::Value::Table(env)) = table.get_mut("env") {
            if fields.iter().any(|(f, _)| which.contains(f)) {
                for key in ["id", "gymnasium", "factory", "urdf", "task", "end_effector"] {
                    env.remove(key);
                }
            } else if fields.iter().any(|(f, _)| *f == "env.end_effector") {
                env.remove("id");
            }
        }
        for (field, value) in fields {
            set(&mut table, field, value.clone()).map_err(parse)?;
        }
        Config::parse(&table.to_string(), path).map_err(|e| match e {
            // serde's message (the last line of toml's) says what is wrong: an unknown
            // field with the fields that exist, or the type it expected.
            ConfigError::Parse { path, message } => {
                let why = message
                    .lines()
                    .rev()
                    .find(|l| !l.trim().is_empty())
                    .unwrap_or(&message)
                    .trim()
                    .to_owned();
                ConfigError::Parse { path, message: why }
            }
            other => other,
        })
    }
}

impl ConfigError {
    /// What is wrong, in one line without the file's name (for a message that names the
    /// command-line flag instead).
    pub fn reason(&self) -> String {
        match self {
            ConfigError::Read { source, .. } => source.to_string(),
            ConfigError::Parse { message, .. } => message.clone(),
            ConfigError::Invalid { field, message, .. } => format!("{field}: {message}"),
        }
    }
}

/// Sets `field` (dotted) in `table`, creating the sections on its way.
fn set(table: &mut toml::Table, field: &str, value: toml::Value) -> Result<(), String> {
    let mut keys: Vec<&str> = field.split('.').collect();
    let last = keys.pop().unwrap_or_default();
    let mut t = table;
    for k in keys {
        let entry = t
            .entry(k.to_owned())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        t = match entry {
            toml::Value::Table(t) => t,
            _ => return Err(format!("{field}: `{k}` is a value, not a section")),
        };
    }
    t.insert(last.to_owned(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn base() -> Config {
        Config::parse("[env]\nid = \"reacher\"\n", Path::new("t.toml")).unwrap()
    }

    #[test]
    fn fields_are_set_by_path_and_checked_as_a_file() {
        let p = Path::new("t.toml");
        let c = base()
            .with_fields(
                &[
                    ("train.lr", parse_value("3e-4")),
                    ("policy.hidden", parse_value("[8, 8]")),
                    ("policy.kind", parse_value("deterministic")),
                    ("run.actors", parse_value("3")),
                ],
                p,
            )
            .unwrap();
        assert_eq!(c.train.lr, 3e-4);
        assert_eq!(c.policy.hidden, vec![8, 8]);
        assert_eq!(c.policy.kind, crate::PolicyKind::Deterministic);
        assert_eq!(c.run.actors, 3);
        let unknown = base()
            .with_fields(&[("train.lrr", parse_value("1"))], p)
            .unwrap_err()
            .to_string();
        assert!(unknown.contains("unknown field `lrr`"), "{unknown}");
        let typed = base()
            .with_fields(&[("train.lr", parse_value("fast"))], p)
            .unwrap_err()
            .to_string();
        assert!(typed.contains("invalid type"), "{typed}");
        let checked = base()
            .with_fields(&[("run.actors", parse_value("0"))], p)
            .unwrap_err()
            .reason();
        assert!(checked.starts_with("run.actors: "), "{checked}");
        let section = base()
            .with_fields(&[("train.lr.x", parse_value("1"))], p)
            .unwrap_err()
            .to_string();
        assert!(section.contains("is a value, not a section"), "{section}");
    }

    #[test]
    fn assignments_need_a_dotted_field_and_a_value() {
        assert_eq!(
            parse_assignment("train.lr=1e-3").unwrap(),
            ("train.lr".to_owned(), toml::Value::Float(1e-3))
        );
        for bad in ["train.lr", "=3", "train..lr=1", "train.lr="] {
            assert!(parse_assignment(bad).is_err(), "{bad}");
        }
    }
}
