//! Writing ROS 2 MCAP files the way rosbag2 does: profile `ros2`, one `ros2msg` schema per type
//! with the full definition, `cdr` channels with `offered_qos_profiles` metadata, zstd chunks.
//!
//! The file is written under a temporary name in the destination directory
//! (`.NAME.partial-PID`, see [`crate::output_file`]) and renamed when complete, so a crash or an
//! error never leaves a half-written bag under the requested name. [`BagWriter::flush`] ends the
//! current chunk, so the partial file of a writer that was killed holds every chunk flushed
//! before, which `dept3r bag recover` turns into a complete bag.
//!
//! [`BagWriter::create_output`] picks the layout from the path: one ending in `.mcap` is that
//! single file; any other is a rosbag2 directory `DIR/DIR_0.mcap` plus `DIR/metadata.yaml`
//! (the names `ros2 bag record` gives), built as `.DIR.partial-PID/` and renamed into place
//! once the metadata is written, so `ros2 bag info DIR` never sees half a bag. A killed
//! writer's partial directory holds the partial `.mcap` for `dept3r bag recover`.

use super::metadata::{metadata_yaml, TopicRecord, WrittenBag, METADATA_FILE};
use crate::msgs::{to_cdr, RosMessage};
use crate::output_file;
use anyhow::Context;
use mcap::records::MessageHeader;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// Whether `--out PATH` names a single `.mcap` file (else a rosbag2 directory).
pub fn is_single_file_output(path: &Path) -> bool {
    path.extension().is_some_and(|e| e == "mcap")
}

/// The QoS a topic was offered with, as rosbag2 records it (used by `ros2 bag play`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    pub reliable: bool,
    pub transient_local: bool,
    pub depth: u32,
}

impl Default for Qos {
    /// The ROS default profile: reliable, volatile, keep last 10.
    fn default() -> Self {
        Qos {
            reliable: true,
            transient_local: false,
            depth: 10,
        }
    }
}

impl Qos {
    /// The `offered_qos_profiles` YAML: a list of one profile with the enums as the integers
    /// of rmw's `rmw_qos_*_policy_t`, the form Humble's rosbag2 (`rosbag2_transport/qos.cpp`)
    /// parses. Jazzy's parser detects the integer form too; Jazzy's own string form
    /// (`keep_last`, `reliable`) makes Humble's `ros2 bag play` throw. Zero durations mean
    /// "the RMW default".
    pub fn to_yaml(&self) -> String {
        // rmw: KEEP_LAST 1; RELIABLE 1, BEST_EFFORT 2; TRANSIENT_LOCAL 1, VOLATILE 2;
        // liveliness AUTOMATIC 1.
        let zero = "\n    sec: 0\n    nsec: 0";
        format!(
            "- history: 1\n  depth: {}\n  reliability: {}\n  durability: {}\n  deadline:{zero}\n  lifespan:{zero}\n  liveliness: 1\n  liveliness_lease_duration:{zero}\n  avoid_ros_namespace_conventions: false",
            self.depth,
            if self.reliable { 1 } else { 2 },
            if self.transient_local { 1 } else { 2 },
        )
    }
}

/// The rosbag2 directory a [`BagWriter`] builds around its `.mcap`.
struct BagDir {
    /// `.DIR.partial-PID`, holding the `.mcap` and then the metadata.
    tmp: PathBuf,
    dst: PathBuf,
    file_name: String,
    done: bool,
}

/// An MCAP writer with typed topics.
pub struct BagWriter {
    writer: Option<mcap::Writer<BufWriter<File>>>,
    tmp: PathBuf,
    dst: PathBuf,
    sequence: u32,
    messages: u64,
    /// Per topic (name), for the metadata.
    topics: BTreeMap<String, TopicRecord>,
    channel_topics: HashMap<u16, String>,
    /// First and last log time written.
    span: Option<(u64, u64)>,
    dir: Option<BagDir>,
}

impl BagWriter {
    /// Starts writing `dst`: a single file when it ends in `.mcap`, else a rosbag2 directory
    /// (see the module docs).
    pub fn create_output(dst: &Path, chunk_size: Option<u64>) -> anyhow::Result<Self> {
        if is_single_file_output(dst) {
            Self::create_with_chunk_size(dst, chunk_size)
        } else {
            Self::create_dir(dst, chunk_size)
        }
    }

