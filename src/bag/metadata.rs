//! rosbag2's `metadata.yaml`: what a bag directory holds (its storage files, topics and counts).
//!
//! Reading takes every version rosbag2 wrote (Foxy's 4 to Jazzy's 9) and keeps only what the
//! replay needs: the storage files in their listed order, the compression, and the counts that
//! are checked against what was read. Writing produces version 5, the newest Humble's
//! `ros2 bag info` and `play` know; Jazzy reads it too (its parser takes every older version),
//! and its QoS strings are in the integer form both parse (see [`super::writer::Qos::to_yaml`]).

use anyhow::{bail, Context};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The file name rosbag2 gives a bag directory's metadata.
pub const METADATA_FILE: &str = "metadata.yaml";

/// Largest `metadata.yaml` read: thousands of topics and files fit in far less.
const MAX_METADATA_BYTES: u64 = 16 << 20;

/// The version [`write_metadata`] writes: Humble's.
pub const WRITTEN_VERSION: u32 = 5;

/// The newest metadata version this reader knows (Jazzy's).
const NEWEST_KNOWN_VERSION: i64 = 9;

#[derive(Debug, Deserialize)]
struct MetadataFile {
    rosbag2_bagfile_information: Option<RawMetadata>,
}

#[derive(Debug, Deserialize)]
struct RawMetadata {
    version: Option<serde_yaml::Value>,
    #[serde(default)]
    storage_identifier: String,
    message_count: Option<u64>,
    #[serde(default)]
    topics_with_message_count: Vec<RawTopicInfo>,
    #[serde(default)]
    compression_format: String,
    #[serde(default)]
    compression_mode: String,
    relative_file_paths: Option<Vec<String>>,
    #[serde(default)]
    files: Vec<RawFileInfo>,
}

#[derive(Debug, Deserialize)]
struct RawTopicInfo {
    topic_metadata: RawTopic,
    message_count: u64,
}

#[derive(Debug, Deserialize)]
struct RawTopic {
    name: String,
}

#[derive(Debug, Deserialize)]
struct RawFileInfo {
    path: String,
    message_count: u64,
}

/// How the messages of a bag are compressed (rosbag2's `compression_mode`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Compression {
    None,
    /// Each message's data is compressed on its own (`MESSAGE`, zstd).
    MessageZstd,
}

/// One storage file of a bag directory, as metadata.yaml lists it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StorageFile {
    pub path: PathBuf,
    /// The `files` entry's message count, when listed.
    pub message_count: Option<u64>,
}

/// What the replay takes from a bag directory's metadata.yaml.
#[derive(Debug, Clone)]
pub struct BagMetadata {
    pub version: i64,
    pub storage_identifier: String,
    /// In the order metadata.yaml lists them (`relative_file_paths`), resolved against the
    /// directory and checked to exist.
    pub files: Vec<StorageFile>,
    pub message_count: Option<u64>,
    pub topic_counts: BTreeMap<String, u64>,
    pub compression: Compression,
}

impl BagMetadata {
    /// Reads `dir/metadata.yaml`. Errors name the file and the value at fault: not YAML, no
    /// `rosbag2_bagfile_information`, a version that is not a number, no storage files, a
    /// listed file that does not exist, a compression this reader does not take.
    pub fn read(dir: &Path) -> anyhow::Result<Self> {
        let path = dir.join(METADATA_FILE);
        let size = std::fs::metadata(&path)
            .with_context(|| format!("cannot read {}", path.display()))?
            .len();
        if size > MAX_METADATA_BYTES {
            bail!(
                "{} is {size} bytes, more than the {MAX_METADATA_BYTES} a bag's metadata can \
                 plausibly need",
                path.display()
            );
        }
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        Self::parse(&text, dir).with_context(|| format!("bad bag metadata {}", path.display()))
    }

