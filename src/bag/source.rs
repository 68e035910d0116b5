//! A bag as the replay reads it: one `.mcap` or `.db3` file, or a rosbag2 directory of one or
//! more storage files (a split bag) described by its `metadata.yaml`.
//!
//! The files of a directory are opened in the order metadata.yaml lists them
//! (`relative_file_paths`) and their messages merged by log time (ties in list order), as
//! rosbag2's reader does. What the metadata claims is checked against what was read once the
//! last file ends: a count that does not match is a warning in the summary (an error under
//! `--strict`); a listed file that is missing is an error at open naming it. A directory
//! without metadata.yaml is read from its `.mcap` and `.db3` files in name order. The storage
//! of each file is recognised by its first bytes, not by its name or the metadata.

use super::db3::{is_sqlite, Db3Reader};
use super::metadata::{BagMetadata, Compression, METADATA_FILE};
use super::reader::{BagReader, DataCrc, SkippedChunk};
use anyhow::{bail, Context};
use mcap::Message;
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

enum Storage {
    /// Boxed: the MCAP reader's state is several times the sqlite3 reader's.
    Mcap(Box<BagReader>),
    Db3(Db3Reader),
}

impl Storage {
    fn open(path: &Path, limit: usize) -> anyhow::Result<Self> {
        // A .db3 that is not SQLite gets the sqlite3 reader's error, which says so.
        if is_sqlite(path) || path.extension().is_some_and(|e| e == "db3") {
            Ok(Storage::Db3(Db3Reader::open(path, limit)?))
        } else {
            Ok(Storage::Mcap(Box::new(BagReader::open(path, limit)?)))
        }
    }

    fn next_message(&mut self) -> anyhow::Result<Option<Message<'static>>> {
        match self {
            Storage::Mcap(r) => r.next_message(),
            Storage::Db3(r) => Ok(r.next_message()),
        }
    }

    fn path(&self) -> &Path {
        match self {
            Storage::Mcap(r) => r.path(),
            Storage::Db3(r) => r.path(),
        }
    }
}

struct OpenFile {
    storage: Storage,
    /// The next message of this file, read ahead for the merge.
    head: Option<Message<'static>>,
    done: bool,
    /// Messages handed out from this file.
    messages: u64,
    /// The message count metadata.yaml gives this file.
    listed_count: Option<u64>,
}

/// Messages of one or more storage files in log-time order, with their integrity findings.
pub struct BagSource {
    input: PathBuf,
    files: Vec<OpenFile>,
    metadata: Option<BagMetadata>,
    limit: usize,
    /// Messages per topic handed out (for the metadata check).
    topic_counts: BTreeMap<String, u64>,
    /// Per-message compressed data that would not decompress within the limit.
    undecompressible: u64,
    first_undecompressible: Option<String>,
}

impl BagSource {
    /// Opens `input`: an `.mcap` or `.db3` file, or a rosbag2 directory.
    pub fn open(input: &Path, record_length_limit: usize) -> anyhow::Result<Self> {
        let (paths, metadata) = if input.is_dir() {
            if input.join(METADATA_FILE).exists() {
                let m = BagMetadata::read(input)?;
                let paths: Vec<(PathBuf, Option<u64>)> = m
                    .files
                    .iter()
                    .map(|f| (f.path.clone(), f.message_count))
                    .collect();
                (paths, Some(m))
            } else {
                let paths = list_storage_files(input)?;
                tracing::warn!(
                    "{} has no {METADATA_FILE}; reading its {} storage file(s) in name order",
                    input.display(),
                    paths.len()
                );
                (paths.into_iter().map(|p| (p, None)).collect(), None)
            }
        } else {
            (vec![(input.to_path_buf(), None)], None)
        };
        let mut files = Vec::with_capacity(paths.len());
        for (path, listed_count) in paths {
            let storage = Storage::open(&path, record_length_limit)?;
            if let Some(m) = &metadata {
                let is_db3 = matches!(storage, Storage::Db3(_));
                let says_db3 = m.storage_identifier == "sqlite3";
                if is_db3 != says_db3 {
                    tracing::warn!(
                        "{}: metadata.yaml says storage_identifier {:?}, but {} is {}; reading \
                         it as what it is",
                        input.display(),
                        m.storage_identifier,
                        path.display(),
                        if is_db3 { "sqlite3" } else { "mcap" }
                    );
                }
            }
            files.push(OpenFile {
                storage,
                head: None,
                done: false,
                messages: 0,
                listed_count,
            });
        }
        Ok(BagSource {
            input: input.to_path_buf(),
            files,
            metadata,
            limit: record_length_limit,
            topic_counts: BTreeMap::new(),
            undecompressible: 0,
            first_undecompressible: None,
        })
    }

