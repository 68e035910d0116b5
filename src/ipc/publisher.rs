//! Publishing the pipeline's outputs: each one is written by the pipeline straight into a loaned
//! shared-memory sample, then a wake-up goes out on the paired event service.

use super::error::{IpcError, Result};
use super::header::{text_field, OutputHeader, OutputMeta, FLAG_RESET};
use super::{event_id, open_event, open_pubsub, service_name, DEFAULT_PREFIX, TRACK_FIELDS};
use super::{DepthHeader, MotionHeader, PointsHeader, TracksHeader};
use crate::msgs::dept3r::{TrackArray, WindowState};
use crate::msgs::Time;
use crate::pipeline::output::{MOTION_FIELDS, POINT_FIELDS};
use crate::pipeline::Outputs;

/// What a payload writer returns when the outputs do not fit its layout.
type BoxError = Box<dyn std::error::Error + Send + Sync>;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use std::mem::MaybeUninit;

/// Initial slice capacity in floats; samples grow in powers of two from here.
const INITIAL_MAX_SLICE_LEN: usize = 1 << 16;

/// One output service's publisher and notifier.
pub struct ChannelPublisher<H: OutputHeader> {
    name: String,
    publisher: Publisher<ipc::Service, [f32], H>,
    notifier: Notifier<ipc::Service>,
    sequence: u64,
    _service:
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [f32], H>,
    _event: iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
}