    /// Starts writing the rosbag2 directory `dst` (`dst/NAME_0.mcap` and `metadata.yaml`).
    /// `dst` must be new or an empty directory; a dead writer's partial directory of it is
    /// removed.
    pub fn create_dir(dst: &Path, chunk_size: Option<u64>) -> anyhow::Result<Self> {
        output_file::check_dir_target(dst)?;
        let name = dst
            .file_name()
            .and_then(|n| n.to_str())
            .with_context(|| format!("bag directory {} has no UTF-8 name", dst.display()))?;
        let file_name = format!("{name}_0.mcap");
        output_file::remove_stale_partials(dst);
        let tmp = output_file::partial_path(dst, std::process::id())?;
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp)
                .with_context(|| format!("cannot remove {}", tmp.display()))?;
        }
        std::fs::create_dir(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
        let dir = BagDir {
            tmp: tmp.clone(),
            dst: dst.to_path_buf(),
            file_name: file_name.clone(),
            done: false,
        };
        match Self::create_with_chunk_size(&tmp.join(&file_name), chunk_size) {
            Ok(mut w) => {
                w.dir = Some(dir);
                Ok(w)
            }
            Err(e) => {
                let _ = std::fs::remove_dir_all(&tmp);
                Err(e)
            }
        }
    }

    /// Starts writing `dst` (through a temporary file beside it) with the mcap crate's default
    /// chunk size.
    pub fn create(dst: &Path) -> anyhow::Result<Self> {
        Self::create_with_chunk_size(dst, None)
    }

    /// Starts writing `dst`, ending a chunk whenever it holds more than `chunk_size` bytes
    /// uncompressed (`None`: the mcap crate's default). A `dst` that exists and is not a regular
    /// file is refused before anything is created; partial files of `dst` left by dead
    /// writers are removed.
    pub fn create_with_chunk_size(dst: &Path, chunk_size: Option<u64>) -> anyhow::Result<Self> {
        output_file::check_target(dst)?;
        let tmp = output_file::partial_path(dst, std::process::id())?;
        output_file::remove_stale_partials(dst);
        let file =
            File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
        let mut opts = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("dept3r ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd));
        if let Some(c) = chunk_size {
            opts = opts.chunk_size(Some(c));
        }
        let writer = opts
            .create(BufWriter::new(file))
            .with_context(|| format!("cannot start MCAP output {}", tmp.display()))?;
        Ok(BagWriter {
            writer: Some(writer),
            tmp,
            dst: dst.to_path_buf(),
            sequence: 0,
            messages: 0,
            topics: BTreeMap::new(),
            channel_topics: HashMap::new(),
            span: None,
            dir: None,
        })
    }

    /// Counts a message of `topic` at `log_time` for the metadata.
    fn note(&mut self, topic: &str, log_time: u64) {
        if let Some(t) = self.topics.get_mut(topic) {
            t.message_count += 1;
        }
        self.span = Some(match self.span {
            Some((a, b)) => (a.min(log_time), b.max(log_time)),
            None => (log_time, log_time),
        });
        self.messages += 1;
    }

    fn record_topic(&mut self, channel: u16, topic: &str, type_name: &str, qos_yaml: &str) {
        self.channel_topics.insert(channel, topic.to_string());
        self.topics
            .entry(topic.to_string())
            .or_insert_with(|| TopicRecord {
                name: topic.to_string(),
                type_name: type_name.to_string(),
                qos_yaml: qos_yaml.to_string(),
                message_count: 0,
            });
    }

    fn w(&mut self) -> anyhow::Result<&mut mcap::Writer<BufWriter<File>>> {
        self.writer.as_mut().context("bag writer already finished")
    }

    /// Adds a topic of type `T`; returns its channel id.
    pub fn add_topic<T: RosMessage>(&mut self, topic: &str, qos: &Qos) -> anyhow::Result<u16> {
        let def = T::definition();
        let w = self.w()?;
        let schema = w
            .add_schema(T::type_name(), "ros2msg", def.as_bytes())
            .with_context(|| format!("cannot add schema {}", T::type_name()))?;
        let mut meta = BTreeMap::new();
        let qos_yaml = qos.to_yaml();
        meta.insert("offered_qos_profiles".to_string(), qos_yaml.clone());
        let id = w
            .add_channel(schema, topic, "cdr", &meta)
            .with_context(|| format!("cannot add channel {topic}"))?;
        self.record_topic(id, topic, T::type_name(), &qos_yaml);
        Ok(id)
    }

    /// Writes one message; `log_time` (ns) is also used as publish time.
    pub fn write<T: RosMessage>(
        &mut self,
        channel: u16,
        msg: &T,
        log_time: u64,
    ) -> anyhow::Result<()> {
        let data = to_cdr(msg)?;
        self.write_cdr(channel, &data, log_time)
            .with_context(|| format!("cannot write a {} message", T::type_name()))
    }

    /// Writes one message already in CDR (an input message copied as it was read) on a
    /// channel of [`Self::add_topic`]; `log_time` (ns) is also used as publish time.
    pub fn write_cdr(&mut self, channel: u16, data: &[u8], log_time: u64) -> anyhow::Result<()> {
        let sequence = self.sequence;
        self.w()?
            .write_to_known_channel(
                &MessageHeader {
                    channel_id: channel,
                    sequence,
                    log_time,
                    publish_time: log_time,
                },
                data,
            )
            .with_context(|| format!("cannot write a message on channel {channel}"))?;
        self.sequence = self.sequence.wrapping_add(1);
        let topic = self
            .channel_topics
            .get(&channel)
            .cloned()
            .unwrap_or_default();
        self.note(&topic, log_time);
        Ok(())
    }

    /// Writes a message read from another bag, on its own channel and schema (added on first
    /// use), keeping its times and sequence number.
    pub fn write_message(&mut self, msg: &mcap::Message) -> anyhow::Result<()> {
        self.w()?
            .write(msg)
            .with_context(|| format!("cannot write a message on {}", msg.channel.topic))?;
        let ch = &msg.channel;
        if !self.topics.contains_key(&ch.topic) {
            let type_name = ch.schema.as_ref().map(|s| s.name.as_str()).unwrap_or("");
            let qos = ch
                .metadata
                .get("offered_qos_profiles")
                .map(String::as_str)
                .unwrap_or("");
            self.record_topic(ch.id, &ch.topic, type_name, qos);
        }
        self.note(&ch.topic, msg.log_time);
        Ok(())
    }

    /// Ends the current chunk and hands it to the OS, so a writer killed later leaves it
    /// readable in the partial file.
    pub fn flush(&mut self) -> anyhow::Result<()> {
        let tmp = self.tmp.display().to_string();
        self.w()?
            .flush()
            .with_context(|| format!("cannot flush {tmp}"))
    }

    /// The temporary `.mcap` being written (inside the partial directory for a directory
    /// output).
    pub fn partial_path(&self) -> &Path {
        &self.tmp
    }

    /// The partial directory of a directory output.
    pub fn partial_dir(&self) -> Option<&Path> {
        self.dir.as_ref().map(|d| d.tmp.as_path())
    }

    /// Messages written so far.
    pub fn messages(&self) -> u64 {
        self.messages
    }

    /// Every topic added so far, by name, with its type and the messages written to it.
    pub fn written_topics(&self) -> Vec<super::viewing::WrittenTopic> {
        self.topics
            .values()
            .map(|t| super::viewing::WrittenTopic {
                name: t.name.clone(),
                type_name: t.type_name.clone(),
                messages: t.message_count,
            })
            .collect()
    }

    /// Writes the summary and footer, and renames the file to its final name; for a directory
    /// output, then writes metadata.yaml and renames the directory into place. Returns the
    /// final path (the file, or the directory).
    pub fn finish(mut self) -> anyhow::Result<PathBuf> {
        let mut w = self.writer.take().context("bag writer already finished")?;
        w.finish()
            .with_context(|| format!("cannot finish {}", self.tmp.display()))?;
        let file = w
            .into_inner()
            .into_inner()
            .map_err(|e| anyhow::anyhow!("cannot flush {}: {}", self.tmp.display(), e.error()))?;
        file.sync_all()
            .with_context(|| format!("cannot sync {}", self.tmp.display()))?;
        std::fs::rename(&self.tmp, &self.dst).with_context(|| {
            format!(
                "cannot rename {} to {}",
                self.tmp.display(),
                self.dst.display()
            )
        })?;
        let Some(dir) = &self.dir else {
            return Ok(self.dst.clone());
        };
        let bag = WrittenBag {
            file_name: dir.file_name.clone(),
            storage_identifier: "mcap".into(),
            span: self.span,
            topics: self.topics.values().cloned().collect(),
        };
        let yaml = metadata_yaml(&bag)?;
        let meta = dir.tmp.join(METADATA_FILE);
        let mut f =
            File::create(&meta).with_context(|| format!("cannot create {}", meta.display()))?;
        f.write_all(yaml.as_bytes())
            .and_then(|_| f.sync_all())
            .with_context(|| format!("cannot write {}", meta.display()))?;
        File::open(&dir.tmp)
            .and_then(|d| d.sync_all())
            .with_context(|| format!("cannot sync {}", dir.tmp.display()))?;
        std::fs::rename(&dir.tmp, &dir.dst).with_context(|| {
            format!(
                "cannot rename {} to {} (did something create it meanwhile?)",
                dir.tmp.display(),
                dir.dst.display()
            )
        })?;
        let dst = dir.dst.clone();
        if let Some(d) = self.dir.as_mut() {
            d.done = true;
        }
        Ok(dst)
    }
}

