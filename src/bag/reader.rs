//! Reading ROS 2 MCAP files (or rosbag2 directories holding one) safely.

use anyhow::{bail, Context};
use mcap::records::{self, op, Record};
use mcap::{Channel, Message, Schema};
use std::collections::{HashMap, VecDeque};
use std::fmt;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Largest record or chunk accepted by default: above any legitimate image or cloud message
/// this project meets, far below what would exhaust memory.
pub const DEFAULT_RECORD_LENGTH_LIMIT: usize = 256 << 20;

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// The `.mcap` file of `path`: the path itself, or the single `.mcap` of a directory. A
/// directory without one but with a single partial `.mcap` (`.NAME.mcap.partial-PID`, what a
/// killed writer leaves in its partial bag directory) gives that file, for `bag recover`.
pub fn resolve_mcap(path: &Path) -> anyhow::Result<PathBuf> {
    if !path.is_dir() {
        return Ok(path.to_path_buf());
    }
    let entries: Vec<PathBuf> = std::fs::read_dir(path)
        .with_context(|| format!("cannot list bag directory {}", path.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    let pick = |keep: &dyn Fn(&str) -> bool| -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = entries
            .iter()
            .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(keep))
            .cloned()
            .collect();
        v.sort();
        v
    };
    let mut files = pick(&|n| n.ends_with(".mcap"));
    if files.is_empty() {
        files = pick(&|n| n.starts_with('.') && n.contains(".mcap.partial-"));
    }
    match files.len() {
        1 => Ok(files.remove(0)),
        0 => bail!("bag directory {} contains no .mcap file", path.display()),
        n => bail!(
            "bag directory {} holds {n} .mcap files (a split bag); give one file",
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

/// A chunk (or a loose record) of the input that was skipped, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SkippedChunk {
    /// Byte offset of the record in the file.
    pub offset: u64,
    pub reason: String,
}

impl fmt::Display for SkippedChunk {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "byte {}: {}", self.offset, self.reason)
    }
}

/// The data-section CRC of the DataEnd record, checked against the bytes read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DataCrc {
    Ok,
    /// `computed` is `None` when bytes were skipped, so the sum over the file is not known (the
    /// data section is known to be damaged then).
    Bad {
        stored: u32,
        computed: Option<u32>,
    },
    /// No DataEnd record was reached (truncated file) or it holds 0 (writer without CRCs).
    #[default]
    Absent,
}

impl fmt::Display for DataCrc {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DataCrc::Ok => write!(f, "ok"),
            DataCrc::Bad {
                stored,
                computed: Some(c),
            } => write!(f, "BAD (stored {stored:08x}, computed {c:08x})"),
            DataCrc::Bad {
                stored,
                computed: None,
            } => write!(f, "BAD (stored {stored:08x}, data skipped)"),
            DataCrc::Absent => write!(f, "absent"),
        }
    }
}

/// What the integrity checks found in one file.
#[derive(Debug, Clone, Default)]
pub struct ReadStats {
    /// Chunks (and loose records) skipped, in file order.
    pub skipped: Vec<SkippedChunk>,
    pub data_crc: DataCrc,
    /// Messages whose channel is defined nowhere readable (its chunk was skipped and the file
    /// has no readable summary).
    pub orphan_messages: u64,
}

/// Largest compression name in a chunk header this reader knows (`zstd`, `lz4` or none).
const MAX_COMPRESSION_NAME: usize = 16;
/// Chunk body bytes before the compressed records: start, end, size (u64 each), CRC (u32),
/// compression name length (u32), compressed size (u64), plus the name.
const CHUNK_FIXED: u64 = 8 + 8 + 8 + 4 + 4 + 8;
/// Bytes the resynchronisation needs past a candidate opcode to check its header.
const CANDIDATE_HEAD: usize = 9 + CHUNK_FIXED as usize + MAX_COMPRESSION_NAME;
/// Footer record (opcode, length, two offsets and a CRC) and the closing magic.
const FOOTER_LEN: u64 = 1 + 8 + 8 + 8 + 4 + 8;