    /// Parses metadata.yaml text; `dir` resolves the storage files.
    pub fn parse(text: &str, dir: &Path) -> anyhow::Result<Self> {
        let file: MetadataFile = serde_yaml::from_str(text).context("not rosbag2 metadata")?;
        let raw = file
            .rosbag2_bagfile_information
            .context("no rosbag2_bagfile_information mapping")?;
        let version = match &raw.version {
            Some(serde_yaml::Value::Number(n)) => n
                .as_i64()
                .with_context(|| format!("version {n} is not an integer"))?,
            Some(other) => bail!("version {other:?} is not an integer"),
            None => bail!("no version"),
        };
        if version > NEWEST_KNOWN_VERSION {
            tracing::warn!(
                "bag metadata version {version} is newer than the newest known \
                 ({NEWEST_KNOWN_VERSION}); reading it as version {NEWEST_KNOWN_VERSION}"
            );
        }
        let compression = match (
            raw.compression_mode.to_ascii_uppercase().as_str(),
            raw.compression_format.as_str(),
        ) {
            ("" | "NONE", _) | (_, "") => Compression::None,
            ("MESSAGE", "zstd") => Compression::MessageZstd,
            (mode, format) => bail!(
                "compression_mode {mode:?} with compression_format {format:?} is not supported \
                 (per-message zstd is); decompress the bag first (`ros2 bag convert` or \
                 `rosbags-convert`)"
            ),
        };
        let listed = raw.relative_file_paths.context("no relative_file_paths")?;
        if listed.is_empty() {
            bail!("relative_file_paths is empty: the bag lists no storage file");
        }
        let counts: BTreeMap<&str, u64> = raw
            .files
            .iter()
            .map(|f| (f.path.as_str(), f.message_count))
            .collect();
        let mut files = Vec::with_capacity(listed.len());
        for rel in &listed {
            let path = resolve_storage_file(dir, rel)?;
            let message_count = counts.get(rel.as_str()).copied().or_else(|| {
                let name = Path::new(rel).file_name()?.to_str()?;
                counts.get(name).copied()
            });
            files.push(StorageFile {
                path,
                message_count,
            });
        }
        let mut topic_counts = BTreeMap::new();
        for t in raw.topics_with_message_count {
            *topic_counts.entry(t.topic_metadata.name).or_insert(0) += t.message_count;
        }
        Ok(BagMetadata {
            version,
            storage_identifier: raw.storage_identifier,
            files,
            message_count: raw.message_count,
            topic_counts,
            compression,
        })
    }
}

/// A listed storage file inside `dir`. Foxy wrote paths with the directory's name in front
/// (`bag/bag_0.db3`), so a path that does not resolve is tried by its file name alone.
fn resolve_storage_file(dir: &Path, rel: &str) -> anyhow::Result<PathBuf> {
    if rel.is_empty() {
        bail!("relative_file_paths lists an empty path");
    }
    let direct = dir.join(rel);
    if direct.is_file() {
        return Ok(direct);
    }
    if let Some(name) = Path::new(rel).file_name() {
        let by_name = dir.join(name);
        if by_name.is_file() {
            return Ok(by_name);
        }
    }
    bail!(
        "relative_file_paths lists {rel:?}, which is not a file in {}",
        dir.display()
    )
}

/// One topic of a bag being written, for its metadata.
#[derive(Debug, Clone)]
pub struct TopicRecord {
    pub name: String,
    pub type_name: String,
    /// The `offered_qos_profiles` YAML text.
    pub qos_yaml: String,
    pub message_count: u64,
}

/// What [`write_metadata`] describes: one storage file, its topics, its time span.
#[derive(Debug, Clone)]
pub struct WrittenBag {
    /// The storage file's name inside the directory (`NAME_0.mcap`).
    pub file_name: String,
    pub storage_identifier: String,
    /// First and last log time (ns); `None` without messages.
    pub span: Option<(u64, u64)>,
    pub topics: Vec<TopicRecord>,
}

#[derive(Serialize)]
struct OutFile<'a> {
    rosbag2_bagfile_information: OutMetadata<'a>,
}

#[derive(Serialize)]
struct OutMetadata<'a> {
    version: u32,
    storage_identifier: &'a str,
    duration: Nanoseconds,
    starting_time: SinceEpoch,
    message_count: u64,
    topics_with_message_count: Vec<OutTopicInfo<'a>>,
    compression_format: &'a str,
    compression_mode: &'a str,
    relative_file_paths: Vec<&'a str>,
    files: Vec<OutFileInfo<'a>>,
}

#[derive(Serialize)]
struct Nanoseconds {
    nanoseconds: u64,
}

#[derive(Serialize)]
struct SinceEpoch {
    nanoseconds_since_epoch: u64,
}

#[derive(Serialize)]
struct OutTopicInfo<'a> {
    topic_metadata: OutTopic<'a>,
    message_count: u64,
}

#[derive(Serialize)]
struct OutTopic<'a> {
    name: &'a str,
    #[serde(rename = "type")]
    type_name: &'a str,
    serialization_format: &'a str,
    offered_qos_profiles: &'a str,
}

#[derive(Serialize)]
struct OutFileInfo<'a> {
    path: &'a str,
    starting_time: SinceEpoch,
    duration: Nanoseconds,
    message_count: u64,
}