    /// What was opened (the file, or the directory).
    pub fn path(&self) -> &Path {
        &self.input
    }

    /// The storage files, in the order they are read.
    pub fn storage_files(&self) -> Vec<&Path> {
        self.files.iter().map(|f| f.storage.path()).collect()
    }

    /// The MCAP profile of the first MCAP file; `ros2` for sqlite3 storage (rosbag2's own).
    pub fn profile(&self) -> &str {
        self.files
            .iter()
            .find_map(|f| match &f.storage {
                Storage::Mcap(r) => Some(r.profile()),
                Storage::Db3(_) => None,
            })
            .unwrap_or("ros2")
    }

    /// Total size in bytes, for progress.
    pub fn size(&self) -> u64 {
        self.files
            .iter()
            .map(|f| match &f.storage {
                Storage::Mcap(r) => r.size(),
                Storage::Db3(r) => r.total_messages(),
            })
            .sum()
    }

    /// Progress in the unit of [`Self::size`].
    pub fn bytes_read(&self) -> u64 {
        self.files
            .iter()
            .map(|f| match &f.storage {
                Storage::Mcap(r) => r.bytes_read(),
                Storage::Db3(r) => r.messages(),
            })
            .sum()
    }

    /// The next message by log time over every file; `Ok(None)` at the end.
    pub fn next_message(&mut self) -> anyhow::Result<Option<Message<'static>>> {
        loop {
            for f in self.files.iter_mut() {
                if f.head.is_none() && !f.done {
                    f.head = f.storage.next_message()?;
                    f.done = f.head.is_none();
                }
            }
            let Some(i) = self
                .files
                .iter()
                .enumerate()
                .filter_map(|(i, f)| f.head.as_ref().map(|m| (m.log_time, i)))
                .min()
                .map(|(_, i)| i)
            else {
                return Ok(None);
            };
            let f = &mut self.files[i];
            let Some(mut msg) = f.head.take() else {
                continue;
            };
            f.messages += 1;
            *self
                .topic_counts
                .entry(msg.channel.topic.clone())
                .or_insert(0) += 1;
            if self
                .metadata
                .as_ref()
                .is_some_and(|m| m.compression == Compression::MessageZstd)
            {
                match decompress_bounded(&msg.data, self.limit) {
                    Ok(d) => msg.data = Cow::Owned(d),
                    Err(e) => {
                        let what = format!(
                            "{}: a message on {} at log time {} does not decompress: {e:#}",
                            f.storage.path().display(),
                            msg.channel.topic,
                            msg.log_time
                        );
                        if self.first_undecompressible.is_none() {
                            tracing::warn!("{what} (further ones are counted)");
                            self.first_undecompressible = Some(what);
                        }
                        self.undecompressible += 1;
                        continue;
                    }
                }
            }
            return Ok(Some(msg));
        }
    }

    /// Whether every file was read to its end.
    pub fn finished(&self) -> bool {
        self.files.iter().all(|f| f.done)
    }

    /// The first file that was cut short (or whose database failed part way), and where.
    pub fn truncated(&self) -> Option<String> {
        self.files.iter().find_map(|f| match &f.storage {
            Storage::Mcap(r) => r.truncated().map(str::to_string),
            Storage::Db3(r) => r.truncated().map(str::to_string),
        })
    }

    /// Damaged MCAP chunks skipped, over every file.
    pub fn skipped_chunks(&self) -> Vec<SkippedChunk> {
        self.files
            .iter()
            .flat_map(|f| match &f.storage {
                Storage::Mcap(r) => r.stats().skipped.clone(),
                Storage::Db3(_) => Vec::new(),
            })
            .collect()
    }

    /// The data-section CRC: the first bad one over every MCAP file, else the first file's.
    pub fn data_crc(&self) -> DataCrc {
        let crcs: Vec<DataCrc> = self
            .files
            .iter()
            .filter_map(|f| match &f.storage {
                Storage::Mcap(r) => Some(r.stats().data_crc),
                Storage::Db3(_) => None,
            })
            .collect();
        crcs.iter()
            .copied()
            .find(|c| matches!(c, DataCrc::Bad { .. }))
            .or_else(|| crcs.first().copied())
            .unwrap_or_default()
    }

    /// Messages skipped one by one: sqlite3 rows that cannot be a message, and compressed
    /// messages that do not decompress; with the first one's description.
    pub fn skipped_messages(&self) -> (u64, Option<String>) {
        let mut n = self.undecompressible;
        let mut first = self.first_undecompressible.clone();
        for f in &self.files {
            if let Storage::Db3(r) = &f.storage {
                n += r.skips().total();
                if first.is_none() {
                    first = r.first_skip().map(str::to_string);
                }
            }
        }
        (n, first)
    }

    /// Where metadata.yaml disagrees with what was read: total, per-file and per-topic
    /// message counts. Only known once every file was read to its end (empty before).
    pub fn metadata_mismatches(&self) -> Vec<String> {
        let Some(m) = &self.metadata else {
            return Vec::new();
        };
        if !self.finished() {
            return Vec::new();
        }
        let mut out = Vec::new();
        let (skipped, _) = self.skipped_messages();
        let read: u64 = self.files.iter().map(|f| f.messages).sum::<u64>() + skipped;
        if let Some(n) = m.message_count {
            if n != read {
                out.push(format!(
                    "metadata.yaml says message_count {n}, the files hold {read}"
                ));
            }
        }
        for f in &self.files {
            if let Some(n) = f.listed_count {
                if n != f.messages {
                    out.push(format!(
                        "metadata.yaml says {} holds {n} messages, {} were read",
                        f.storage.path().display(),
                        f.messages
                    ));
                }
            }
        }
        for (topic, n) in &m.topic_counts {
            let got = self.topic_counts.get(topic).copied().unwrap_or(0);
            if got != *n && skipped == 0 {
                out.push(format!(
                    "metadata.yaml says topic {topic} has {n} messages, {got} were read"
                ));
            }
        }
        out
    }

    /// The first integrity failure so far, for strict readers: a file's own (skipped chunk,
    /// bad CRC, orphan messages, truncation), a skipped message, or a metadata mismatch.
    pub fn integrity_problem(&self) -> Option<String> {
        for f in &self.files {
            if let Storage::Mcap(r) = &f.storage {
                if let Some(p) = r.integrity_problem() {
                    return Some(p);
                }
            }
        }
        if let Some(t) = self.truncated() {
            return Some(t);
        }
        if let (n, Some(first)) = self.skipped_messages() {
            return Some(format!("{n} message(s) skipped, first: {first}"));
        }
        self.metadata_mismatches().into_iter().next()
    }
}

