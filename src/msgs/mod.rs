//! ROS 2 message types as plain serde structs, encoded as CDR with `cdr-encoding`.
//!
//! CDR carries no field names, so every struct lists its fields in exactly the IDL order and with
//! the IDL primitive widths; `uint8[]` fields go through `serde_bytes` so they serialize as one
//! length plus one copy (same bytes, several times faster than element-wise). Fixed IDL arrays
//! (`float64[9]`) are Rust arrays, which serde writes as tuples, i.e. without a length, as CDR
//! wants.
//!
//! Each type also knows its ROS type name and its `ros2msg` definition ([`MsgDesc`]) so that the
//! bag writer can embed full schemas: MCAP readers (rosbags, mcap-ros2-support, Foxglove) decode by
//! the schema text in the file, not by an installed package.
//!
//! `visualization_msgs/Marker` has the same wire layout in Humble and Jazzy (checked against the
//! rosbags typestores of both); Jazzy only adds the constant `ARROW_STRIP = 12`. The `jazzy` cargo
//! feature selects the Jazzy definition text, so the schema written to a bag names the target
//! distro's constants.

pub mod builtin;
pub mod dept3r;
pub mod diagnostic;
pub mod geometry;
pub mod nav;
pub mod sensor;
pub mod tf2;
pub mod visualization;

pub use builtin::{ColorRGBA, Duration, Header, Time};

use serde::{de::DeserializeOwned, Serialize};

/// The static description of one ROS message type: its name, its own `.msg` text and the types
/// it refers to. Dependencies are listed in field order, which is the order rosbag2 and rosbags
/// emit them in (depth first, each type once).
#[derive(Debug)]
pub struct MsgDesc {
    /// Full type name as rosbag2 writes it in a schema record, e.g. `sensor_msgs/msg/Image`.
    pub name: &'static str,
    /// The type's own `.msg` text (constants and fields), newline terminated.
    pub text: &'static str,
    /// Message types used by the fields, in field order.
    pub deps: &'static [&'static MsgDesc],
}

/// The line rosbag2 puts between the message definitions of a `ros2msg` schema.
pub const DEFINITION_DELIMITER: &str =
    "================================================================================\n";

impl MsgDesc {
    /// The name used inside definitions, without `/msg/`: `sensor_msgs/Image`.
    pub fn short_name(&self) -> String {
        self.name.replacen("/msg/", "/", 1)
    }

    /// The full `ros2msg` schema text: this type's text, then every dependency (transitively,
    /// depth first, once each) after a delimiter line and a `MSG: pkg/Type` line.
    pub fn definition(&self) -> String {
        let mut seen: Vec<&'static str> = vec![self.name];
        let mut order: Vec<&'static MsgDesc> = Vec::new();
        fn visit(
            d: &'static MsgDesc,
            seen: &mut Vec<&'static str>,
            order: &mut Vec<&'static MsgDesc>,
        ) {
            for dep in d.deps {
                if !seen.contains(&dep.name) {
                    seen.push(dep.name);
                    order.push(dep);
                    visit(dep, seen, order);
                }
            }
        }
        for dep in self.deps {
            if !seen.contains(&dep.name) {
                seen.push(dep.name);
                order.push(dep);
                visit(dep, &mut seen, &mut order);
            }
        }
        let mut out = String::from(self.text);
        for d in order {
            out.push_str(DEFINITION_DELIMITER);
            out.push_str("MSG: ");
            out.push_str(&d.short_name());
            out.push('\n');
            out.push_str(d.text);
        }
        out
    }
}

/// A ROS message that can be written to and read from a bag.
pub trait RosMessage: Serialize + DeserializeOwned {
    /// Static description (name, text, dependencies).
    const DESC: &'static MsgDesc;

    /// `pkg/msg/Type`.
    fn type_name() -> &'static str {
        Self::DESC.name
    }

    /// Full `ros2msg` schema text with dependencies.
    fn definition() -> String {
        Self::DESC.definition()
    }
}

/// Errors of CDR encoding and decoding; each names the offending value.
#[derive(Debug, thiserror::Error)]
pub enum CdrError {
    #[error("CDR payload of {0} bytes is shorter than the 4-byte encapsulation header")]
    TooShort(usize),
    #[error(
        "unsupported CDR encapsulation {0:02x} {1:02x} (only plain CDR, 00 00 big endian or 00 01 little endian, is used by ROS 2)"
    )]
    Encapsulation(u8, u8),
    #[error("cannot decode {type_name} from CDR: {source}")]
    Decode {
        type_name: &'static str,
        source: cdr_encoding::Error,
    },
    #[error("cannot encode {type_name} as CDR: {source}")]
    Encode {
        type_name: &'static str,
        source: cdr_encoding::Error,
    },
}

