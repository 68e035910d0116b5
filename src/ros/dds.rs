//! The DDS participant, configured from the ROS environment variables that ros2-client and
//! RustDDS ignore.
//!
//! - `ROS_DOMAIN_ID` (0–232; above 101 a warning, as ROS documents 0–101 as safe on Linux).
//! - `ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST` or `ROS_LOCALHOST_ONLY=1`: only 127.0.0.1 is
//!   used (unicast discovery through the well-known localhost ports; no multicast unless `lo`
//!   has the MULTICAST flag). `OFF`: 127.0.0.1 and no localhost peers, i.e. nobody is found.
//!   `SUBNET`, `SYSTEM_DEFAULT` or unset: the default (all interfaces, multicast).
//! - `ROS_STATIC_PEERS`, `ROS_SECURITY_ENABLE=true`: not supported by RustDDS; a warning.

use anyhow::bail;
use ros2_client::dds::rustdds::DomainParticipantBuilder;
use std::net::{IpAddr, Ipv4Addr};

/// Requested socket buffer size; the kernel clamps it to `net.core.rmem_max`/`wmem_max`.
pub const SOCKET_BUFFER_BYTES: usize = 8 << 20;

/// Discovery range.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Range {
    /// All interfaces (the DDS default).
    Subnet,
    /// 127.0.0.1 only.
    Localhost,
    /// No discovery of other processes.
    Off,
}

/// What the environment asks for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DdsEnv {
    pub domain_id: u16,
    pub range: Range,
    /// Messages for unsupported or suspicious settings, logged once at start-up.
    pub warnings: Vec<String>,
}

impl DdsEnv {
    /// Loopback-only on a given domain (for tests and tools).
    pub fn localhost(domain_id: u16) -> Self {
        DdsEnv {
            domain_id,
            range: Range::Localhost,
            warnings: Vec::new(),
        }
    }

    /// Reads the process environment.
    pub fn from_env() -> anyhow::Result<Self> {
        Self::from_lookup(|k| std::env::var(k).ok())
    }

    /// Reads variables through `get` (testable without touching the process environment).
    pub fn from_lookup(get: impl Fn(&str) -> Option<String>) -> anyhow::Result<Self> {
        let mut warnings = Vec::new();
        let domain_id = match get("ROS_DOMAIN_ID").map(|s| s.trim().to_string()) {
            None => 0,
            Some(s) if s.is_empty() => 0,
            Some(s) => match s.parse::<u16>() {
                Ok(d) if d <= 232 => {
                    if d > 101 {
                        warnings.push(format!(
                            "ROS_DOMAIN_ID={d} is above 101: its ports may clash with the \
                             ephemeral port range on Linux"
                        ));
                    }
                    d
                }
                _ => bail!("ROS_DOMAIN_ID={s:?} is invalid: it must be an integer from 0 to 232"),
            },
        };
        let localhost_only = match get("ROS_LOCALHOST_ONLY").as_deref().map(str::trim) {
            None | Some("") | Some("0") => false,
            Some("1") => true,
            Some(other) => bail!("ROS_LOCALHOST_ONLY={other:?} is invalid: it must be 0 or 1"),
        };
        let range = match get("ROS_AUTOMATIC_DISCOVERY_RANGE")
            .as_deref()
            .map(|s| s.trim().to_ascii_uppercase())
            .as_deref()
        {
            None | Some("") | Some("SYSTEM_DEFAULT") | Some("SUBNET") => {
                if localhost_only {
                    Range::Localhost
                } else {
                    Range::Subnet
                }
            }
            Some("LOCALHOST") => Range::Localhost,
            Some("OFF") => Range::Off,
            Some(other) => bail!(
                "ROS_AUTOMATIC_DISCOVERY_RANGE={other:?} is invalid: it must be SUBNET, \
                 LOCALHOST, OFF or SYSTEM_DEFAULT"
            ),
        };
        if let Some(p) = get("ROS_STATIC_PEERS").filter(|p| !p.trim().is_empty()) {
            warnings.push(format!(
                "ROS_STATIC_PEERS={p:?} is not supported by this node's DDS (RustDDS has no \
                 initial peer list) and is ignored; peers must be found by multicast or on \
                 localhost"
            ));
        }
        if get("ROS_SECURITY_ENABLE").is_some_and(|v| v.trim().eq_ignore_ascii_case("true")) {
            warnings.push(
                "ROS_SECURITY_ENABLE=true is not supported by this build and is ignored".into(),
            );
        }
        if range == Range::Off {
            warnings.push(
                "ROS_AUTOMATIC_DISCOVERY_RANGE=OFF: this node will not discover any other \
                 process"
                    .into(),
            );
        }
        Ok(DdsEnv {
            domain_id,
            range,
            warnings,
        })
    }