impl<H: OutputHeader> ChannelPublisher<H> {
    /// Opens (or creates) the service `name` and its event service with the shared QoS.
    pub fn new(node: &Node<ipc::Service>, name: &str) -> Result<Self> {
        let service = open_pubsub::<H>(node, name)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(INITIAL_MAX_SLICE_LEN)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(1)
            .create()
            .map_err(|e| IpcError::Port {
                what: "publisher",
                service: name.into(),
                detail: format!("{e:?}"),
            })?;
        let event = open_event(node, name)?;
        let notifier = event
            .notifier_builder()
            .default_event_id(EventId::new(event_id::SAMPLE))
            .create()
            .map_err(|e| IpcError::Port {
                what: "notifier",
                service: name.into(),
                detail: format!("{e:?}"),
            })?;
        Ok(ChannelPublisher {
            name: name.to_string(),
            publisher,
            notifier,
            sequence: 0,
            _service: service,
            _event: event,
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// Samples sent so far (the next sample's `sequence`).
    pub fn sequence(&self) -> u64 {
        self.sequence
    }

    /// Loans a sample of `len` floats, lets `fill` write all of them in place, sets the header
    /// (`sequence` and `publish_time_ns` are filled in here), sends it and wakes the listeners.
    /// Returns the number of subscribers reached. When `fill` fails the loan is returned unsent.
    ///
    /// `fill` must initialise every element when it returns `Ok` (crate-internal for that
    /// reason; the writers used here check the length and write each element).
    pub(crate) fn send_with(
        &mut self,
        len: usize,
        meta: OutputMeta,
        fill: impl FnOnce(&mut [MaybeUninit<f32>]) -> std::result::Result<(), BoxError>,
    ) -> Result<usize> {
        let mut sample = self
            .publisher
            .loan_slice_uninit(len)
            .map_err(|e| IpcError::Transfer {
                op: "loaning a sample",
                service: self.name.clone(),
                detail: format!("{len} floats: {e:?}"),
            })?;
        fill(sample.payload_mut()).map_err(|source| IpcError::Payload {
            service: self.name.clone(),
            source,
        })?;
        // SAFETY: `fill` returned Ok, and every writer used with it initialises the whole slice
        // (the DenseSource writers check the length and write every element).
        let mut sample = unsafe { sample.assume_init() };
        let h = sample.user_header_mut();
        *h.meta_mut() = meta;
        h.meta_mut().sequence = self.sequence;
        h.meta_mut().publish_time_ns = super::now_ns();
        let delivered = sample.send().map_err(|e| IpcError::Transfer {
            op: "sending",
            service: self.name.clone(),
            detail: format!("{e:?}"),
        })?;
        self.sequence += 1;
        if let Err(e) = self.notifier.notify() {
            tracing::warn!("cannot notify listeners of {}: {e:?}", self.name);
        }
        Ok(delivered)
    }
}

impl<H: OutputHeader> ChannelPublisher<H> {
    /// Sends a sample of `len` floats with element `k` = `value(k)`, written in place.
    pub fn send_from_fn(
        &mut self,
        len: usize,
        meta: OutputMeta,
        mut value: impl FnMut(usize) -> f32,
    ) -> Result<usize> {
        self.send_with(len, meta, |out| {
            for (k, d) in out.iter_mut().enumerate() {
                d.write(value(k));
            }
            Ok(())
        })
    }
}

/// Subscribers reached per output by one [`OutputPublisher::publish`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PublishReport {
    pub points: usize,
    /// `None` when the run had no motion field.
    pub motion: Option<usize>,
    pub depth: usize,
    /// 0 when the run built no tracks.
    pub tracks: usize,
    /// Payload bytes written into shared memory.
    pub bytes: usize,
}

/// Publishes every dense output of a run over iceoryx2: `points`, `motion`, `depth` and
/// `tracks` under `<prefix>/<node_name>/`.
///
/// This is what the ROS node and the replay call: create it once, then
/// [`publish`](Self::publish) each [`Outputs`] the engine returns. Not `Send` (iceoryx2's
/// `ipc::Service` ports are single-threaded): create it on the thread that publishes.
pub struct OutputPublisher {
    points: ChannelPublisher<PointsHeader>,
    motion: ChannelPublisher<MotionHeader>,
    depth: ChannelPublisher<DepthHeader>,
    tracks: ChannelPublisher<TracksHeader>,
    prefix: String,
    node_name: String,
    // Dropped last: the ports above belong to it.
    _node: Node<ipc::Service>,
}

impl OutputPublisher {
    /// Opens the four services; `prefix` is usually [`DEFAULT_PREFIX`] and `node_name` the ROS
    /// node's name (leading slashes are dropped). Fails with both sides' types and QoS when a
    /// service of that name exists with another header type or QoS.
    pub fn new(prefix: &str, node_name: &str) -> Result<Self> {
        let node = super::create_node(&format!("{}_pub", node_name.trim_matches('/')))?;
        let n = |o: &str| service_name(prefix, node_name, o);
        Ok(OutputPublisher {
            points: ChannelPublisher::new(&node, &n("points"))?,
            motion: ChannelPublisher::new(&node, &n("motion"))?,
            depth: ChannelPublisher::new(&node, &n("depth"))?,
            tracks: ChannelPublisher::new(&node, &n("tracks"))?,
            prefix: prefix.to_string(),
            node_name: node_name.to_string(),
            _node: node,
        })
    }

    /// With the default prefix.
    pub fn for_node(node_name: &str) -> Result<Self> {
        Self::new(DEFAULT_PREFIX, node_name)
    }

    /// The service name of an output (`points`, `motion`, `depth` or `tracks`).
    pub fn service(&self, output: &str) -> String {
        service_name(&self.prefix, &self.node_name, output)
    }

    /// Writes each output of `o` straight into a loaned sample and sends it. The motion service
    /// gets nothing for a model without a motion head, the tracks service nothing when the
    /// engine was told not to build tracks ([`OutputSet::tracks`](crate::pipeline::OutputSet)).
    pub fn publish(&mut self, o: &Outputs) -> Result<PublishReport> {
        let d = &o.dense;
        let base = OutputMeta {
            stamp_sec: o.stamp.sec,
            stamp_nanosec: o.stamp.nanosec,
            window_index: o.window_index,
            width: d.width as u32,
            height: d.height as u32,
            scale_convention: match o.scale {
                Some(_) => WindowState::SCALE_METRIC as u32,
                None => WindowState::SCALE_UP_TO_FACTOR as u32,
            },
            flags: if o.reset { FLAG_RESET } else { 0 },
            ref_stamp_sec: o.stamp.sec,
            ref_stamp_nanosec: o.stamp.nanosec,
            frame_id: text_field(&o.header.frame_id),
            ..OutputMeta::default()
        };
        let mut report = PublishReport::default();

        let meta = OutputMeta {
            floats_per_point: POINT_FIELDS.len() as u32,
            fields: text_field(&POINT_FIELDS.join(",")),
            ..base
        };
        report.points = self.points.send_with(d.points_len(), meta, |out| {
            d.write_points(out).map_err(Into::into)
        })?;
        report.bytes += 4 * d.points_len();

        if let Some(len) = d.motion_len() {
            let src: Time = o.stamps.get(d.motion_source).copied().unwrap_or(o.stamp);
            let meta = OutputMeta {
                floats_per_point: MOTION_FIELDS.len() as u32,
                fields: text_field(&MOTION_FIELDS.join(",")),
                ref_stamp_sec: src.sec,
                ref_stamp_nanosec: src.nanosec,
                ..base
            };
            report.motion =
                Some(
                    self.motion
                        .send_with(len, meta, |out| match d.write_motion(out)? {
                            true => Ok(()),
                            false => Err("the prediction lost its motion field".into()),
                        })?,
                );
            report.bytes += 4 * len;
        }

        let meta = OutputMeta {
            floats_per_point: 1,
            fields: text_field("depth"),
            ..base
        };
        report.depth = self.depth.send_with(d.depth_len(), meta, |out| {
            d.write_depth(out).map_err(Into::into)
        })?;
        report.bytes += 4 * d.depth_len();

        if let Some(tracks) = &o.tracks {
            let (len, per_track) = tracks_layout(tracks);
            let meta = OutputMeta {
                width: tracks.tracks.len() as u32,
                height: 1,
                floats_per_point: per_track as u32,
                fields: text_field(TRACK_FIELDS),
                ref_stamp_sec: tracks.anchor_stamp.sec,
                ref_stamp_nanosec: tracks.anchor_stamp.nanosec,
                ..base
            };
            report.tracks = self.tracks.send_with(len, meta, |out| {
                write_tracks(tracks, per_track, out).map_err(Into::into)
            })?;
            report.bytes += 4 * len;
        }
        Ok(report)
    }
}

/// Floats in total and per track of the tracks payload: `3 + 4·T`, T the longest track.
pub fn tracks_layout(tracks: &TrackArray) -> (usize, usize) {
    let t = tracks
        .tracks
        .iter()
        .map(|t| t.positions.len())
        .max()
        .unwrap_or(0);
    let per = 3 + 4 * t;
    (per * tracks.tracks.len(), per)
}

/// Writes the tracks as `slot u v (x y z confidence)*T`; a track with fewer than T positions is
/// padded with NaN. `slot` is the track's id (its low 32 bits as f32: exact below 2^24; the
/// field keeps the name of the layout).
pub fn write_tracks(
    tracks: &TrackArray,
    per_track: usize,
    out: &mut [MaybeUninit<f32>],
) -> Result<()> {
    let want = per_track * tracks.tracks.len();
    if out.len() != want || per_track < 3 || !(per_track - 3).is_multiple_of(4) {
        return Err(IpcError::TracksLayout {
            have: out.len(),
            want,
            tracks: tracks.tracks.len(),
            per_track,
        });
    }
    let times = (per_track - 3) / 4;
    for (t, dst) in tracks.tracks.iter().zip(out.chunks_exact_mut(per_track)) {
        dst[0].write((t.id & 0xffff_ffff) as f32);
        dst[1].write(t.u);
        dst[2].write(t.v);
        for k in 0..times {
            let (p, c) = match (t.positions.get(k), t.confidences.get(k)) {
                (Some(p), Some(&c)) => ([p.x as f32, p.y as f32, p.z as f32], c),
                _ => ([f32::NAN; 3], f32::NAN),
            };
            let o = 3 + 4 * k;
            dst[o].write(p[0]);
            dst[o + 1].write(p[1]);
            dst[o + 2].write(p[2]);
            dst[o + 3].write(c);
        }
    }
    Ok(())
}
