//! Reading rosbag2's sqlite3 storage (`.db3`, Humble's default).
//!
//! The schema rosbag2_storage_sqlite3 writes: `topics(id, name, type, serialization_format,
//! offered_qos_profiles[, type_description_hash])` and `messages(id, topic_id, timestamp,
//! data)`, read here in timestamp order as rosbag2's player does. Jazzy also stores each
//! type's definition (`message_definitions`); it is carried as the schema when present.
//!
//! Nothing here trusts the file: a file that is not SQLite, or lacks the tables, is an error
//! naming the file and what is missing; a message on a topic id the topics table lacks, with
//! a negative timestamp, with data that is not a blob, or with a blob over the record-length
//! limit is skipped and counted (the blob's length is asked of SQLite before its bytes are);
//! a database that turns out damaged part way through ends the read like a cut MCAP file:
//! what came before is kept and [`Db3Reader::truncated`] says where it stopped.

use anyhow::{bail, Context};
use mcap::{Channel, Message, Schema};
use rusqlite::{Connection, OpenFlags};
use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;

/// The 16 bytes every SQLite 3 database starts with.
pub const SQLITE_MAGIC: &[u8; 16] = b"SQLite format 3\0";

/// Messages read ahead of the consumer: bounds the memory of the reading thread to this many
/// records of at most the record-length limit each.
const READ_AHEAD: usize = 8;

/// Counted skips of a `.db3` read.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Db3Skips {
    /// Messages whose `topic_id` is not in the topics table.
    pub unknown_topic: u64,
    /// Messages whose data is larger than the record-length limit.
    pub too_large: u64,
    /// Messages with a negative timestamp or data that is not a blob.
    pub malformed: u64,
}

impl Db3Skips {
    pub fn total(&self) -> u64 {
        self.unknown_topic + self.too_large + self.malformed
    }
}

/// Why a row was skipped, with the offending value.
enum Skip {
    UnknownTopic(i64),
    TooLarge(i64),
    Malformed(String),
}