impl Drop for BagWriter {
    /// An unfinished bag (error or panic on the way) is removed rather than left half written.
    fn drop(&mut self) {
        if let Some(w) = self.writer.take() {
            drop(w);
            let _ = std::fs::remove_file(&self.tmp);
        }
        if let Some(d) = &self.dir {
            if !d.done {
                let _ = std::fs::remove_dir_all(&d.tmp);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::Time;

    #[test]
    fn qos_yaml_is_humbles_integer_form() {
        let y = Qos {
            reliable: false,
            transient_local: true,
            depth: 1,
        }
        .to_yaml();
        let v: serde_yaml::Value = serde_yaml::from_str(&y).unwrap();
        let p = &v[0];
        for (key, want) in [
            ("history", 1),
            ("depth", 1),
            ("reliability", 2),
            ("durability", 1),
            ("liveliness", 1),
        ] {
            assert_eq!(p[key].as_i64(), Some(want), "{key} in {y}");
        }
        for key in ["deadline", "lifespan", "liveliness_lease_duration"] {
            assert_eq!(p[key]["sec"].as_u64(), Some(0), "{key}");
            assert_eq!(p[key]["nsec"].as_u64(), Some(0), "{key}");
        }
        assert_eq!(p["avoid_ros_namespace_conventions"].as_bool(), Some(false));
        let d = Qos::default().to_yaml();
        assert!(d.contains("reliability: 1\n  durability: 2"), "{d}");
    }

    #[test]
    fn directory_output_appears_whole_with_its_metadata() {
        let d = tempfile::tempdir().unwrap();
        let dst = d.path().join("run");
        let mut w = BagWriter::create_output(&dst, None).unwrap();
        let ch = w.add_topic::<Time>("/t", &Qos::default()).unwrap();
        w.write(ch, &Time::default(), 7).unwrap();
        w.write(ch, &Time::default(), 9).unwrap();
        assert!(!dst.exists());
        assert!(w.partial_path().starts_with(w.partial_dir().unwrap()));
        w.finish().unwrap();
        let mut names: Vec<String> = std::fs::read_dir(&dst)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(names, ["metadata.yaml", "run_0.mcap"]);
        let m = crate::bag::metadata::BagMetadata::read(&dst).unwrap();
        assert_eq!(m.message_count, Some(2));
        assert_eq!(m.topic_counts["/t"], 2);
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1);
        // An existing non-empty directory is refused; a dropped writer leaves nothing.
        assert!(BagWriter::create_output(&dst, None).is_err());
        let other = d.path().join("other");
        drop(BagWriter::create_output(&other, None).unwrap());
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1);
        assert!(is_single_file_output(Path::new("a/b.mcap")));
        assert!(!is_single_file_output(Path::new("a/b")));
    }

    #[test]
    fn output_appears_only_when_finished() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("o.mcap");
        let mut w = BagWriter::create(&p).unwrap();
        let ch = w.add_topic::<Time>("/t", &Qos::default()).unwrap();
        w.write(ch, &Time::default(), 5).unwrap();
        assert!(!p.exists());
        w.finish().unwrap();
        assert!(p.exists());
        // Dropped without finish: nothing left behind.
        let q = d.path().join("q.mcap");
        let w = BagWriter::create(&q).unwrap();
        drop(w);
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1);
        // Summary records the channel metadata.
        let bytes = std::fs::read(&p).unwrap();
        let s = mcap::Summary::read(&bytes).unwrap().unwrap();
        let ch = s.channels.values().next().unwrap();
        assert_eq!(ch.message_encoding, "cdr");
        assert!(ch.metadata["offered_qos_profiles"].contains("reliability: 1"));
        assert_eq!(ch.schema.as_ref().unwrap().encoding, "ros2msg");
    }
}
