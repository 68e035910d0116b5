//! Consuming an output: a subscriber plus a listener on the paired event service, waited on in
//! a WaitSet with a deadline so that a silent or dead publisher is reported instead of blocking
//! forever.

use super::error::{IpcError, Result};
use super::header::{OutputHeader, OutputMeta, LAYOUT_VERSION};
use super::{event_id, open_event, open_pubsub};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::waitset::WaitSetRunResult;
use std::collections::VecDeque;
use std::ops::ControlFlow;
use std::time::Duration;

/// A received sample, checked against its header: the payload holds exactly
/// `width * height * floats_per_point` floats of this layout version. Dropping it hands the
/// shared memory back (at most `qos::SUBSCRIBER_MAX_BORROWED_SAMPLES` can be held).
pub struct OutputSample<H: OutputHeader> {
    sample: Sample<ipc::Service, [f32], H>,
}

impl<H: OutputHeader> OutputSample<H> {
    pub fn meta(&self) -> &OutputMeta {
        self.sample.user_header().meta()
    }

    /// The floats, in shared memory (no copy).
    pub fn payload(&self) -> &[f32] {
        self.sample.payload()
    }

    /// The `floats_per_point` values of point `i`, if there is one.
    pub fn point(&self, i: usize) -> Option<&[f32]> {
        let n = self.meta().floats_per_point as usize;
        self.payload().get(i * n..(i + 1) * n)
    }
}

impl<H: OutputHeader> std::fmt::Debug for OutputSample<H> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OutputSample")
            .field("meta", self.meta())
            .field("floats", &self.payload().len())
            .finish()
    }
}

/// What a wait returns.
#[derive(Debug)]
pub enum Event<H: OutputHeader> {
    Sample(OutputSample<H>),
    /// No sample within the deadline.
    Silent(Duration),
    /// A publisher appeared on the service.
    PublisherCreated,
    /// A publisher left cleanly.
    PublisherLeft,
    /// A publisher's process died (reported once its stale resources were removed, by this
    /// subscriber after a missed deadline or by any other process).
    PublisherDead,
    /// A sample whose header disagrees with its payload or with this side's layout; skipped.
    Invalid(String),
    /// SIGINT or SIGTERM arrived while waiting (only with
    /// [`OutputSubscriber::handle_termination`]).
    Terminated,
}

/// Subscriber to one output service.
pub struct OutputSubscriber<H: OutputHeader> {
    name: String,
    subscriber: Subscriber<ipc::Service, [f32], H>,
    listener: Listener<ipc::Service>,
    deadline: Duration,
    handle_signals: bool,
    pending: VecDeque<Event<H>>,
    _service:
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [f32], H>,
    _event: iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
    _node: Node<ipc::Service>,
}

impl<H: OutputHeader> OutputSubscriber<H> {
    /// Subscribes to `<prefix>/<node>/<H::OUTPUT>`, creating the service if no publisher has
    /// yet. `deadline`: longest silence before [`Event::Silent`].
    pub fn new(prefix: &str, node: &str, deadline: Duration) -> Result<Self> {
        Self::open(&super::service_name(prefix, node, H::OUTPUT), deadline)
    }