enum Item {
    Message(Message<'static>),
    Skip {
        row: i64,
        why: Skip,
    },
    /// The database failed part way (damaged page, I/O error).
    Failed(String),
}

/// A streaming reader of one rosbag2 `.db3` file: a thread owns the SQLite connection and
/// hands over messages through a short bounded queue.
pub struct Db3Reader {
    path: PathBuf,
    rx: Receiver<Item>,
    skips: Db3Skips,
    truncated: Option<String>,
    first_skip: Option<String>,
    messages: u64,
    total_messages: u64,
}

/// Whether `path` starts as an SQLite database does.
pub fn is_sqlite(path: &Path) -> bool {
    let mut head = [0u8; 16];
    std::fs::File::open(path)
        .and_then(|mut f| f.read_exact(&mut head))
        .is_ok()
        && &head == SQLITE_MAGIC
}

impl Db3Reader {
    /// Opens `path` read-only and reads its topics; messages longer than `record_length_limit`
    /// bytes are skipped and counted.
    pub fn open(path: &Path, record_length_limit: usize) -> anyhow::Result<Self> {
        if !is_sqlite(path) {
            bail!(
                "{} is not an SQLite database (no \"SQLite format 3\" header)",
                path.display()
            );
        }
        let conn = Connection::open_with_flags(
            path,
            OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
        )
        .with_context(|| format!("cannot open {}", path.display()))?;
        let channels = read_topics(&conn).with_context(|| {
            format!(
                "{} is not a rosbag2 sqlite3 bag (topics table)",
                path.display()
            )
        })?;
        let total_messages: i64 = conn
            .query_row("SELECT count(*) FROM messages", [], |r| r.get(0))
            .with_context(|| {
                format!(
                    "{} is not a rosbag2 sqlite3 bag (messages table)",
                    path.display()
                )
            })?;
        let limit = i64::try_from(record_length_limit).unwrap_or(i64::MAX);
        let (tx, rx) = sync_channel(READ_AHEAD);
        let name = path.display().to_string();
        std::thread::Builder::new()
            .name("db3-reader".into())
            .spawn(move || stream_messages(conn, channels, limit, tx))
            .with_context(|| format!("cannot start the reader of {name}"))?;
        Ok(Db3Reader {
            path: path.to_path_buf(),
            rx,
            skips: Db3Skips::default(),
            truncated: None,
            first_skip: None,
            messages: 0,
            total_messages: u64::try_from(total_messages).unwrap_or(0),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Rows of the messages table (progress).
    pub fn total_messages(&self) -> u64 {
        self.total_messages
    }

    /// Messages handed out so far.
    pub fn messages(&self) -> u64 {
        self.messages
    }

    pub fn skips(&self) -> &Db3Skips {
        &self.skips
    }

    /// The first skipped message, with its reason.
    pub fn first_skip(&self) -> Option<&str> {
        self.first_skip.as_deref()
    }

    /// Set when the database failed part way; the messages before were handed out.
    pub fn truncated(&self) -> Option<&str> {
        self.truncated.as_deref()
    }

    /// The next message in timestamp order; `None` at the end or after a failure.
    pub fn next_message(&mut self) -> Option<Message<'static>> {
        loop {
            match self.rx.recv() {
                Ok(Item::Message(m)) => {
                    self.messages += 1;
                    return Some(m);
                }
                Ok(Item::Skip { row, why }) => {
                    let why = match why {
                        Skip::UnknownTopic(t) => {
                            self.skips.unknown_topic += 1;
                            format!("topic_id {t} is not in the topics table")
                        }
                        Skip::TooLarge(n) => {
                            self.skips.too_large += 1;
                            format!("{n} bytes of data, over the record-length limit")
                        }
                        Skip::Malformed(w) => {
                            self.skips.malformed += 1;
                            w
                        }
                    };
                    if self.first_skip.is_none() {
                        let first =
                            format!("{}: message id {row} skipped: {why}", self.path.display());
                        tracing::warn!("{first} (further skips are counted)");
                        self.first_skip = Some(first);
                    }
                }
                Ok(Item::Failed(e)) => {
                    let t = format!(
                        "{}: database unreadable after {} messages: {e}",
                        self.path.display(),
                        self.messages
                    );
                    tracing::warn!("{t}");
                    self.truncated = Some(t);
                    return None;
                }
                Err(_) => return None,
            }
        }
    }
}

/// The topics table as channels (schema: the type, with Jazzy's stored definition if any).
fn read_topics(conn: &Connection) -> anyhow::Result<HashMap<i64, Arc<Channel<'static>>>> {
    let definitions = read_definitions(conn);
    let mut stmt = conn
        .prepare("SELECT id, name, type, serialization_format, offered_qos_profiles FROM topics")?;
    let mut rows = stmt.query([])?;
    let mut channels = HashMap::new();
    let mut next_id: u16 = 1;
    while let Some(r) = rows.next()? {
        let id: i64 = r.get(0)?;
        let name: String = r.get(1)?;
        let type_name: String = r.get(2)?;
        let format: String = r.get(3)?;
        let qos: Option<String> = r.get(4).unwrap_or(None);
        let (encoding, data) = match definitions.get(&type_name) {
            Some((enc, text)) => (enc.clone(), text.clone().into_bytes()),
            None => ("ros2msg".to_string(), Vec::new()),
        };
        let mut metadata = BTreeMap::new();
        if let Some(q) = qos {
            metadata.insert("offered_qos_profiles".to_string(), q);
        }
        let channel = Arc::new(Channel {
            id: next_id,
            topic: name,
            schema: Some(Arc::new(Schema {
                id: next_id,
                name: type_name,
                encoding,
                data: Cow::Owned(data),
            })),
            message_encoding: format,
            metadata,
        });
        next_id = next_id.checked_add(1).context("more than 65535 topics")?;
        if channels.insert(id, channel).is_some() {
            bail!("topic id {id} appears twice");
        }
    }
    Ok(channels)
}

/// Jazzy's `message_definitions(topic_type, encoding, encoded_message_definition, ...)`, by
/// type; empty when the table is absent (Humble) or unreadable.
fn read_definitions(conn: &Connection) -> HashMap<String, (String, String)> {
    let mut out = HashMap::new();
    let Ok(mut stmt) = conn.prepare(
        "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions",
    ) else {
        return out;
    };
    let Ok(rows) = stmt.query_map([], |r| {
        Ok((
            r.get::<_, String>(0)?,
            r.get::<_, String>(1)?,
            r.get::<_, String>(2)?,
        ))
    }) else {
        return out;
    };
    for (t, enc, def) in rows.flatten() {
        if !def.is_empty() {
            out.insert(t, (enc, def));
        }
    }
    out
}

fn stream_messages(
    conn: Connection,
    channels: HashMap<i64, Arc<Channel<'static>>>,
    limit: i64,
    tx: std::sync::mpsc::SyncSender<Item>,
) {
    let run = || -> rusqlite::Result<()> {
        // The blob is selected only when its length (known to SQLite without reading it) fits.
        let mut stmt = conn.prepare(
            "SELECT id, topic_id, timestamp, length(data), typeof(data), \
             CASE WHEN typeof(data) = 'blob' AND length(data) <= ?1 THEN data END \
             FROM messages ORDER BY timestamp, id",
        )?;
        let mut rows = stmt.query([limit])?;
        let mut sequence = 0u32;
        while let Some(r) = rows.next()? {
            let row: i64 = r.get(0).unwrap_or(-1);
            let topic_id: Option<i64> = r.get(1).unwrap_or(None);
            let timestamp: Option<i64> = r.get(2).unwrap_or(None);
            let len: i64 = r.get::<_, Option<i64>>(3).unwrap_or(None).unwrap_or(0);
            let kind: String = r.get(4)?;
            let skip = |why| Item::Skip { row, why };
            let item = match (topic_id.and_then(|t| channels.get(&t)), timestamp) {
                (None, _) => skip(Skip::UnknownTopic(topic_id.unwrap_or(-1))),
                (Some(_), None) => skip(Skip::Malformed("no timestamp".into())),
                (Some(_), Some(t)) if t < 0 => skip(Skip::Malformed(format!("timestamp {t}"))),
                (Some(_), Some(_)) if kind != "blob" => {
                    skip(Skip::Malformed(format!("data of type {kind}, not a blob")))
                }
                (Some(channel), Some(t)) => match r.get_ref(5)?.as_blob_or_null()? {
                    None => skip(Skip::TooLarge(len)),
                    Some(data) => {
                        let m = Message {
                            channel: channel.clone(),
                            sequence,
                            log_time: t as u64,
                            publish_time: t as u64,
                            data: Cow::Owned(data.to_vec()),
                        };
                        sequence = sequence.wrapping_add(1);
                        Item::Message(m)
                    }
                },
            };
            if tx.send(item).is_err() {
                // The consumer is gone: stop reading.
                return Ok(());
            }
        }
        Ok(())
    };
    if let Err(e) = run() {
        let _ = tx.send(Item::Failed(e.to_string()));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn make(path: &Path, extra: &str) {
        let c = Connection::open(path).unwrap();
        c.execute_batch(
            "CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL, \
             serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);
             CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, \
             timestamp INTEGER NOT NULL, data BLOB NOT NULL);
             INSERT INTO topics VALUES (1, '/a', 'std_msgs/msg/String', 'cdr', '');
             INSERT INTO messages VALUES (1, 1, 30, x'0102');
             INSERT INTO messages VALUES (2, 1, 10, x'03');",
        )
        .unwrap();
        if !extra.is_empty() {
            c.execute_batch(extra).unwrap();
        }
    }

    fn read_all(r: &mut Db3Reader) -> Vec<(u64, Vec<u8>)> {
        std::iter::from_fn(|| r.next_message())
            .map(|m| (m.log_time, m.data.to_vec()))
            .collect()
    }

    #[test]
    fn messages_come_in_timestamp_order_with_their_topic() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("b.db3");
        make(&p, "");
        let mut r = Db3Reader::open(&p, 1 << 20).unwrap();
        assert_eq!(r.total_messages(), 2);
        let first = r.next_message().unwrap();
        assert_eq!(first.channel.topic, "/a");
        assert_eq!(first.channel.message_encoding, "cdr");
        assert_eq!(
            first.channel.schema.as_ref().unwrap().name,
            "std_msgs/msg/String"
        );
        assert_eq!((first.log_time, first.data.to_vec()), (10, vec![3]));
        assert_eq!(read_all(&mut r), vec![(30, vec![1, 2])]);
        assert_eq!(r.skips().total(), 0);
        assert!(r.truncated().is_none());
    }

