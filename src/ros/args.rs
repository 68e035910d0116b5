//! `--ros-args` parsing, as `ros2 run` and launch files pass them (ros2-client parses none).
//!
//! Supported: `-r`/`--remap [node:]from:=to` (including `__node`/`__name` and `__ns`),
//! `-p`/`--param name:=value` (YAML-typed), `--params-file FILE`, `--log-level [name:=]LEVEL`.
//! Accepted and ignored with a warning: `-e`/`--enclave`, `--log-config-file`,
//! `--log-file-name`, `--disable-rosout-logs`, `--disable-stdout-logs`,
//! `--disable-external-lib-logs`, `--enable-*` log flags. ROS arguments run from `--ros-args`
//! to a bare `--` (or the end); everything else is left for the program.

use anyhow::{anyhow, bail};
use std::path::PathBuf;

/// One `-r` rule. `node` limits it to the node of that name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Remap {
    pub node: Option<String>,
    pub from: String,
    pub to: String,
}

/// The ROS part of a command line.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RosArgs {
    /// Topic remapping rules, in command-line order (the first matching rule wins, as in rcl).
    pub remaps: Vec<Remap>,
    /// `__node:=` / `__name:=` rules (node-targeted ones included; see [`RosArgs::node_name`]).
    pub node_names: Vec<(Option<String>, String)>,
    /// `__ns:=` rules.
    pub namespaces: Vec<(Option<String>, String)>,
    /// `-p` values, in order, as YAML values.
    pub params: Vec<(String, serde_yaml::Value)>,
    /// `--params-file` paths, in order.
    pub params_files: Vec<PathBuf>,
    /// `--log-level`: the level for this program (a `logger:=level` form names one logger).
    pub log_level: Option<String>,
    /// Options we accept but do not implement, for one warning each.
    pub ignored: Vec<String>,
}

/// Splits `argv` (without the program name) into the program's own arguments and the ROS ones.
pub fn split(argv: &[String]) -> anyhow::Result<(Vec<String>, RosArgs)> {
    let mut user = Vec::new();
    let mut ros = RosArgs::default();
    let mut in_ros = false;
    let mut it = argv.iter().peekable();
    while let Some(a) = it.next() {
        if a == "--ros-args" {
            in_ros = true;
            continue;
        }
        if !in_ros {
            user.push(a.clone());
            continue;
        }
        if a == "--" {
            in_ros = false;
            continue;
        }
        let mut value = |opt: &str| -> anyhow::Result<String> {
            it.next()
                .cloned()
                .ok_or_else(|| anyhow!("--ros-args option {opt} needs a value"))
        };
        match a.as_str() {
            "-r" | "--remap" => {
                let v = value(a)?;
                ros.add_remap(&v)?;
            }
            "-p" | "--param" => {
                let v = value(a)?;
                let (name, val) = v.split_once(":=").ok_or_else(|| {
                    anyhow!("--ros-args parameter {v:?} is not of the form name:=value")
                })?;
                if name.is_empty() {
                    bail!("--ros-args parameter {v:?} has an empty name");
                }
                let yaml: serde_yaml::Value = if val.is_empty() {
                    serde_yaml::Value::String(String::new())
                } else {
                    serde_yaml::from_str(val).map_err(|e| {
                        anyhow!("--ros-args parameter {name}: value {val:?} is not YAML: {e}")
                    })?
                };
                ros.params.push((name.to_string(), yaml));
            }
            "--params-file" => ros.params_files.push(PathBuf::from(value(a)?)),
            "--log-level" => {
                let v = value(a)?;
                // `logger:=level` sets one logger; ours is the only one we have.
                let level = v.rsplit_once(":=").map(|(_, l)| l).unwrap_or(&v);
                ros.log_level = Some(parse_level(level)?.to_string());
            }
            "-e" | "--enclave" | "--log-config-file" | "--log-file-name" => {
                let v = value(a)?;
                ros.ignored.push(format!("{a} {v}"));
            }
            s if s.starts_with("--disable-") || s.starts_with("--enable-") => {
                ros.ignored.push(s.to_string())
            }
            other => bail!(
                "unknown --ros-args option {other:?} (supported: -r/--remap, -p/--param, \
                 --params-file, --log-level, -e/--enclave, log flags; end ROS arguments with --)"
            ),
        }
    }
    Ok((user, ros))
}

/// Maps a ROS log level to a `tracing` filter level.
pub fn parse_level(level: &str) -> anyhow::Result<&'static str> {
    Ok(match level.to_ascii_lowercase().as_str() {
        "debug" => "debug",
        "info" => "info",
        "warn" | "warning" => "warn",
        "error" | "fatal" => "error",
        "unset" => "info",
        _ => bail!("unknown --log-level {level:?} (debug, info, warn, error, fatal)"),
    })
}