    /// The participant builder for these settings, with generous socket buffers.
    pub fn builder(&self) -> DomainParticipantBuilder {
        let b = DomainParticipantBuilder::new(self.domain_id)
            .socket_receive_buffer_size(SOCKET_BUFFER_BYTES)
            .socket_send_buffer_size(SOCKET_BUFFER_BYTES);
        let lo = [IpAddr::V4(Ipv4Addr::LOCALHOST)];
        match self.range {
            Range::Subnet => b,
            Range::Localhost => b.with_only_networks(lo).same_host_loopback(true),
            Range::Off => b.with_only_networks(lo).same_host_loopback(false),
        }
    }

    /// A ros2-client context on a participant built from these settings.
    pub fn context(&self) -> anyhow::Result<ros2_client::Context> {
        let dp = self.builder().build().map_err(|e| {
            anyhow::anyhow!(
                "cannot create the DDS participant on domain {}: {e:?}",
                self.domain_id
            )
        })?;
        ros2_client::Context::from_domain_participant(dp)
            .map_err(|e| anyhow::anyhow!("cannot create the ROS 2 context: {e:?}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn env(vars: &[(&str, &str)]) -> anyhow::Result<DdsEnv> {
        let m: HashMap<String, String> = vars
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        DdsEnv::from_lookup(|k| m.get(k).cloned())
    }

    #[test]
    fn domain_and_range() {
        let e = env(&[]).unwrap();
        assert_eq!((e.domain_id, e.range), (0, Range::Subnet));
        assert!(e.warnings.is_empty());
        let e = env(&[("ROS_DOMAIN_ID", "42"), ("ROS_LOCALHOST_ONLY", "1")]).unwrap();
        assert_eq!((e.domain_id, e.range), (42, Range::Localhost));
        let e = env(&[("ROS_AUTOMATIC_DISCOVERY_RANGE", "localhost")]).unwrap();
        assert_eq!(e.range, Range::Localhost);
        let e = env(&[("ROS_AUTOMATIC_DISCOVERY_RANGE", "OFF")]).unwrap();
        assert_eq!(e.range, Range::Off);
        assert_eq!(e.warnings.len(), 1);
        let e = env(&[("ROS_DOMAIN_ID", "150")]).unwrap();
        assert!(e.warnings[0].contains("150"));
    }

    #[test]
    fn bad_values_are_named() {
        for (k, v) in [
            ("ROS_DOMAIN_ID", "233"),
            ("ROS_DOMAIN_ID", "-1"),
            ("ROS_DOMAIN_ID", "abc"),
            ("ROS_LOCALHOST_ONLY", "yes"),
            ("ROS_AUTOMATIC_DISCOVERY_RANGE", "LAN"),
        ] {
            let e = env(&[(k, v)]).unwrap_err().to_string();
            assert!(e.contains(k) && e.contains(v), "{e}");
        }
    }

    #[test]
    fn unsupported_variables_warn() {
        let e = env(&[("ROS_STATIC_PEERS", "192.168.0.2")]).unwrap();
        assert!(
            e.warnings[0].contains("ROS_STATIC_PEERS"),
            "{:?}",
            e.warnings
        );
        assert_eq!(e.range, Range::Subnet);
    }
}