/// A linear message reader over one MCAP file that survives damage.
///
/// It walks the records itself, with every length checked against the record-length limit and
/// the bytes left before anything is allocated. Each chunk is decompressed and its CRC checked
/// as a whole before any of its messages is yielded; a chunk that fails (bad CRC, bad
/// compression, bad inner records) is skipped with a warning naming its offset. A record whose
/// length field is impossible is skipped by scanning forward for the next chunk whose header
/// is consistent and whose CRC checks. A file that ends early (a cut, or the partial file of a
/// writer that was killed) yields every complete record before the end and reports truncation.
/// The data-section CRC is checked at the DataEnd record. Channels and schemas come from the
/// data section, and from the summary section when the one defining them was skipped.
pub struct BagReader {
    src: BufReader<File>,
    pos: u64,
    path: PathBuf,
    profile: String,
    size: u64,
    limit: usize,
    /// Running CRC of the data section; `None` once bytes were skipped.
    data_crc: Option<crc32fast::Hasher>,
    in_data: bool,
    done: bool,
    schemas: HashMap<u16, Arc<Schema<'static>>>,
    raw_channels: HashMap<u16, records::Channel>,
    summary_schemas: HashMap<u16, Arc<Schema<'static>>>,
    summary_channels: HashMap<u16, records::Channel>,
    channels: HashMap<u16, Arc<Channel<'static>>>,
    pending: VecDeque<Message<'static>>,
    truncated: Option<String>,
    stats: ReadStats,
}