/// The metadata.yaml text of a bag with one storage file, in the keys and layout rosbag2's
/// own writer (`rosbag2_storage/src/rosbag2_storage/metadata_io.cpp`, version 5) uses.
pub fn metadata_yaml(bag: &WrittenBag) -> anyhow::Result<String> {
    let (start, end) = bag.span.unwrap_or((0, 0));
    let duration = end.saturating_sub(start);
    let total: u64 = bag.topics.iter().map(|t| t.message_count).sum();
    let out = OutFile {
        rosbag2_bagfile_information: OutMetadata {
            version: WRITTEN_VERSION,
            storage_identifier: &bag.storage_identifier,
            duration: Nanoseconds {
                nanoseconds: duration,
            },
            starting_time: SinceEpoch {
                nanoseconds_since_epoch: start,
            },
            message_count: total,
            topics_with_message_count: bag
                .topics
                .iter()
                .map(|t| OutTopicInfo {
                    topic_metadata: OutTopic {
                        name: &t.name,
                        type_name: &t.type_name,
                        serialization_format: "cdr",
                        offered_qos_profiles: &t.qos_yaml,
                    },
                    message_count: t.message_count,
                })
                .collect(),
            compression_format: "",
            compression_mode: "",
            relative_file_paths: vec![&bag.file_name],
            files: vec![OutFileInfo {
                path: &bag.file_name,
                starting_time: SinceEpoch {
                    nanoseconds_since_epoch: start,
                },
                duration: Nanoseconds {
                    nanoseconds: duration,
                },
                message_count: total,
            }],
        },
    };
    serde_yaml::to_string(&out).context("cannot serialise the bag metadata")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bag::Qos;

    fn bag() -> WrittenBag {
        WrittenBag {
            file_name: "run_0.mcap".into(),
            storage_identifier: "mcap".into(),
            span: Some((1_000, 3_500)),
            topics: vec![TopicRecord {
                name: "/dept3r/points".into(),
                type_name: "sensor_msgs/msg/PointCloud2".into(),
                qos_yaml: Qos::default().to_yaml(),
                message_count: 4,
            }],
        }
    }

    #[test]
    fn written_metadata_reads_back_with_its_counts() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("run_0.mcap"), b"x").unwrap();
        let text = metadata_yaml(&bag()).unwrap();
        assert!(
            text.starts_with("rosbag2_bagfile_information:\n  version: 5\n"),
            "{text}"
        );
        assert!(text.contains("nanoseconds_since_epoch: 1000"), "{text}");
        assert!(text.contains("nanoseconds: 2500"), "{text}");
        let m = BagMetadata::parse(&text, d.path()).unwrap();
        assert_eq!(m.version, 5);
        assert_eq!(m.storage_identifier, "mcap");
        assert_eq!(m.message_count, Some(4));
        assert_eq!(m.topic_counts["/dept3r/points"], 4);
        assert_eq!(m.files.len(), 1);
        assert_eq!(m.files[0].path, d.path().join("run_0.mcap"));
        assert_eq!(m.files[0].message_count, Some(4));
        // The QoS text is a YAML string holding a list of integer-valued profiles.
        let v: serde_yaml::Value = serde_yaml::from_str(&text).unwrap();
        let q = v["rosbag2_bagfile_information"]["topics_with_message_count"][0]["topic_metadata"]
            ["offered_qos_profiles"]
            .as_str()
            .unwrap()
            .to_string();
        let profiles: serde_yaml::Value = serde_yaml::from_str(&q).unwrap();
        assert_eq!(profiles[0]["reliability"].as_i64(), Some(1));
    }

    #[test]
    fn lies_and_gaps_are_errors_naming_the_value() {
        let d = tempfile::tempdir().unwrap();
        let text = metadata_yaml(&bag()).unwrap();
        // The listed file is missing.
        let e = format!("{:#}", BagMetadata::parse(&text, d.path()).unwrap_err());
        assert!(
            e.contains("\"run_0.mcap\"") && e.contains("not a file"),
            "{e}"
        );
        std::fs::write(d.path().join("run_0.mcap"), b"x").unwrap();
        let cases = [
            ("version: 5", "version: five", "\"five\""),
            (
                "relative_file_paths:\n  - run_0.mcap",
                "relative_file_paths: []",
                "empty",
            ),
            ("compression_mode: ''", "compression_mode: FILE", "FILE"),
        ];
        for (from, to, needle) in cases {
            assert!(text.contains(from), "{from} not in {text}");
            let bad = text.replace(from, to);
            let bad = if to.contains("FILE") {
                bad.replace("compression_format: ''", "compression_format: zstd")
            } else {
                bad
            };
            let e = format!("{:#}", BagMetadata::parse(&bad, d.path()).unwrap_err());
            assert!(e.contains(needle), "{to}: {e}");
        }
        let e = format!(
            "{:#}",
            BagMetadata::parse("just: text", d.path()).unwrap_err()
        );
        assert!(e.contains("rosbag2_bagfile_information"), "{e}");
        assert!(BagMetadata::parse(": : [", d.path()).is_err());
    }

    #[test]
    fn foxy_paths_with_the_directory_in_front_resolve_by_name() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("bag_0.db3"), b"x").unwrap();
        let p = resolve_storage_file(d.path(), "bag/bag_0.db3").unwrap();
        assert_eq!(p, d.path().join("bag_0.db3"));
    }
}
