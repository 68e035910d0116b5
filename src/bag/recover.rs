//! Salvaging a bag whose writer died: the `.NAME.partial-PID` file of a killed `dept3r replay`
//! (or any damaged or cut MCAP file) becomes a complete bag holding every readable message.
//!
//! The partial file has a header and complete chunks up to the last [`BagWriter::flush`],
//! then possibly part of a chunk, and no summary. [`BagReader`] reads it up to the last
//! complete chunk (skipping damaged ones); the messages are written again, with their
//! channels, schemas, times and sequence numbers, into a new bag with a summary and footer.

use super::reader::{BagReader, ReadStats};
use super::writer::BagWriter;
use anyhow::{bail, Context};
use std::fmt;
use std::path::{Path, PathBuf};

/// What [`recover`] salvaged.
#[derive(Debug, Clone)]
pub struct RecoverSummary {
    pub input: PathBuf,
    pub output: PathBuf,
    pub messages: u64,
    /// Messages per topic.
    pub topics: std::collections::BTreeMap<String, u64>,
    /// Where the input ended, when it was cut short (the usual case for a partial file).
    pub truncated: Option<String>,
    pub stats: ReadStats,
}

impl fmt::Display for RecoverSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "recovered {} -> {}: {} messages",
            self.input.display(),
            self.output.display(),
            self.messages
        )?;
        for (t, n) in &self.topics {
            writeln!(f, "  {t}: {n}")?;
        }
        if let Some(t) = &self.truncated {
            writeln!(f, "  input ends early: {t}")?;
        }
        for s in &self.stats.skipped {
            writeln!(f, "  skipped chunk at {s}")?;
        }
        writeln!(f, "  data CRC: {}", self.stats.data_crc)
    }
}

/// Writes every readable message of `input` to a new, complete bag at `output`.
pub fn recover(
    input: &Path,
    output: &Path,
    record_length_limit: usize,
) -> anyhow::Result<RecoverSummary> {
    if let (Ok(a), Ok(b)) = (input.canonicalize(), output.canonicalize()) {
        if a == b {
            bail!("output {} would overwrite the input", output.display());
        }
    }
    let mut reader = BagReader::open(input, record_length_limit)?;
    let mut writer = BagWriter::create(output)?;
    let mut topics = std::collections::BTreeMap::new();
    while let Some(m) = reader.next_message()? {
        writer.write_message(&m)?;
        *topics.entry(m.channel.topic.clone()).or_insert(0) += 1;
    }
    let messages = writer.messages();
    if messages == 0 {
        bail!(
            "nothing to recover: {} holds no complete message{}",
            reader.path().display(),
            reader
                .truncated()
                .map(|t| format!(" ({t})"))
                .unwrap_or_default()
        );
    }
    writer
        .finish()
        .with_context(|| format!("cannot complete {}", output.display()))?;
    Ok(RecoverSummary {
        input: reader.path().to_path_buf(),
        output: output.to_path_buf(),
        messages,
        topics,
        truncated: reader.truncated().map(str::to_string),
        stats: reader.stats().clone(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bag::writer::Qos;
    use crate::msgs::Time;

    #[test]
    fn a_killed_writers_partial_file_becomes_a_complete_bag() {
        let d = tempfile::tempdir().unwrap();
        let dst = d.path().join("o.mcap");
        let mut w = BagWriter::create(&dst).unwrap();
        let ch = w.add_topic::<Time>("/t", &Qos::default()).unwrap();
        for i in 0..30 {
            w.write(ch, &Time { sec: i, nanosec: 0 }, i as u64).unwrap();
            if i % 10 == 9 {
                w.flush().unwrap();
            }
        }
        // Copying the partial file as it stands is what a SIGKILL leaves: 3 flushed chunks and
        // no summary.
        let partial = d.path().join("partial.mcap");
        std::fs::copy(w.partial_path(), &partial).unwrap();
        drop(w);
        let out = d.path().join("rec.mcap");
        let s = recover(&partial, &out, 1 << 20).unwrap();
        assert_eq!(s.messages, 30, "{s}");
        assert!(s.truncated.is_some(), "{s}");
        let bytes = std::fs::read(&out).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        assert_eq!(summary.stats.unwrap().message_count, 30);
        let mut r = BagReader::open(&out, 1 << 20).unwrap();
        let mut secs = Vec::new();
        while let Some(m) = r.next_message().unwrap() {
            assert_eq!(m.channel.topic, "/t");
            secs.push(crate::msgs::from_cdr::<Time>(&m.data).unwrap().sec);
        }
        assert_eq!(secs, (0..30).collect::<Vec<_>>());
        assert!(r.truncated().is_none() && r.integrity_problem().is_none());
        // Nothing readable is an error naming the file.
        let empty = d.path().join("empty.mcap");
        std::fs::write(&empty, &bytes[..40]).unwrap();
        let e = recover(&empty, &d.path().join("x.mcap"), 1 << 20).unwrap_err();
        assert!(e.to_string().contains("nothing to recover"), "{e}");
    }
}
