//! Topic name resolution done by us, so that every name handed to ros2-client is absolute.
//!
//! ros2-client turns a relative name in namespace `/` into `rt//name`, which no ROS 2 node
//! matches; it also knows no `~`. Here: `~` and `~/x` expand to the node's fully qualified
//! name, relative names are prefixed with the namespace, and remap rules (whose both sides are
//! expanded the same way) replace a matching name; the first matching rule wins.

use super::args::Remap;
use anyhow::bail;

/// A node's identity for name resolution.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeId {
    /// Absolute namespace (`/` or `/a/b`).
    pub namespace: String,
    /// Base name.
    pub name: String,
}

impl NodeId {
    /// Validates the parts (the rules of ROS 2 names: tokens of `[A-Za-z_][A-Za-z0-9_]*`).
    pub fn new(namespace: &str, name: &str) -> anyhow::Result<Self> {
        if !valid_token(name) {
            bail!(
                "node name {name:?} is invalid: it must be letters, digits and _ and not start \
                 with a digit"
            );
        }
        let ns = if namespace.len() > 1 {
            namespace.trim_end_matches('/')
        } else {
            namespace
        };
        if !ns.starts_with('/') || (ns != "/" && !ns[1..].split('/').all(valid_token)) {
            bail!("namespace {namespace:?} is invalid: it must be / or /token[/token...]");
        }
        Ok(NodeId {
            namespace: ns.to_string(),
            name: name.to_string(),
        })
    }

    /// `/ns/name`.
    pub fn fully_qualified(&self) -> String {
        join(&self.namespace, &self.name)
    }

    /// Expands `name` to an absolute name without remapping.
    pub fn expand(&self, name: &str) -> anyhow::Result<String> {
        let full = if name == "~" {
            self.fully_qualified()
        } else if let Some(rest) = name.strip_prefix("~/") {
            join(&self.fully_qualified(), rest)
        } else if name.starts_with('/') {
            name.to_string()
        } else {
            join(&self.namespace, name)
        };
        if full.contains('{') || full.contains('}') {
            bail!("topic name {name:?}: {{}} substitutions are not supported");
        }
        if full == "/" || !full[1..].split('/').all(valid_token) {
            bail!(
                "topic name {name:?} (expanded {full:?}) is invalid: tokens must be letters, \
                 digits and _, not start with a digit, and be separated by single /"
            );
        }
        Ok(full)
    }

    /// Expands `name` and applies the first matching remap rule.
    pub fn resolve(&self, name: &str, remaps: &[Remap]) -> anyhow::Result<String> {
        let full = self.expand(name)?;
        for r in remaps {
            if r.node.as_deref().is_some_and(|n| n != self.name) {
                continue;
            }
            // A rule that does not expand is a user error worth reporting.
            let from = self
                .expand(&r.from)
                .map_err(|e| anyhow::anyhow!("remap rule {}:={}: {e}", r.from, r.to))?;
            if from == full {
                return self
                    .expand(&r.to)
                    .map_err(|e| anyhow::anyhow!("remap rule {}:={}: {e}", r.from, r.to));
            }
        }
        Ok(full)
    }
}

fn join(ns: &str, rest: &str) -> String {
    if ns == "/" {
        format!("/{rest}")
    } else {
        format!("{ns}/{rest}")
    }
}

fn valid_token(t: &str) -> bool {
    let mut c = t.chars();
    matches!(c.next(), Some(f) if f.is_ascii_alphabetic() || f == '_')
        && t.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
        && !t.contains("__")
}

/// The ros2-client name for an absolute name (always absolute, so never `rt//x`).
pub fn to_client_name(absolute: &str) -> anyhow::Result<ros2_client::Name> {
    let Some((ns, base)) = absolute.rsplit_once('/') else {
        bail!("topic name {absolute:?} is not absolute");
    };
    let ns = if ns.is_empty() { "/" } else { ns };
    ros2_client::Name::new(ns, base)
        .map_err(|e| anyhow::anyhow!("topic name {absolute:?} rejected by ros2-client: {e:?}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn r(from: &str, to: &str) -> Remap {
        Remap {
            node: None,
            from: from.into(),
            to: to.into(),
        }
    }

    #[test]
    fn expands_relative_private_and_absolute_names() {
        let root = NodeId::new("/", "dept3r").unwrap();
        assert_eq!(root.expand("image").unwrap(), "/image");
        assert_eq!(root.expand("~/points").unwrap(), "/dept3r/points");
        assert_eq!(root.expand("/tf").unwrap(), "/tf");
        let cam = NodeId::new("/cam0/", "recon").unwrap();
        assert_eq!(cam.namespace, "/cam0");
        assert_eq!(cam.expand("image").unwrap(), "/cam0/image");
        assert_eq!(
            cam.expand("image/compressed").unwrap(),
            "/cam0/image/compressed"
        );
        assert_eq!(cam.expand("~/points").unwrap(), "/cam0/recon/points");
        assert_eq!(cam.expand("~").unwrap(), "/cam0/recon");
        for bad in ["", "a//b", "1x", "a/", "~x", "{sub}/x", "a b"] {
            assert!(cam.expand(bad).is_err(), "{bad:?} accepted");
        }
        assert!(NodeId::new("/", "9lives").is_err());
        assert!(NodeId::new("cam", "x").is_err());
    }

    #[test]
    fn remaps_match_on_expanded_names() {
        let n = NodeId::new("/cam0", "recon").unwrap();
        let rules = vec![
            r("image", "/camera/image_raw"),
            r("~/points", "cloud"),
            r("/cam0/recon/depth", "/d"),
            Remap {
                node: Some("other".into()),
                from: "camera_info".into(),
                to: "/nope".into(),
            },
        ];
        assert_eq!(n.resolve("image", &rules).unwrap(), "/camera/image_raw");
        assert_eq!(n.resolve("~/points", &rules).unwrap(), "/cam0/cloud");
        assert_eq!(n.resolve("~/depth", &rules).unwrap(), "/d");
        assert_eq!(
            n.resolve("camera_info", &rules).unwrap(),
            "/cam0/camera_info"
        );
        assert_eq!(n.resolve("/tf", &rules).unwrap(), "/tf");
        let bad = vec![r("image", "a//b")];
        assert!(n
            .resolve("image", &bad)
            .unwrap_err()
            .to_string()
            .contains("a//b"));
    }

    #[test]
    fn client_names_never_have_a_double_slash() {
        let n = to_client_name("/points").unwrap();
        let node = ros2_client::NodeName::new("/", "dept3r").unwrap();
        assert_eq!(n.to_dds_name("rt", &node, ""), "rt/points");
        let n = to_client_name("/cam0/recon/points").unwrap();
        assert_eq!(n.to_dds_name("rt", &node, ""), "rt/cam0/recon/points");
        assert!(to_client_name("points").is_err());
    }
}
