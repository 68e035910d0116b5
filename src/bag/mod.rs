//! ROS 2 bags: a defensive MCAP reader, a reader of rosbag2's sqlite3 storage, rosbag2
//! directories (metadata.yaml, split bags), a writer producing rosbag2-compatible files and
//! directories, and the replay (bag in → pipeline → bag out) behind `dept3r replay`.
//!
//! [`reader::BagReader`] walks the records itself with every length bounded by a record-length
//! limit (an unchecked flipped bit in a length would otherwise ask for a multi-exabyte
//! allocation, which aborts the process). Chunk and data-section CRCs are checked; a damaged
//! chunk is skipped with a warning naming its offset, a broken record length is skipped by
//! resynchronising on the next valid chunk, and a file cut short yields every complete chunk
//! before the cut and reports truncation rather than failure. [`recover::recover`] turns what
//! is readable of a damaged or partial file into a complete bag.

pub mod db3;
pub mod error;
pub mod metadata;
pub mod reader;
pub mod recover;
pub mod replay;
pub mod source;
pub mod synth_bag;
pub mod viewing;
pub mod writer;

pub use error::BagError;
pub use metadata::BagMetadata;
pub use reader::{BagReader, DataCrc, ReadStats, SkippedChunk, DEFAULT_RECORD_LENGTH_LIMIT};
pub use recover::{recover, RecoverSummary};
pub use replay::{replay, ReplayOptions, ReplaySummary};
pub use source::BagSource;
pub use viewing::{ViewingGuide, WrittenTopic};
pub use writer::{is_single_file_output, BagWriter, Qos};
