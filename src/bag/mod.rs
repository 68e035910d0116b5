//! ROS 2 MCAP bags: a defensive reader, a writer producing rosbag2-compatible files, and the
//! replay (bag in → pipeline → bag out) behind `dept3r replay`.
//!
//! Reading uses `mcap::io::MessageReader` with a record-length limit: without it a single
//! flipped bit in a record or chunk length makes the crate attempt a multi-exabyte allocation,
//! which aborts the process (not a catchable panic). With the limit, corruption is an error.
//! A file cut short yields every complete record before the cut, then an end-of-file error,
//! which [`reader::BagReader`] reports as truncation rather than failure.

pub mod error;
pub mod reader;
pub mod replay;
pub mod synth_bag;
pub mod writer;

pub use error::BagError;
pub use reader::{BagReader, DEFAULT_RECORD_LENGTH_LIMIT};
pub use replay::{replay, ReplayOptions, ReplaySummary};
pub use writer::{BagWriter, Qos};
