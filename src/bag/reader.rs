//! Reading ROS 2 MCAP files (or rosbag2 directories holding one) safely.

use anyhow::{bail, Context};
use mcap::sans_io::LinearReaderOptions;
use mcap::{McapError, Message};
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// Largest record or chunk accepted by default: above any legitimate image or cloud message
/// this project meets, far below what would exhaust memory.
pub const DEFAULT_RECORD_LENGTH_LIMIT: usize = 256 << 20;

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// The `.mcap` file of `path`: the path itself, or the single `.mcap` of a rosbag2 directory.
pub fn resolve_mcap(path: &Path) -> anyhow::Result<PathBuf> {
    if !path.is_dir() {
        return Ok(path.to_path_buf());
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(path)
        .with_context(|| format!("cannot list bag directory {}", path.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    match files.len() {
        1 => Ok(files.remove(0)),
        0 => bail!("bag directory {} contains no .mcap file", path.display()),
        n => bail!(
            "bag directory {} holds {n} .mcap files (a split bag); replay one file at a time",
            path.display()
        ),
    }
}

/// Reads the profile string of the MCAP header record (`ros2` for rosbag2 files).
pub fn read_profile(path: &Path) -> anyhow::Result<String> {
    let mut f = File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut head = [0u8; 8 + 1 + 8 + 4];
    let n = read_full(&mut f, &mut head)?;
    if n < 8 || &head[..8] != MAGIC {
        bail!(
            "{} is not an MCAP file (starts with {:02x?})",
            path.display(),
            &head[..n.min(8)]
        );
    }
    if n < head.len() || head[8] != 0x01 {
        bail!(
            "{} has no MCAP header record after the magic",
            path.display()
        );
    }
    let len = u32::from_le_bytes([head[17], head[18], head[19], head[20]]) as usize;
    if len > 4096 {
        bail!("{}: implausible MCAP profile length {len}", path.display());
    }
    let mut profile = vec![0u8; len];
    if read_full(&mut f, &mut profile)? < len {
        bail!("{}: file ends inside the MCAP header", path.display());
    }
    String::from_utf8(profile).with_context(|| format!("{}: profile is not UTF-8", path.display()))
}

fn read_full(f: &mut File, buf: &mut [u8]) -> anyhow::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match f.read(&mut buf[n..])? {
            0 => break,
            k => n += k,
        }
    }
    Ok(n)
}

/// Counts the bytes read, for the progress bar.
struct Counting<R> {
    inner: R,
    count: Arc<AtomicU64>,
}

impl<R: Read> Read for Counting<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.count.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
}

/// A linear message reader over one MCAP file.
pub struct BagReader {
    inner: mcap::io::MessageReader<Counting<BufReader<File>>>,
    path: PathBuf,
    profile: String,
    size: u64,
    read: Arc<AtomicU64>,
    truncated: Option<String>,
}

impl BagReader {
    /// Opens `path` (a `.mcap` or a rosbag2 directory) with a record-length limit.
    pub fn open(path: &Path, record_length_limit: usize) -> anyhow::Result<Self> {
        let file_path = resolve_mcap(path)?;
        let profile = read_profile(&file_path)?;
        let file = File::open(&file_path)
            .with_context(|| format!("cannot open {}", file_path.display()))?;
        let size = file.metadata().map(|m| m.len()).unwrap_or(0);
        let read = Arc::new(AtomicU64::new(0));
        let counting = Counting {
            inner: BufReader::with_capacity(1 << 20, file),
            count: read.clone(),
        };
        let opts = LinearReaderOptions::default().with_record_length_limit(record_length_limit);
        Ok(BagReader {
            inner: mcap::io::MessageReader::new_with_options(counting, opts),
            path: file_path,
            profile,
            size,
            read,
            truncated: None,
        })
    }

    /// The `.mcap` file being read.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The header profile (`ros2` for rosbag2).
    pub fn profile(&self) -> &str {
        &self.profile
    }

    /// File size in bytes.
    pub fn size(&self) -> u64 {
        self.size
    }

    /// Bytes consumed so far.
    pub fn bytes_read(&self) -> u64 {
        self.read.load(Ordering::Relaxed)
    }