impl RosArgs {
    fn add_remap(&mut self, rule: &str) -> anyhow::Result<()> {
        let (lhs, to) = rule
            .split_once(":=")
            .ok_or_else(|| anyhow!("remap rule {rule:?} is not of the form from:=to"))?;
        // `node:from` targets one node; a `~` or `/` start means no node prefix.
        let (node, from) = match lhs.split_once(':') {
            Some((n, f)) if !n.is_empty() && !n.starts_with(['/', '~']) => (Some(n.to_string()), f),
            _ => (None, lhs),
        };
        if from.is_empty() || to.is_empty() {
            bail!("remap rule {rule:?} has an empty side");
        }
        match from {
            "__node" | "__name" => self.node_names.push((node, to.to_string())),
            "__ns" => self.namespaces.push((node, to.to_string())),
            f if f.starts_with("__") => bail!("unsupported remap rule {rule:?}"),
            _ => self.remaps.push(Remap {
                node,
                from: from.to_string(),
                to: to.to_string(),
            }),
        }
        Ok(())
    }

    /// The node name after `__node` rules (a rule targeted at another node is skipped).
    pub fn node_name(&self, default: &str) -> String {
        self.node_names
            .iter()
            .find(|(n, _)| n.as_deref().is_none_or(|n| n == default))
            .map(|(_, v)| v.clone())
            .unwrap_or_else(|| default.to_string())
    }

    /// The namespace after `__ns` rules; relative values are made absolute.
    pub fn namespace(&self, node: &str, default: &str) -> String {
        let ns = self
            .namespaces
            .iter()
            .find(|(n, _)| n.as_deref().is_none_or(|n| n == node))
            .map(|(_, v)| v.clone())
            .unwrap_or_else(|| default.to_string());
        if ns.starts_with('/') {
            ns
        } else {
            format!("/{ns}")
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(s: &[&str]) -> Vec<String> {
        s.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn splits_at_ros_args_and_double_dash() {
        let (user, ros) = split(&v(&[
            "--foo",
            "--ros-args",
            "-r",
            "__node:=recon",
            "-r",
            "__ns:=cam0",
            "-r",
            "image:=/camera/image_raw",
            "--remap",
            "other:camera_info:=/x",
            "-p",
            "window_size:=8",
            "--param",
            "world_frame:=map",
            "-p",
            "tags:=[a, b]",
            "--params-file",
            "/tmp/p.yaml",
            "--log-level",
            "DEBUG",
            "--",
            "bar",
        ]))
        .unwrap();
        assert_eq!(user, v(&["--foo", "bar"]));
        assert_eq!(ros.node_name("dept3r"), "recon");
        assert_eq!(ros.namespace("recon", "/"), "/cam0");
        assert_eq!(
            ros.remaps,
            vec![
                Remap {
                    node: None,
                    from: "image".into(),
                    to: "/camera/image_raw".into()
                },
                Remap {
                    node: Some("other".into()),
                    from: "camera_info".into(),
                    to: "/x".into()
                }
            ]
        );
        assert_eq!(ros.params[0].0, "window_size");
        assert_eq!(ros.params[0].1, serde_yaml::Value::Number(8.into()));
        assert_eq!(ros.params[1].1, serde_yaml::Value::String("map".into()));
        assert!(ros.params[2].1.is_sequence());
        assert_eq!(ros.params_files, vec![PathBuf::from("/tmp/p.yaml")]);
        assert_eq!(ros.log_level.as_deref(), Some("debug"));
    }

    #[test]
    fn node_targeted_name_rules() {
        let (_, ros) = split(&v(&["--ros-args", "-r", "other:__node:=x"])).unwrap();
        assert_eq!(ros.node_name("dept3r"), "dept3r");
        let (_, ros) = split(&v(&["--ros-args", "-r", "dept3r:__node:=x"])).unwrap();
        assert_eq!(ros.node_name("dept3r"), "x");
        assert_eq!(ros.namespace("x", "/"), "/");
    }

    #[test]
    fn bad_arguments_name_the_offender() {
        let e = split(&v(&["--ros-args", "-r", "nothing"])).unwrap_err();
        assert!(e.to_string().contains("\"nothing\""), "{e}");
        let e = split(&v(&["--ros-args", "--bogus"])).unwrap_err();
        assert!(e.to_string().contains("--bogus"), "{e}");
        let e = split(&v(&["--ros-args", "-p"])).unwrap_err();
        assert!(e.to_string().contains("-p needs a value"), "{e}");
        let e = split(&v(&["--ros-args", "-p", "x=1"])).unwrap_err();
        assert!(e.to_string().contains("x=1"), "{e}");
        let e = split(&v(&["--ros-args", "--log-level", "loud"])).unwrap_err();
        assert!(e.to_string().contains("loud"), "{e}");
        // Without --ros-args everything is the program's.
        let (user, ros) = split(&v(&["-r", "a:=b"])).unwrap();
        assert_eq!(user.len(), 2);
        assert!(ros.remaps.is_empty());
    }
}
