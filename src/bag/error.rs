//! The replay's error type: what a caller of [`replay`](super::replay) can tell apart. Frames
//! that cannot be used are not errors (they are counted in the summary); these stop a replay.

use crate::pipeline::PipelineError;
use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum BagError {
    /// The options contradict each other or the files (output = input, end before start).
    #[error("{0}")]
    Options(String),
    /// The input cannot be opened or read: not MCAP, corrupt. The reader's message, with its
    /// cause chain.
    #[error("{0:#}")]
    Read(anyhow::Error),
    /// The input failed an integrity check (skipped chunk, bad CRC, truncation) under
    /// [`ReplayOptions::strict`](super::ReplayOptions::strict).
    #[error("input failed an integrity check (strict mode): {0}")]
    Integrity(String),
    /// Nothing could be read from the input.
    #[error("{}", match truncated {
        Some(t) => format!("no messages could be read before the cut: {t}"),
        None => format!("{} contains no messages", path.display()),
    })]
    NoMessages {
        path: PathBuf,
        /// Why the input was cut short, when it was.
        truncated: Option<String>,
    },
    /// No image topic to replay: none in the bag, or not the one asked for. `topics` lists
    /// what the bag has, as `topic (type)`.
    #[error("{}", match topic {
        Some(t) => format!("image topic {t} is not in {} (topics: {topics})", path.display()),
        None => format!(
            "{} has no sensor_msgs/msg/Image or sensor_msgs/msg/CompressedImage topic \
             (topics: {topics})",
            path.display()
        ),
    })]
    NoImageTopic {
        path: PathBuf,
        topic: Option<String>,
        topics: String,
    },
    /// The image topic gave no usable frame: none in range, or every one dropped. The summary
    /// says why, by drop cause.
    #[error(
        "no image of {} in {} could be used: {}",
        .0.image_topic.as_deref().unwrap_or("the image topic"),
        .0.input.display(),
        .0.drop_causes()
    )]
    NoFramesUsed(Box<super::replay::ReplaySummary>),
    /// A selected topic carries another type or encoding than the replay reads.
    #[error("{role} topic {topic} has type {found:?} encoded as {encoding:?}, expected {expected} as cdr")]
    TopicType {
        role: &'static str,
        topic: String,
        found: String,
        encoding: String,
        expected: String,
    },
    /// The engine stopped: the model failed or returned a prediction that does not fit.
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    /// The output bag could not be written or completed.
    #[error("{0:#}")]
    Write(anyhow::Error),
    /// The iceoryx2 publisher could not be created or failed to send.
    #[error("iceoryx2: {0:#}")]
    Ipc(anyhow::Error),
}
