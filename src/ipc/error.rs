//! The errors of the zero-copy outputs, by kind: a caller can tell a name iceoryx2 refuses
//! from a service another process created with other settings, a failed transfer or a payload
//! that does not fit its layout. iceoryx2's own errors carry no data worth keeping beyond their
//! text, so `detail` holds that text.

/// What went wrong on an iceoryx2 output or input.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// A node or service name that iceoryx2 refuses.
    #[error("invalid iceoryx2 {what} name {name:?}: {detail}")]
    InvalidName {
        what: &'static str,
        name: String,
        detail: String,
    },
    /// A service could not be opened or created; on a type or QoS mismatch the detail names
    /// this side's and the existing service's settings.
    #[error("cannot open {what} service {service}: {detail}")]
    Service {
        what: &'static str,
        service: String,
        detail: String,
    },
    /// A port (publisher, notifier, subscriber, listener) or a WaitSet could not be created.
    #[error("cannot create a {what} on {service}: {detail}")]
    Port {
        what: &'static str,
        service: String,
        detail: String,
    },
    /// Loaning, sending, receiving or waiting failed.
    #[error("{op} on {service} failed: {detail}")]
    Transfer {
        op: &'static str,
        service: String,
        detail: String,
    },
    /// Writing a sample's payload failed.
    #[error("writing a sample of {service}: {source}")]
    Payload {
        service: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// A destination buffer of the wrong size for the tracks layout.
    #[error("tracks: destination holds {have} floats, the layout needs {want} ({tracks} tracks of {per_track})")]
    TracksLayout {
        have: usize,
        want: usize,
        tracks: usize,
        per_track: usize,
    },
    /// Nothing arrived on a service before its deadline.
    #[error("no event on {0}")]
    NoEvent(String),
    /// Listing or cleaning up the iceoryx2 nodes of this host failed.
    #[error("cannot list iceoryx2 nodes: {0}")]
    Nodes(String),
}

/// The result of the ipc functions.
pub type Result<T> = std::result::Result<T, IpcError>;