    /// Set once the reader hit the end of a file that was cut short.
    pub fn truncated(&self) -> Option<&str> {
        self.truncated.as_deref()
    }

    /// The next message; `Ok(None)` at the end (complete or truncated, see [`Self::truncated`]).
    /// Corrupt data is an error naming the file and the byte offset reached.
    pub fn next_message(&mut self) -> anyhow::Result<Option<Message<'static>>> {
        match self.inner.next() {
            None => Ok(None),
            Some(Ok(m)) => Ok(Some(m)),
            Some(Err(e)) if is_truncation(&e) => {
                self.truncated = Some(format!(
                    "{} ends in the middle of a record after {} of {} bytes ({e})",
                    self.path.display(),
                    self.bytes_read(),
                    self.size
                ));
                Ok(None)
            }
            Some(Err(e)) => Err(anyhow::anyhow!(
                "{} is corrupt near byte {} of {}: {e}",
                self.path.display(),
                self.bytes_read(),
                self.size
            )),
        }
    }
}

fn is_truncation(e: &McapError) -> bool {
    match e {
        McapError::UnexpectedEof => true,
        McapError::Io(io) => io.kind() == std::io::ErrorKind::UnexpectedEof,
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bag::writer::{BagWriter, Qos};
    use crate::msgs::Time;

    fn small_bag(dir: &Path) -> PathBuf {
        let p = dir.join("b.mcap");
        let mut w = BagWriter::create(&p).unwrap();
        let ch = w.add_topic::<Time>("/t", &Qos::default()).unwrap();
        for i in 0..50 {
            w.write(ch, &Time { sec: i, nanosec: 0 }, i as u64 * 1000)
                .unwrap();
        }
        w.finish().unwrap();
        p
    }

    fn drain(r: &mut BagReader) -> anyhow::Result<usize> {
        let mut n = 0;
        while r.next_message()?.is_some() {
            n += 1;
        }
        Ok(n)
    }

    #[test]
    fn reads_back_with_profile() {
        let d = tempfile::tempdir().unwrap();
        let p = small_bag(d.path());
        let mut r = BagReader::open(&p, DEFAULT_RECORD_LENGTH_LIMIT).unwrap();
        assert_eq!(r.profile(), "ros2");
        assert_eq!(drain(&mut r).unwrap(), 50);
        assert!(r.truncated().is_none());
        // A directory with the file works too.
        assert_eq!(resolve_mcap(d.path()).unwrap(), p);
    }

    #[test]
    fn truncation_is_reported_not_fatal_at_every_cut() {
        let d = tempfile::tempdir().unwrap();
        let p = small_bag(d.path());
        let bytes = std::fs::read(&p).unwrap();
        let cut = d.path().join("cut.mcap");
        for len in (30..bytes.len() - 1).step_by(7) {
            std::fs::write(&cut, &bytes[..len]).unwrap();
            let mut r = BagReader::open(&cut, DEFAULT_RECORD_LENGTH_LIMIT).unwrap();
            match drain(&mut r) {
                Ok(n) => assert!(n <= 50 && (r.truncated().is_some() || n == 50), "cut {len}"),
                Err(e) => panic!("cut at {len}: {e}"),
            }
        }
    }

    #[test]
    fn bit_flips_never_abort() {
        let d = tempfile::tempdir().unwrap();
        let p = small_bag(d.path());
        let bytes = std::fs::read(&p).unwrap();
        let bad = d.path().join("bad.mcap");
        let mut errors = 0;
        for i in (8..bytes.len()).step_by(3) {
            let mut b = bytes.clone();
            b[i] ^= 0x80;
            std::fs::write(&bad, &b).unwrap();
            if let Ok(mut r) = BagReader::open(&bad, 1 << 20) {
                if drain(&mut r).is_err() {
                    errors += 1;
                }
            }
        }
        assert!(errors > 0, "no flipped bit was detected");
    }

    #[test]
    fn non_mcap_files_are_errors() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("x.mcap");
        std::fs::write(&p, b"hello world, not a bag").unwrap();
        let e = BagReader::open(&p, 1 << 20).err().unwrap();
        assert!(e.to_string().contains("not an MCAP file"), "{e}");
        std::fs::write(&p, b"").unwrap();
        assert!(BagReader::open(&p, 1 << 20).is_err());
    }
}
