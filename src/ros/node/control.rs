//! What the services change: the pipeline (model, worker thread, publishers) that `configure`
//! builds and `cleanup` tears down, whether it publishes (`activate`/`deactivate`), the
//! lifecycle state, and `~/reset`.

use super::diagnostics::Stats;
use super::io::Outputs;
use super::launch::Topics;
use super::lifecycle::{self, state};
use super::worker::{self, Live, Queue};
use super::{lock, ModelLoader, Shared};
use crate::ros::interfaces::TriggerResponse;
use crate::ros::params::Settings;
use ros2_client::Node;
use std::sync::atomic::Ordering;
use std::sync::Arc;

/// A configured pipeline: the queue to the worker and the worker thread.
struct Pipeline {
    queue: Arc<Queue>,
    worker: std::thread::JoinHandle<()>,
}

pub(super) struct Control {
    loader: ModelLoader,
    topics: Topics,
    stats: Shared<Stats>,
    live: Arc<Live>,
    ipc_node: Option<String>,
    pipeline: Option<Pipeline>,
    /// The lifecycle primary state.
    state: u8,
    /// The image limits of a model loaded since the last [`Control::take_limits`].
    limits: Option<crate::pipeline::ImageLimits>,
}

impl Control {
    pub(super) fn new(
        loader: ModelLoader,
        topics: Topics,
        stats: Shared<Stats>,
        live: Arc<Live>,
        ipc_node: Option<String>,
    ) -> Self {
        let c = Control {
            loader,
            topics,
            stats,
            live,
            ipc_node,
            pipeline: None,
            state: state::UNCONFIGURED,
            limits: None,
        };
        c.show_state();
        c
    }

    pub(super) fn state(&self) -> u8 {
        self.state
    }

    pub(super) fn set_state(&mut self, s: u8) {
        self.state = s;
        self.show_state();
    }

    fn show_state(&self) {
        lock(&self.stats).lifecycle_state = lifecycle::state_label(self.state);
    }

    /// The worker's queue while the node is active; `None` otherwise (frames are not read).
    pub(super) fn queue(&self) -> Option<&Queue> {
        if self.live.active.load(Ordering::SeqCst) {
            self.pipeline.as_ref().map(|p| p.queue.as_ref())
        } else {
            None
        }
    }

    /// Loads the model and starts the worker with the current parameters.
    pub(super) fn configure(&mut self, node: &mut Node) -> anyhow::Result<()> {
        if self.pipeline.is_some() {
            return Ok(());
        }
        let s = Settings::from_values(&lock(&self.live.values));
        tracing::info!("configure: loading the model");
        let model = (self.loader)()?;
        self.limits = Some(crate::pipeline::ImageLimits::for_model(
            model.input_width(),
            s.engine().max_height,
        ));
        let outputs = Outputs::new(node, &self.topics, &s)?;
        let queue = Arc::new(Queue::new(s.queue_size));
        {
            let mut st = lock(&self.stats);
            st.window_size = s.window_size;
            st.window_fill = 0;
            st.worker_error = None;
        }
        let worker = worker::spawn(
            model,
            s,
            outputs,
            queue.clone(),
            self.stats.clone(),
            self.live.clone(),
            self.ipc_node.clone(),
        )?;
        self.pipeline = Some(Pipeline { queue, worker });
        Ok(())
    }

    pub(super) fn take_limits(&mut self) -> Option<crate::pipeline::ImageLimits> {
        self.limits.take()
    }

    pub(super) fn activate(&mut self) -> anyhow::Result<()> {
        if self.pipeline.is_none() {
            anyhow::bail!("activate: not configured");
        }
        self.live.active.store(true, Ordering::SeqCst);
        Ok(())
    }

    pub(super) fn deactivate(&mut self) {
        self.live.active.store(false, Ordering::SeqCst);
    }

    /// Stops publishing, abandons queued frames, finishes the window in flight and unloads
    /// the model.
    pub(super) fn cleanup(&mut self) {
        self.deactivate();
        if let Some(p) = self.pipeline.take() {
            p.queue.close();
            if p.worker.join().is_err() {
                tracing::error!("worker thread panicked");
            }
        }
        let mut st = lock(&self.stats);
        st.window_fill = 0;
    }

    /// `~/reset`: empties the window (and the frames queued for it) and starts a new
    /// track/odometry segment from the next frame.
    pub(super) fn reset(&mut self) -> TriggerResponse {
        lock(&self.stats).reset_requests += 1;
        let Some(p) = &self.pipeline else {
            return TriggerResponse {
                success: false,
                message: format!(
                    "not configured (lifecycle state {}): nothing to reset",
                    lifecycle::state_label(self.state)
                ),
            };
        };
        let queued = p.queue.clear();
        self.live.reset.store(true, Ordering::SeqCst);
        let fill = {
            let mut st = lock(&self.stats);
            std::mem::replace(&mut st.window_fill, 0)
        };
        tracing::info!("reset requested: window of {fill} frames and {queued} queued dropped");
        TriggerResponse {
            success: true,
            message: format!(
                "window emptied ({fill} frames, {queued} queued); a new segment starts with the \
                 next frame"
            ),
        }
    }
}

impl Drop for Control {
    fn drop(&mut self) {
        self.cleanup();
    }
}
