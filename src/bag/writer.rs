//! Writing ROS 2 MCAP files the way rosbag2 does: profile `ros2`, one `ros2msg` schema per type
//! with the full definition, `cdr` channels with `offered_qos_profiles` metadata, zstd chunks.
//!
//! The file is written under a temporary name in the destination directory
//! (`.NAME.partial-PID`, see [`crate::output_file`]) and renamed when complete, so a crash or an
//! error never leaves a half-written bag under the requested name. [`BagWriter::flush`] ends the
//! current chunk, so the partial file of a writer that was killed holds every chunk flushed
//! before, which `dept3r bag recover` turns into a complete bag.

use crate::msgs::{to_cdr, RosMessage};
use crate::output_file;
use anyhow::Context;
use mcap::records::MessageHeader;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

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
    /// The `offered_qos_profiles` YAML in rosbag2's metadata version 9 form (string enums).
    /// Zero durations mean "the RMW default".
    pub fn to_yaml(&self) -> String {
        let zero = "\n    sec: 0\n    nsec: 0";
        format!(
            "- history: keep_last\n  depth: {}\n  reliability: {}\n  durability: {}\n  deadline:{zero}\n  lifespan:{zero}\n  liveliness: automatic\n  liveliness_lease_duration:{zero}\n  avoid_ros_namespace_conventions: false",
            self.depth,
            if self.reliable { "reliable" } else { "best_effort" },
            if self.transient_local { "transient_local" } else { "volatile" },
        )
    }
}

/// An MCAP writer with typed topics.
pub struct BagWriter {
    writer: Option<mcap::Writer<BufWriter<File>>>,
    tmp: PathBuf,
    dst: PathBuf,
    sequence: u32,
    messages: u64,
}

impl BagWriter {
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
        })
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
        meta.insert("offered_qos_profiles".to_string(), qos.to_yaml());
        w.add_channel(schema, topic, "cdr", &meta)
            .with_context(|| format!("cannot add channel {topic}"))
    }

    /// Writes one message; `log_time` (ns) is also used as publish time.
    pub fn write<T: RosMessage>(
        &mut self,
        channel: u16,
        msg: &T,
        log_time: u64,
    ) -> anyhow::Result<()> {
        let data = to_cdr(msg)?;
        let sequence = self.sequence;
        self.w()?
            .write_to_known_channel(
                &MessageHeader {
                    channel_id: channel,
                    sequence,
                    log_time,
                    publish_time: log_time,
                },
                &data,
            )
            .with_context(|| format!("cannot write a {} message", T::type_name()))?;
        self.sequence = self.sequence.wrapping_add(1);
        self.messages += 1;
        Ok(())
    }

    /// Writes a message read from another bag, on its own channel and schema (added on first
    /// use), keeping its times and sequence number.
    pub fn write_message(&mut self, msg: &mcap::Message) -> anyhow::Result<()> {
        self.w()?
            .write(msg)
            .with_context(|| format!("cannot write a message on {}", msg.channel.topic))?;
        self.messages += 1;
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

    /// The temporary file being written.
    pub fn partial_path(&self) -> &Path {
        &self.tmp
    }

    /// Messages written so far.
    pub fn messages(&self) -> u64 {
        self.messages
    }

    /// Writes the summary and footer, and renames the file to its final name.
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
        Ok(self.dst.clone())
    }
}

impl Drop for BagWriter {
    /// An unfinished bag (error or panic on the way) is removed rather than left half written.
    fn drop(&mut self) {
        if let Some(w) = self.writer.take() {
            drop(w);
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::Time;

    #[test]
    fn qos_yaml_uses_rosbag2_strings() {
        let y = Qos {
            reliable: false,
            transient_local: true,
            depth: 1,
        }
        .to_yaml();
        assert!(y.starts_with("- history: keep_last\n  depth: 1\n"), "{y}");
        assert!(
            y.contains("reliability: best_effort") && y.contains("durability: transient_local")
        );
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
        assert!(ch.metadata["offered_qos_profiles"].contains("reliable"));
        assert_eq!(ch.schema.as_ref().unwrap().encoding, "ros2msg");
    }
}