/// The `.mcap` and `.db3` files of a directory without metadata.yaml, in name order.
fn list_storage_files(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot list bag directory {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && p.extension().is_some_and(|e| e == "mcap" || e == "db3"))
        .collect();
    files.sort();
    if files.is_empty() {
        bail!(
            "bag directory {} has no {METADATA_FILE} and no .mcap or .db3 file",
            dir.display()
        );
    }
    Ok(files)
}

/// zstd-decompresses one message, refusing output over `limit` bytes (a decompression bomb)
/// without allocating it.
fn decompress_bounded(data: &[u8], limit: usize) -> anyhow::Result<Vec<u8>> {
    let mut out = Vec::new();
    zstd::stream::read::Decoder::new(data)?
        .take(limit as u64 + 1)
        .read_to_end(&mut out)?;
    if out.len() > limit {
        bail!("it decompresses to more than the record-length limit of {limit} bytes");
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bag::{BagWriter, Qos};
    use crate::msgs::Time;

    fn write_mcap(path: &Path, times: &[u64]) {
        let mut w = BagWriter::create(path).unwrap();
        let ch = w.add_topic::<Time>("/t", &Qos::default()).unwrap();
        for &t in times {
            w.write(ch, &Time::default(), t).unwrap();
        }
        w.finish().unwrap();
    }

    fn metadata(files: &[(&str, u64)], total: u64) -> String {
        let rel: String = files.iter().map(|(f, _)| format!("  - {f}\n")).collect();
        let listed: String = files
            .iter()
            .map(|(f, n)| {
                format!(
                    "  - path: {f}\n    starting_time:\n      nanoseconds_since_epoch: 0\n    \
                     duration:\n      nanoseconds: 0\n    message_count: {n}\n"
                )
            })
            .collect();
        format!(
            "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n  \
             duration:\n    nanoseconds: 0\n  starting_time:\n    nanoseconds_since_epoch: 0\n  \
             message_count: {total}\n  topics_with_message_count: []\n  compression_format: ''\n  \
             compression_mode: ''\n  relative_file_paths:\n{rel}  files:\n{listed}"
        )
    }

    #[test]
    fn split_files_merge_by_time_and_the_counts_are_checked() {
        let d = tempfile::tempdir().unwrap();
        write_mcap(&d.path().join("b_0.mcap"), &[10, 30, 50]);
        write_mcap(&d.path().join("b_1.mcap"), &[20, 40]);
        std::fs::write(
            d.path().join("metadata.yaml"),
            metadata(&[("b_1.mcap", 2), ("b_0.mcap", 3)], 5),
        )
        .unwrap();
        let mut s = BagSource::open(d.path(), 1 << 20).unwrap();
        assert_eq!(s.storage_files()[0], d.path().join("b_1.mcap"));
        let times: Vec<u64> = std::iter::from_fn(|| s.next_message().unwrap())
            .map(|m| m.log_time)
            .collect();
        assert_eq!(times, [10, 20, 30, 40, 50]);
        assert!(s.finished());
        assert!(
            s.metadata_mismatches().is_empty(),
            "{:?}",
            s.metadata_mismatches()
        );
        assert!(s.integrity_problem().is_none());

        // A metadata.yaml that lies about the counts: reported once the read ends.
        std::fs::write(
            d.path().join("metadata.yaml"),
            metadata(&[("b_0.mcap", 4), ("b_1.mcap", 2)], 7),
        )
        .unwrap();
        let mut s = BagSource::open(d.path(), 1 << 20).unwrap();
        while s.next_message().unwrap().is_some() {}
        let m = s.metadata_mismatches();
        assert_eq!(m.len(), 2, "{m:?}");
        assert!(
            m[0].contains("message_count 7") && m[0].contains("hold 5"),
            "{m:?}"
        );
        assert!(m[1].contains("b_0.mcap holds 4"), "{m:?}");
        assert!(s.integrity_problem().unwrap().contains("message_count 7"));

        // A listed file that is not there: an error at open naming it.
        std::fs::write(
            d.path().join("metadata.yaml"),
            metadata(&[("b_0.mcap", 3), ("b_2.mcap", 2)], 5),
        )
        .unwrap();
        let e = format!("{:#}", BagSource::open(d.path(), 1 << 20).err().unwrap());
        assert!(
            e.contains("\"b_2.mcap\"") && e.contains("metadata.yaml"),
            "{e}"
        );
    }

    #[test]
    fn a_directory_without_metadata_reads_its_files_in_name_order() {
        let d = tempfile::tempdir().unwrap();
        write_mcap(&d.path().join("a.mcap"), &[5, 6]);
        write_mcap(&d.path().join("b.mcap"), &[1]);
        let mut s = BagSource::open(d.path(), 1 << 20).unwrap();
        let n = std::iter::from_fn(|| s.next_message().unwrap()).count();
        assert_eq!(n, 3);
        let e = tempfile::tempdir().unwrap();
        let err = format!("{:#}", BagSource::open(e.path(), 1 << 20).err().unwrap());
        assert!(
            err.contains("no metadata.yaml and no .mcap or .db3"),
            "{err}"
        );
    }

    #[test]
    fn compressed_messages_are_bounded() {
        let big = vec![0u8; 10_000];
        let z = zstd::bulk::compress(&big, 3).unwrap();
        assert_eq!(decompress_bounded(&z, 10_000).unwrap().len(), 10_000);
        let e = decompress_bounded(&z, 9_999).unwrap_err().to_string();
        assert!(e.contains("9999"), "{e}");
        assert!(decompress_bounded(b"not zstd", 100).is_err());
    }
}