/// Serializes a message as ROS 2 does: the encapsulation header `00 01 00 00` (CDR little endian)
/// followed by the CDR body, whose alignment counts from the first byte after the header.
pub fn to_cdr<T: RosMessage>(msg: &T) -> Result<Vec<u8>, CdrError> {
    let body = cdr_encoding::to_vec::<T, byteorder::LittleEndian>(msg).map_err(|source| {
        CdrError::Encode {
            type_name: T::DESC.name,
            source,
        }
    })?;
    let mut out = Vec::with_capacity(body.len() + 4);
    out.extend_from_slice(&[0, 1, 0, 0]);
    out.extend_from_slice(&body);
    Ok(out)
}

/// Decodes a CDR payload with its encapsulation header (either endianness). The option bytes and
/// trailing padding are ignored, as the spec allows.
pub fn from_cdr<T: RosMessage>(bytes: &[u8]) -> Result<T, CdrError> {
    if bytes.len() < 4 {
        return Err(CdrError::TooShort(bytes.len()));
    }
    let body = &bytes[4..];
    let decoded = match (bytes[0], bytes[1]) {
        (0, 1) => cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(body),
        (0, 0) => cdr_encoding::from_bytes::<T, byteorder::BigEndian>(body),
        (a, b) => return Err(CdrError::Encapsulation(a, b)),
    };
    decoded.map(|(v, _)| v).map_err(|source| CdrError::Decode {
        type_name: T::DESC.name,
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::geometry::PointStamped;

    #[test]
    fn point_stamped_bytes_match_the_documented_dump() {
        // The dump in the research notes (ipc_mcap.md §2.4): padding before the float64 counts
        // from the end of the encapsulation header.
        let m = PointStamped {
            header: Header {
                stamp: Time { sec: 1, nanosec: 2 },
                frame_id: "ab".into(),
            },
            point: geometry::Point {
                x: 1.0,
                y: 0.0,
                z: 0.0,
            },
        };
        let b = to_cdr(&m).unwrap();
        assert_eq!(&b[..4], &[0, 1, 0, 0]);
        assert_eq!(&b[4..8], &[1, 0, 0, 0]);
        assert_eq!(&b[8..12], &[2, 0, 0, 0]);
        assert_eq!(&b[12..19], &[3, 0, 0, 0, b'a', b'b', 0]);
        assert_eq!(b[19], 0);
        assert_eq!(&b[20..28], &1.0f64.to_le_bytes());
        assert_eq!(b.len(), 4 + 16 + 24);
        let back: PointStamped = from_cdr(&b).unwrap();
        assert_eq!(back, m);
    }

    #[test]
    fn big_endian_payloads_decode() {
        let t = Time {
            sec: -3,
            nanosec: 7,
        };
        let mut b = vec![0, 0, 0, 0];
        b.extend_from_slice(&(-3i32).to_be_bytes());
        b.extend_from_slice(&7u32.to_be_bytes());
        assert_eq!(from_cdr::<Time>(&b).unwrap(), t);
    }

    #[test]
    fn bad_payloads_are_errors_naming_the_value() {
        let e = from_cdr::<Time>(&[0, 1]).unwrap_err();
        assert!(e.to_string().contains("2 bytes"), "{e}");
        let e = from_cdr::<Time>(&[0, 7, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8]).unwrap_err();
        assert!(e.to_string().contains("00 07"), "{e}");
        let e =
            from_cdr::<Header>(&[0, 1, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0, 200, 0, 0, 0]).unwrap_err();
        assert!(e.to_string().contains("std_msgs/msg/Header"), "{e}");
    }

    #[test]
    fn definitions_list_each_dependency_once_in_depth_first_order() {
        let d = sensor::Image::definition();
        assert!(d.starts_with("std_msgs/Header header\n"));
        let msgs: Vec<&str> = d.lines().filter(|l| l.starts_with("MSG: ")).collect();
        assert_eq!(
            msgs,
            ["MSG: std_msgs/Header", "MSG: builtin_interfaces/Time"]
        );
        let d = visualization::MarkerArray::definition();
        assert_eq!(d.matches("MSG: std_msgs/Header\n").count(), 1);
        assert_eq!(d.matches(DEFINITION_DELIMITER).count(), 12);
    }
}