    /// Subscribes to the service of that exact name.
    pub fn open(service: &str, deadline: Duration) -> Result<Self> {
        let node = super::create_node(&format!("dept3r_sub_{}", std::process::id()))?;
        let svc = open_pubsub::<H>(&node, service)?;
        let subscriber = svc
            .subscriber_builder()
            .create()
            .map_err(|e| IpcError::Port {
                what: "subscriber",
                service: service.into(),
                detail: format!("{e:?}"),
            })?;
        let event = open_event(&node, service)?;
        let listener = event
            .listener_builder()
            .create()
            .map_err(|e| IpcError::Port {
                what: "listener",
                service: service.into(),
                detail: format!("{e:?}"),
            })?;
        Ok(OutputSubscriber {
            name: service.to_string(),
            subscriber,
            listener,
            deadline: deadline.max(Duration::from_millis(1)),
            handle_signals: false,
            pending: VecDeque::new(),
            _service: svc,
            _event: event,
            _node: node,
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// Report SIGINT/SIGTERM as [`Event::Terminated`] instead of the default action.
    pub fn handle_termination(mut self, yes: bool) -> Self {
        self.handle_signals = yes;
        self
    }

    /// Blocks until the next event: a sample, or [`Event::Silent`] after the deadline.
    pub fn wait(&mut self) -> Result<Event<H>> {
        let mut first = None;
        self.run(|e| {
            first = Some(e);
            ControlFlow::Break(())
        })?;
        first.ok_or_else(|| IpcError::NoEvent(self.name.clone()))
    }

    /// Calls `f` for each event until it breaks (or on a termination request), blocking in one
    /// WaitSet in between: no polling.
    pub fn run(&mut self, mut f: impl FnMut(Event<H>) -> ControlFlow<()>) -> Result<()> {
        let mode = if self.handle_signals {
            SignalHandlingMode::HandleTerminationRequests
        } else {
            SignalHandlingMode::Disabled
        };
        let ws = WaitSetBuilder::new()
            .signal_handling_mode(mode)
            .create::<ipc::Service>()
            .map_err(|e| IpcError::Port {
                what: "WaitSet",
                service: self.name.clone(),
                detail: format!("{e:?}"),
            })?;
        let guard = ws
            .attach_deadline(&self.listener, self.deadline)
            .map_err(|e| IpcError::Transfer {
                op: "attaching to a WaitSet",
                service: self.name.clone(),
                detail: format!("{e:?}"),
            })?;
        let mut pending = std::mem::take(&mut self.pending);
        let result = self.run_loop(&ws, &guard, &mut pending, &mut f);
        drop(guard);
        self.pending = pending;
        result
    }

    fn run_loop(
        &self,
        ws: &WaitSet<ipc::Service>,
        guard: &WaitSetGuard<ipc::Service>,
        pending: &mut VecDeque<Event<H>>,
        f: &mut impl FnMut(Event<H>) -> ControlFlow<()>,
    ) -> Result<()> {
        loop {
            // Events left from the last wake-up, then whatever is queued.
            while let Some(e) = pending.pop_front() {
                if f(e).is_break() {
                    return Ok(());
                }
            }
            while let Some(e) = self.receive()? {
                if f(e).is_break() {
                    return Ok(());
                }
            }
            let mut ids = Vec::new();
            let mut missed = false;
            let listener = &self.listener;
            let result = ws
                .wait_and_process_once(|id| {
                    if id.has_event_from(guard) {
                        // Consume the notifications, else the WaitSet wakes again at once.
                        let _ = listener.try_wait(|a| ids.push(a.id.as_value()));
                    } else if id.has_missed_deadline(guard) {
                        missed = true;
                    }
                    CallbackProgression::Continue
                })
                .map_err(|e| IpcError::Transfer {
                    op: "waiting",
                    service: self.name.clone(),
                    detail: format!("{e:?}"),
                })?;
            if matches!(
                result,
                WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt
            ) {
                let _ = f(Event::Terminated);
                return Ok(());
            }
            for id in ids {
                match id {
                    event_id::PUBLISHER_CREATED => pending.push_back(Event::PublisherCreated),
                    event_id::PUBLISHER_DROPPED => pending.push_back(Event::PublisherLeft),
                    event_id::PUBLISHER_DEAD => pending.push_back(Event::PublisherDead),
                    _ => {}
                }
            }
            if missed {
                // Samples may still be queued (a publisher that never notified); only silence
                // with an empty queue is reported.
                if !self.subscriber.has_samples().unwrap_or(false) {
                    pending.push_back(Event::Silent(self.deadline));
                    // A dead publisher's resources go away here; its listeners (this one
                    // included) then get PUBLISHER_DEAD.
                    if let Err(e) = super::cleanup_stale_resources() {
                        tracing::debug!("stale resource sweep failed: {e:#}");
                    }
                }
            }
        }
    }

    /// The next queued sample without waiting, checked against its header.
    pub fn receive(&self) -> Result<Option<Event<H>>> {
        let Some(sample) = self.subscriber.receive().map_err(|e| IpcError::Transfer {
            op: "receiving",
            service: self.name.clone(),
            detail: format!("{e:?}"),
        })?
        else {
            return Ok(None);
        };
        let m = sample.user_header().meta();
        let got = sample.payload().len() as u64;
        if m.layout_version != LAYOUT_VERSION {
            return Ok(Some(Event::Invalid(format!(
                "sample {} on {}: publisher layout version {}, this side {}",
                m.sequence, self.name, m.layout_version, LAYOUT_VERSION
            ))));
        }
        if m.expected_len() != got {
            return Ok(Some(Event::Invalid(format!(
                "sample {} on {}: publisher header says {}x{}x{} = {} floats, payload holds {got}",
                m.sequence,
                self.name,
                m.width,
                m.height,
                m.floats_per_point,
                m.expected_len()
            ))));
        }
        Ok(Some(Event::Sample(OutputSample { sample })))
    }
}