    #[test]
    fn bad_rows_are_counted_skips() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("b.db3");
        make(
            &p,
            "INSERT INTO messages VALUES (3, 9, 20, x'04');
             INSERT INTO messages VALUES (4, 1, 21, x'0505050505');
             INSERT INTO messages VALUES (5, 1, 22, 'text');",
        );
        let mut r = Db3Reader::open(&p, 4).unwrap();
        assert_eq!(read_all(&mut r), vec![(10, vec![3]), (30, vec![1, 2])]);
        assert_eq!(
            *r.skips(),
            Db3Skips {
                unknown_topic: 1,
                too_large: 1,
                malformed: 1
            }
        );
        assert!(
            r.first_skip()
                .unwrap()
                .contains("message id 3 skipped: topic_id 9"),
            "{:?}",
            r.first_skip()
        );
    }

    #[test]
    fn not_a_bag_is_an_error_naming_the_file_and_the_table() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("x.db3");
        std::fs::write(&p, b"hello, not a database").unwrap();
        let e = format!("{:#}", Db3Reader::open(&p, 1 << 20).err().unwrap());
        assert!(
            e.contains("x.db3") && e.contains("not an SQLite database"),
            "{e}"
        );
        let q = d.path().join("y.db3");
        Connection::open(&q)
            .unwrap()
            .execute_batch("CREATE TABLE other(x INTEGER);")
            .unwrap();
        let e = format!("{:#}", Db3Reader::open(&q, 1 << 20).err().unwrap());
        assert!(e.contains("y.db3") && e.contains("topics"), "{e}");
        let r = d.path().join("z.db3");
        Connection::open(&r)
            .unwrap()
            .execute_batch(
                "CREATE TABLE topics(id INTEGER, name TEXT, type TEXT, serialization_format TEXT, \
                 offered_qos_profiles TEXT);",
            )
            .unwrap();
        let e = format!("{:#}", Db3Reader::open(&r, 1 << 20).err().unwrap());
        assert!(e.contains("messages"), "{e}");
    }

    #[test]
    fn a_database_damaged_past_its_header_ends_the_read_without_panic() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("b.db3");
        let rows: String = (0..400)
            .map(|i| {
                format!(
                    "INSERT INTO messages VALUES ({}, 1, {i}, randomblob(200));",
                    i + 10
                )
            })
            .collect();
        make(&p, &rows);
        let mut bytes = std::fs::read(&p).unwrap();
        // Overwrite every page after the first two (schema) with garbage.
        let page = 4096.min(bytes.len() / 4);
        for b in bytes[2 * page..].iter_mut() {
            *b = 0xA5;
        }
        std::fs::write(&p, &bytes).unwrap();
        match Db3Reader::open(&p, 1 << 20) {
            Err(e) => assert!(format!("{e:#}").contains("b.db3"), "{e:#}"),
            Ok(mut r) => {
                let n = read_all(&mut r).len();
                assert!(n < 402, "{n}");
                assert!(r.truncated().is_some() || r.skips().total() > 0 || n == 0);
            }
        }
    }
}