impl BagReader {
    /// Opens `path` (a `.mcap` or a rosbag2 directory) with a record-length limit.
    pub fn open(path: &Path, record_length_limit: usize) -> anyhow::Result<Self> {
        let file_path = resolve_mcap(path)?;
        let profile = read_profile(&file_path)?;
        let mut file = File::open(&file_path)
            .with_context(|| format!("cannot open {}", file_path.display()))?;
        let size = file.metadata().map(|m| m.len()).unwrap_or(0);
        let (summary_schemas, summary_channels) =
            read_summary_definitions(&mut file, size, record_length_limit).unwrap_or_default();
        file.seek(SeekFrom::Start(0))
            .with_context(|| format!("cannot read {}", file_path.display()))?;
        let mut src = BufReader::with_capacity(1 << 20, file);
        let mut magic = [0u8; 8];
        src.read_exact(&mut magic)
            .with_context(|| format!("cannot read {}", file_path.display()))?;
        let mut crc = crc32fast::Hasher::new();
        crc.update(&magic);
        Ok(BagReader {
            src,
            pos: 8,
            path: file_path,
            profile,
            size,
            limit: record_length_limit,
            data_crc: Some(crc),
            in_data: true,
            done: false,
            schemas: HashMap::new(),
            raw_channels: HashMap::new(),
            summary_schemas,
            summary_channels,
            channels: HashMap::new(),
            pending: VecDeque::new(),
            truncated: None,
            stats: ReadStats::default(),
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
        self.pos
    }

    /// Set once the reader hit the end of a file that was cut short.
    pub fn truncated(&self) -> Option<&str> {
        self.truncated.as_deref()
    }

    /// Skipped chunks and the data CRC so far (complete once [`Self::next_message`] returned
    /// `None`).
    pub fn stats(&self) -> &ReadStats {
        &self.stats
    }

    /// The first integrity failure found so far, for strict readers: a skipped chunk, a bad
    /// data CRC, a message without channel, or truncation.
    pub fn integrity_problem(&self) -> Option<String> {
        let s = &self.stats;
        if let Some(first) = s.skipped.first() {
            return Some(format!(
                "{}: {} chunk(s) skipped, first at {first}",
                self.path.display(),
                s.skipped.len()
            ));
        }
        if matches!(s.data_crc, DataCrc::Bad { .. }) {
            return Some(format!(
                "{}: data section CRC {}",
                self.path.display(),
                s.data_crc
            ));
        }
        if s.orphan_messages > 0 {
            return Some(format!(
                "{}: {} message(s) on channels defined nowhere readable",
                self.path.display(),
                s.orphan_messages
            ));
        }
        self.truncated.clone()
    }

    /// The next message; `Ok(None)` at the end (complete or truncated, see [`Self::truncated`]).
    /// Damage is skipped (see [`Self::stats`]); only I/O failures are errors.
    pub fn next_message(&mut self) -> anyhow::Result<Option<Message<'static>>> {
        loop {
            if let Some(m) = self.pending.pop_front() {
                return Ok(Some(m));
            }
            if self.done {
                return Ok(None);
            }
            self.step().with_context(|| {
                format!(
                    "cannot read {} near byte {} of {}",
                    self.path.display(),
                    self.pos,
                    self.size
                )
            })?;
        }
    }

    /// Reads `buf.len()` bytes; `false` when the file ends first.
    fn read_into(&mut self, buf: &mut [u8]) -> std::io::Result<bool> {
        let mut n = 0;
        while n < buf.len() {
            match self.src.read(&mut buf[n..]) {
                Ok(0) => {
                    self.pos += n as u64;
                    return Ok(false);
                }
                Ok(k) => n += k,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
        self.pos += n as u64;
        Ok(true)
    }

    fn hash(&mut self, b: &[u8]) {
        if let Some(c) = &mut self.data_crc {
            c.update(b);
        }
    }

    fn truncate(&mut self, why: String) {
        tracing::warn!("{why}");
        self.truncated = Some(why);
        self.done = true;
    }

    fn skip_chunk(&mut self, offset: u64, reason: String) {
        tracing::warn!(
            "{}: skipping damaged chunk at byte {offset}: {reason}",
            self.path.display()
        );
        self.stats.skipped.push(SkippedChunk { offset, reason });
        self.data_crc = None;
    }

    /// Reads one record.
    fn step(&mut self) -> std::io::Result<()> {
        let start = self.pos;
        let mut head = [0u8; 9];
        if !self.read_into(&mut head)? {
            let why = if self.pos == start {
                format!(
                    "{} ends after {start} bytes without {}",
                    self.path.display(),
                    if self.in_data {
                        "a data-end record"
                    } else {
                        "a footer"
                    }
                )
            } else {
                format!(
                    "{} ends in the middle of a record header at byte {start}",
                    self.path.display()
                )
            };
            self.truncate(why);
            return Ok(());
        }
        let opcode = head[0];
        let len = u64::from_le_bytes(head[1..9].try_into().expect("8 bytes"));
        let avail = self.size.saturating_sub(self.pos);
        if len > self.limit as u64 || len > avail {
            let why = format!(
                "record length {len} (opcode 0x{opcode:02x}) is impossible ({avail} bytes left, \
                 limit {})",
                self.limit
            );
            // The length fits the limit, only the file is too short: the usual cut, unless a
            // valid chunk follows.
            let cut = len <= self.limit as u64;
            return self.resync_after(start, why, cut);
        }
        // Reserved opcodes do not occur in valid files: the length before was wrong.
        if self.in_data && (opcode == 0 || (0x10..0x80).contains(&opcode)) {
            let why = format!("reserved opcode 0x{opcode:02x}");
            return self.resync_after(start, why, false);
        }
        if !self.in_data {
            // Summary section: the messages are all read; walk to the footer to see the file is
            // complete.
            if opcode == op::FOOTER {
                let mut rest = vec![0u8; len as usize + 8];
                if !self.read_into(&mut rest)? {
                    let why = format!("{} ends inside its footer", self.path.display());
                    self.truncate(why);
                    return Ok(());
                }
                if &rest[len as usize..] != MAGIC {
                    tracing::warn!("{}: no closing MCAP magic", self.path.display());
                }
                self.done = true;
                return Ok(());
            }
            self.src.seek_relative(len as i64)?;
            self.pos += len;
            return Ok(());
        }
        let mut body = vec![0u8; len as usize];
        if !self.read_into(&mut body)? {
            let why = format!(
                "{} ends in the middle of a record after {} of {} bytes",
                self.path.display(),
                self.pos,
                self.size
            );
            self.truncate(why);
            return Ok(());
        }
        if opcode == op::DATA_END {
            self.data_end(&body);
            return Ok(());
        }
        self.hash(&head);
        self.hash(&body);
        match opcode {
            op::CHUNK
                if plausible_chunk(&chunk_head(&head, &body), start, self.size, self.limit)
                    .is_none() =>
            {
                let why = format!(
                    "chunk header disagrees with the record length {len} or holds impossible sizes"
                );
                // The end of this record is not to be trusted either.
                self.resync_after(start, why, false)?;
            }
            op::CHUNK => match decode_chunk(&body, self.limit) {
                Ok(records) => records.into_iter().for_each(|r| self.apply(r)),
                Err(reason) => self.skip_chunk(start, reason),
            },
            op::SCHEMA | op::CHANNEL | op::MESSAGE => match mcap::parse_record(opcode, &body) {
                Ok(r) => self.apply(r.into_owned()),
                Err(e) => {
                    self.skip_chunk(start, format!("bad record (opcode 0x{opcode:02x}): {e}"))
                }
            },
            op::FOOTER => {
                // A footer before the data end is damage: a chunk opcode (0x06) with one bit
                // flipped reads as a footer (0x02).
                self.resync_after(
                    start,
                    "footer before the data-end record".to_string(),
                    false,
                )?;
            }
            _ => {}
        }
        Ok(())
    }

    fn data_end(&mut self, body: &[u8]) {
        self.in_data = false;
        let stored = body
            .get(..4)
            .map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")))
            .unwrap_or(0);
        let computed = self.data_crc.take().map(|c| c.finalize());
        self.stats.data_crc = match computed {
            _ if stored == 0 => DataCrc::Absent,
            Some(c) if c == stored => DataCrc::Ok,
            computed => DataCrc::Bad { stored, computed },
        };
        if let DataCrc::Bad { .. } = self.stats.data_crc {
            tracing::warn!(
                "{}: data section CRC {}",
                self.path.display(),
                self.stats.data_crc
            );
        }
    }

    /// Skips the record at `start`, whose length cannot be trusted, by resuming at the next
    /// valid chunk. When there is none, the file ends there: as a cut when `cut`, else as a
    /// skipped chunk.
    fn resync_after(&mut self, start: u64, why: String, cut: bool) -> std::io::Result<()> {
        let next = if self.in_data {
            self.resync(start + 1)?
        } else {
            None
        };
        match next {
            Some(next) => {
                self.skip_chunk(
                    start,
                    format!("{why}; resumed at the next valid chunk, byte {next}"),
                );
                self.src.seek(SeekFrom::Start(next))?;
                self.pos = next;
            }
            None if cut => {
                let why = format!(
                    "{} ends in the middle of a record after {} bytes (record at byte {start}: \
                     {why})",
                    self.path.display(),
                    self.size
                );
                self.truncate(why);
            }
            None => {
                self.skip_chunk(start, format!("{why}; no valid chunk follows"));
                self.done = true;
            }
        }
        Ok(())
    }

    /// The offset of the first chunk at or after `from` whose header is consistent and whose
    /// content decodes with a matching CRC. Only offsets holding the chunk opcode, a length
    /// within the limit and the file, and a compressed size that adds up to that length are
    /// decoded, so the scan reads the rest of the file about once.
    fn resync(&mut self, from: u64) -> std::io::Result<Option<u64>> {
        let mut buf = vec![0u8; 1 << 20];
        let mut block = from;
        while block < self.size {
            let file = self.src.get_mut();
            file.seek(SeekFrom::Start(block))?;
            let n = read_full_io(file, &mut buf)?;
            if n == 0 {
                break;
            }
            let last = block + n as u64 >= self.size;
            let scan = if last {
                n
            } else {
                n.saturating_sub(CANDIDATE_HEAD).max(1)
            };
            for i in 0..scan {
                if buf.get(i) != Some(&op::CHUNK) {
                    continue;
                }
                let at = block + i as u64;
                let Some(len) = plausible_chunk(&buf[i..n], at, self.size, self.limit) else {
                    continue;
                };
                let mut body = vec![0u8; len as usize];
                let file = self.src.get_mut();
                file.seek(SeekFrom::Start(at + 9))?;
                if read_full_io(file, &mut body)? == body.len()
                    && chunk_crc(&body) != Some(0)
                    && decode_chunk(&body, self.limit).is_ok()
                {
                    return Ok(Some(at));
                }
            }
            if last {
                break;
            }
            block += scan as u64;
        }
        Ok(None)
    }

    fn apply(&mut self, r: Record<'static>) {
        match r {
            Record::Schema { header, data } => {
                self.schemas.insert(header.id, schema(header, data));
            }
            Record::Channel(c) => {
                self.channels.remove(&c.id);
                self.raw_channels.insert(c.id, c);
            }
            Record::Message { header, data } => match self.channel(header.channel_id) {
                Some(channel) => self.pending.push_back(Message {
                    channel,
                    sequence: header.sequence,
                    log_time: header.log_time,
                    publish_time: header.publish_time,
                    data,
                }),
                None => {
                    if self.stats.orphan_messages == 0 {
                        tracing::warn!(
                            "{}: messages on channel {}, which is defined nowhere readable, are \
                             skipped",
                            self.path.display(),
                            header.channel_id
                        );
                    }
                    self.stats.orphan_messages += 1;
                }
            },
            _ => {}
        }
    }

    fn channel(&mut self, id: u16) -> Option<Arc<Channel<'static>>> {
        if let Some(c) = self.channels.get(&id) {
            return Some(c.clone());
        }
        let raw = self
            .raw_channels
            .get(&id)
            .or_else(|| self.summary_channels.get(&id))?;
        let schema = match raw.schema_id {
            0 => None,
            s => self
                .schemas
                .get(&s)
                .or_else(|| self.summary_schemas.get(&s))
                .cloned(),
        };
        let c = Arc::new(Channel {
            id,
            topic: raw.topic.clone(),
            schema,
            message_encoding: raw.message_encoding.clone(),
            metadata: raw.metadata.clone(),
        });
        self.channels.insert(id, c.clone());
        Some(c)
    }
}

fn read_full_io(f: &mut File, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match f.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

fn le_u64(b: &[u8]) -> u64 {
    u64::from_le_bytes(b[..8].try_into().expect("8 bytes"))
}

fn le_u32(b: &[u8]) -> u32 {
    u32::from_le_bytes(b[..4].try_into().expect("4 bytes"))
}

/// The record header and the first bytes of a chunk body, for [`plausible_chunk`].
fn chunk_head(head: &[u8; 9], body: &[u8]) -> Vec<u8> {
    let mut b = head.to_vec();
    b.extend_from_slice(&body[..body.len().min(CANDIDATE_HEAD)]);
    b
}

/// The stored uncompressed CRC of a chunk body, if it is long enough to hold one.
fn chunk_crc(body: &[u8]) -> Option<u32> {
    body.get(24..28).map(le_u32)
}

/// The record length of a chunk record starting at `b[0]` (file offset `at`) when its header
/// is self-consistent: length within the limit and the file, a known compression, and a
/// compressed size that adds up to the length exactly.
fn plausible_chunk(b: &[u8], at: u64, size: u64, limit: usize) -> Option<u64> {
    let len = le_u64(b.get(1..9)?);
    if len < CHUNK_FIXED || len > limit as u64 || len > size.saturating_sub(at + 9) {
        return None;
    }
    let body = b.get(9..)?;
    if le_u64(body.get(16..24)?) > limit as u64 {
        return None;
    }
    let name_len = le_u32(body.get(28..32)?) as usize;
    if name_len > MAX_COMPRESSION_NAME {
        return None;
    }
    let name = body.get(32..32 + name_len)?;
    if !matches!(name, b"" | b"zstd" | b"lz4") {
        return None;
    }
    let compressed = le_u64(body.get(32 + name_len..40 + name_len)?);
    (CHUNK_FIXED
        .checked_add(name_len as u64)?
        .checked_add(compressed)?
        == len)
        .then_some(len)
}

/// Decompresses a chunk and checks its CRC; its records, or why it cannot be used.
///
/// Done here rather than with `mcap::read::ChunkReader`, which trusts the lengths of the inner
/// records (a flipped bit there made it reserve 2^57 bytes and abort): every size is bounded by
/// the chunk's own before anything is allocated.
fn decode_chunk(body: &[u8], limit: usize) -> Result<Vec<Record<'static>>, String> {
    let (header, data) = match mcap::parse_record(op::CHUNK, body) {
        Ok(Record::Chunk { header, data }) => (header, data),
        Ok(_) => return Err("not a chunk".into()),
        Err(e) => return Err(format!("bad chunk header: {e}")),
    };
    if header.uncompressed_size > limit as u64 {
        return Err(format!(
            "uncompressed size {} exceeds the record-length limit {limit}",
            header.uncompressed_size
        ));
    }
    let size = header.uncompressed_size as usize;
    let records: std::borrow::Cow<[u8]> = match header.compression.as_str() {
        "" => data,
        "zstd" => zstd::bulk::decompress(&data, size)
            .map_err(|e| format!("zstd data does not decompress to {size} bytes: {e}"))?
            .into(),
        "lz4" => {
            let mut out = Vec::new();
            lz4::Decoder::new(&data[..])
                .and_then(|d| d.take(size as u64 + 1).read_to_end(&mut out))
                .map_err(|e| format!("lz4 data does not decompress: {e}"))?;
            out.into()
        }
        other => return Err(format!("unsupported compression {other:?}")),
    };
    if records.len() != size {
        return Err(format!(
            "decompresses to {} bytes, the header says {size}",
            records.len()
        ));
    }
    if header.uncompressed_crc != 0 {
        let computed = crc32fast::hash(&records);
        if computed != header.uncompressed_crc {
            return Err(format!(
                "CRC mismatch (stored {:08x}, computed {computed:08x})",
                header.uncompressed_crc
            ));
        }
    }
    let mut out = Vec::new();
    let mut i = 0usize;
    while i < records.len() {
        let left = records.len() - i;
        if left < 9 {
            return Err(format!("inner record header cut at {i} of {size}"));
        }
        let opcode = records[i];
        let len = le_u64(&records[i + 1..i + 9]);
        if len > (left - 9) as u64 {
            return Err(format!(
                "inner record at {i} announces {len} bytes, {} left",
                left - 9
            ));
        }
        let b = &records[i + 9..i + 9 + len as usize];
        if matches!(opcode, op::SCHEMA | op::CHANNEL | op::MESSAGE) {
            let r = mcap::parse_record(opcode, b)
                .map_err(|e| format!("bad inner record (opcode 0x{opcode:02x}) at {i}: {e}"))?;
            out.push(r.into_owned());
        }
        i += 9 + len as usize;
    }
    Ok(out)
}

type Definitions = (
    HashMap<u16, Arc<Schema<'static>>>,
    HashMap<u16, records::Channel>,
);

/// The schemas and channels of the summary section, for messages whose definitions were in a
/// skipped chunk. `None` when the file has no readable footer or summary.
fn read_summary_definitions(file: &mut File, size: u64, limit: usize) -> Option<Definitions> {
    if size < 8 + FOOTER_LEN {
        return None;
    }
    let footer_at = size - FOOTER_LEN;
    file.seek(SeekFrom::Start(footer_at)).ok()?;
    let mut footer = [0u8; FOOTER_LEN as usize];
    file.read_exact(&mut footer).ok()?;
    if footer[0] != op::FOOTER || le_u64(&footer[1..9]) != 20 || &footer[29..] != MAGIC {
        return None;
    }
    let summary_start = le_u64(&footer[9..17]);
    if summary_start < 8 || summary_start >= footer_at || footer_at - summary_start > limit as u64 {
        return None;
    }
    file.seek(SeekFrom::Start(summary_start)).ok()?;
    let mut buf = vec![0u8; (footer_at - summary_start) as usize];
    file.read_exact(&mut buf).ok()?;
    let (mut schemas, mut channels) = (HashMap::new(), HashMap::new());
    let mut i = 0usize;
    while i + 9 <= buf.len() {
        let opcode = buf[i];
        let len = le_u64(&buf[i + 1..i + 9]);
        if len > (buf.len() - i - 9) as u64 {
            break;
        }
        let body = &buf[i + 9..i + 9 + len as usize];
        match mcap::parse_record(opcode, body).map(Record::into_owned) {
            Ok(Record::Schema { header, data }) => {
                schemas.insert(header.id, schema(header, data));
            }
            Ok(Record::Channel(c)) => {
                channels.insert(c.id, c);
            }
            _ => {}
        }
        i += 9 + len as usize;
    }
    Some((schemas, channels))
}

/// The schema a Schema record defines, shared by the channels that name it.
fn schema(
    header: records::SchemaHeader,
    data: std::borrow::Cow<'static, [u8]>,
) -> Arc<Schema<'static>> {
    Arc::new(Schema {
        id: header.id,
        name: header.name,
        encoding: header.encoding,
        data,
    })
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
                let n = drain(&mut r).unwrap();
                assert!(n <= 50, "flip at {i}: {n} messages");
                if r.integrity_problem().is_some() {
                    errors += 1;
                }
            }
        }
        // Nearly every flip is in a chunk or the summary; all in chunks must be detected.
        assert!(errors > 0, "no flipped bit was detected");
    }

    #[test]
    fn a_flip_inside_a_chunk_is_always_detected() {
        let d = tempfile::tempdir().unwrap();
        let p = small_bag(d.path());
        let bytes = std::fs::read(&p).unwrap();
        let header_len = u64::from_le_bytes(bytes[9..17].try_into().unwrap()) as usize;
        let chunk = 8 + 9 + header_len;
        assert_eq!(bytes[chunk], op::CHUNK);
        let len = u64::from_le_bytes(bytes[chunk + 1..chunk + 9].try_into().unwrap()) as usize;
        let bad = d.path().join("bad.mcap");
        for i in (chunk..chunk + 9 + len).step_by(5) {
            let mut b = bytes.clone();
            b[i] ^= 0x04;
            std::fs::write(&bad, &b).unwrap();
            let mut r = BagReader::open(&bad, 1 << 20).unwrap();
            let n = drain(&mut r).unwrap();
            // The chunk CRC covers the records, the data-section CRC every byte.
            assert!(
                r.integrity_problem().is_some(),
                "flip at {i} undetected ({n} read)"
            );
        }
    }

    #[test]
    fn the_data_crc_is_checked() {
        let d = tempfile::tempdir().unwrap();
        let p = small_bag(d.path());
        let mut r = BagReader::open(&p, 1 << 20).unwrap();
        drain(&mut r).unwrap();
        assert_eq!(r.stats().data_crc, DataCrc::Ok);
        assert!(r.integrity_problem().is_none());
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
