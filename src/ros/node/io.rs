//! The node's DDS side: QoS profiles, publishers, subscriptions, and the reader loop that
//! takes input messages, decodes and pairs them, queues them for the worker and publishes
//! `/diagnostics`.

use super::diagnostics::Stats;
use super::launch::Topics;
use super::worker::{Queue, Work};
use super::{lock, Shared};
use crate::msgs::dept3r::{TrackArray, WindowState};
use crate::msgs::diagnostic::DiagnosticArray;
use crate::msgs::nav::{Odometry, Path};
use crate::msgs::sensor::{CameraInfo, CompressedImage, Image, PointCloud2};
use crate::msgs::tf2::TFMessage;
use crate::msgs::visualization::MarkerArray;
use crate::msgs::RosMessage;
use crate::pipeline::depth_scale::{DepthImage, UNDECODABLE_DEPTH};
use crate::pipeline::engine::Rejected;
use crate::pipeline::image::DecodeError;
use crate::pipeline::ingest::{ImageMessage, Ingest, Ingested, STALE_CAMERA_INFO};
use crate::pipeline::topics::OutputTopic;
use crate::pipeline::world::static_tf::StaticTree;
use crate::ros::interfaces::{clock_type, Clock};
use crate::ros::names::to_client_name;
use crate::ros::params::{ImageTransport, Settings};
use anyhow::anyhow;
use ros2_client::dds::rustdds::mio1;
use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::{MessageTypeName, Node, Publisher, QosProfile, Subscription};
use std::time::{Duration, Instant};

/// Sensor-data QoS: best effort, volatile, keep last 5.
pub fn sensor_qos() -> QosProfile {
    QosProfile::subscription_default().history(History::KeepLast { depth: 5 })
}

/// Reliable, keep last `depth`, waiting at most 20 ms for window space (so a slow reader
/// cannot stall the worker for long).
pub fn reliable_qos(depth: usize) -> QosProfile {
    QosProfile::subscription_default()
        .reliability(Reliability::Reliable {
            when_full: WhenFull::Wait(Duration::from_millis(20)),
        })
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth })
}

/// QoS of the large outputs (`output_qos.*`): best effort by default, since a late cloud is
/// worth less than the next one and resending megabytes would hold up the worker.
pub fn large_qos(s: &Settings) -> QosProfile {
    if s.output_reliable {
        reliable_qos(s.output_depth)
    } else {
        QosProfile::subscription_default().history(History::KeepLast {
            depth: s.output_depth,
        })
    }
}

/// The QoS the node publishes `topic` with. The large outputs (clouds and depth) follow
/// `output_qos.*`; the small ones are reliable whatever those say, so that the reliable
/// subscriptions RViz's displays make by default match them (a reliable reader does not match
/// a best-effort writer).
pub fn output_qos(topic: OutputTopic, s: &Settings) -> QosProfile {
    match topic {
        OutputTopic::Points | OutputTopic::Motion | OutputTopic::Depth => large_qos(s),
        OutputTopic::Tracks
        | OutputTopic::TrackMarkers
        | OutputTopic::WindowState
        | OutputTopic::Odom
        | OutputTopic::Path
        | OutputTopic::Diagnostics => reliable_qos(10),
        // A cloud like the others, but one that a late subscriber wants at once: its history
        // follows the large outputs, delivery is reliable (published at most map.rate Hz).
        OutputTopic::Map => reliable_qos(s.output_depth),
        // One transform per run, and a TF buffer wants every one of them.
        OutputTopic::Tf => reliable_qos(100),
    }
}

/// `/tf_static` as tf2's static listener reads it: reliable, transient local (so a late
/// subscriber gets the transforms published before it), keep last 100.
pub fn tf_static_qos() -> QosProfile {
    QosProfile::subscription_default()
        .reliability(Reliability::Reliable {
            when_full: WhenFull::Wait(Duration::from_millis(100)),
        })
        .durability(Durability::TransientLocal)
        .history(History::KeepLast { depth: 100 })
}

/// `pkg/msg/Type` as a ros2-client type name.
pub fn type_name<M: RosMessage>() -> MessageTypeName {
    let n = M::type_name();
    let (pkg, ty) = n.split_once("/msg/").unwrap_or(("", n));
    MessageTypeName::new(pkg, ty)
}

fn publisher<M: RosMessage + serde::Serialize>(
    node: &mut Node,
    name: &str,
    qos: QosProfile,
) -> anyhow::Result<Publisher<M>> {
    let topic = node
        .create_topic(&to_client_name(name)?, type_name::<M>(), &qos)
        .map_err(|e| anyhow!("cannot create topic {name}: {e:?}"))?;
    node.create_publisher::<M>(&topic, Some(qos))
        .map_err(|e| anyhow!("cannot create publisher on {name}: {e:?}"))
}

fn subscription<M: RosMessage + 'static>(
    node: &mut Node,
    name: &str,
) -> anyhow::Result<Subscription<M>> {
    let qos = sensor_qos();
    let topic = node
        .create_topic(&to_client_name(name)?, type_name::<M>(), &qos)
        .map_err(|e| anyhow!("cannot create topic {name}: {e:?}"))?;
    node.create_subscription::<M>(&topic, Some(qos))
        .map_err(|e| anyhow!("cannot subscribe to {name}: {e:?}"))
}

/// The worker's publishers.
pub(super) struct Outputs {
    pub(super) points: Publisher<PointCloud2>,
    pub(super) motion: Publisher<PointCloud2>,
    pub(super) tracks: Publisher<TrackArray>,
    pub(super) track_markers: Publisher<MarkerArray>,
    pub(super) depth: Publisher<Image>,
    pub(super) window_state: Publisher<WindowState>,
    pub(super) tf: Publisher<TFMessage>,
    pub(super) odom: Publisher<Odometry>,
    pub(super) path: Publisher<Path>,
    pub(super) map: Publisher<PointCloud2>,
}

impl Outputs {
    pub(super) fn new(node: &mut Node, t: &Topics, s: &Settings) -> anyhow::Result<Self> {
        Ok(Outputs {
            points: publisher(node, &t.points, output_qos(OutputTopic::Points, s))?,
            motion: publisher(node, &t.motion, output_qos(OutputTopic::Motion, s))?,
            tracks: publisher(node, &t.tracks, output_qos(OutputTopic::Tracks, s))?,
            track_markers: publisher(
                node,
                &t.track_markers,
                output_qos(OutputTopic::TrackMarkers, s),
            )?,
            depth: publisher(node, &t.depth, output_qos(OutputTopic::Depth, s))?,
            window_state: publisher(
                node,
                &t.window_state,
                output_qos(OutputTopic::WindowState, s),
            )?,
            tf: publisher(node, &t.tf, output_qos(OutputTopic::Tf, s))?,
            odom: publisher(node, &t.odom, output_qos(OutputTopic::Odom, s))?,
            path: publisher(node, &t.path, output_qos(OutputTopic::Path, s))?,
            map: publisher(node, &t.map, output_qos(OutputTopic::Map, s))?,
        })
    }
}

/// The `/diagnostics` publisher.
pub(super) fn diagnostics_publisher(
    node: &mut Node,
    t: &Topics,
) -> anyhow::Result<Publisher<DiagnosticArray>> {
    // Its QoS does not depend on the settings.
    let qos = output_qos(OutputTopic::Diagnostics, &Settings::default());
    publisher(node, &t.diagnostics, qos)
}

use crate::pipeline::rectify::non_finite;
/// Drop cause of a CameraInfo with a NaN or infinite entry in D, K, R or P.
pub use crate::pipeline::rectify::CAMERA_INFO_NOT_FINITE;

/// Rounds of takes (one message per subscription each) in one [`Reader::drain`].
const MAX_TAKES: usize = 256;

/// The one image subscription the `image_transport` parameter selects.
pub(super) enum ImageSub {
    Raw(Subscription<Image>),
    Compressed(Subscription<CompressedImage>),
}

impl ImageSub {
    fn take(&self) -> Option<Result<ImageMessage, DecodeError>> {
        let bad = |e| Some(Err(DecodeError::Message(format!("{e:?}"))));
        match self {
            ImageSub::Raw(s) => match s.take() {
                Ok(Some((m, _))) => Some(Ok(ImageMessage::Raw(m))),
                Ok(None) => None,
                Err(e) => bad(e),
            },
            ImageSub::Compressed(s) => match s.take() {
                Ok(Some((m, _))) => Some(Ok(ImageMessage::Compressed(m))),
                Ok(None) => None,
                Err(e) => bad(e),
            },
        }
    }
}

/// The input subscriptions and the image/CameraInfo pairing state.
pub(super) struct Reader {
    pub(super) image_sub: ImageSub,
    pub(super) info_sub: Subscription<CameraInfo>,
    /// `/clock`, with `use_sim_time`.
    pub(super) clock_sub: Option<Subscription<Clock>>,
    /// `/tf_static`, with a `base_frame`, and the tree it fills for the worker.
    pub(super) tf_static_sub: Option<Subscription<TFMessage>>,
    static_tree: Shared<StaticTree>,
    /// The depth images of `depth_topic`.
    pub(super) depth_sub: Option<Subscription<Image>>,
    ingest: Ingest<()>,
}

impl Reader {
    pub(super) fn new(
        node: &mut Node,
        t: &Topics,
        s: &Settings,
        limits: crate::pipeline::ImageLimits,
        static_tree: Shared<StaticTree>,
    ) -> anyhow::Result<Self> {
        // One transport, as image_transport's subscriber with a transport hint: never both,
        // so a camera publishing raw and compressed is not read twice.
        let image_sub = match s.image_transport {
            ImageTransport::Raw => ImageSub::Raw(subscription::<Image>(node, &t.image)?),
            ImageTransport::Compressed => {
                ImageSub::Compressed(subscription::<CompressedImage>(node, &t.image_compressed)?)
            }
        };
        let info_sub = subscription::<CameraInfo>(node, &t.camera_info)?;
        let clock_sub = if s.use_sim_time {
            let qos = sensor_qos();
            let topic = node
                .create_topic(&to_client_name("/clock")?, clock_type(), &qos)
                .map_err(|e| anyhow!("cannot create topic /clock: {e:?}"))?;
            Some(
                node.create_subscription::<Clock>(&topic, Some(qos))
                    .map_err(|e| anyhow!("cannot subscribe to /clock: {e:?}"))?,
            )
        } else {
            None
        };
        let tf_static_sub = if s.world.base_frame.is_empty() {
            None
        } else {
            let qos = tf_static_qos();
            let topic = node
                .create_topic(
                    &to_client_name(&t.tf_static)?,
                    type_name::<TFMessage>(),
                    &qos,
                )
                .map_err(|e| anyhow!("cannot create topic {}: {e:?}", t.tf_static))?;
            Some(
                node.create_subscription::<TFMessage>(&topic, Some(qos))
                    .map_err(|e| anyhow!("cannot subscribe to {}: {e:?}", t.tf_static))?,
            )
        };
        let ingest = Ingest::new(s.sync())
            .with_limits(limits)
            .with_rectify(s.rectify);
        let depth_sub = match &t.depth_input {
            Some(topic) => Some(subscription::<Image>(node, topic)?),
            None => None,
        };
        Ok(Reader {
            image_sub,
            info_sub,
            clock_sub,
            tf_static_sub,
            static_tree,
            depth_sub,
            ingest,
        })
    }

    pub(super) fn set_limits(&mut self, limits: crate::pipeline::ImageLimits) {
        self.ingest.set_limits(limits);
    }

    /// Takes every waiting `/clock` message; the latest sets the node's time.
    pub(super) fn follow_clock(&mut self) {
        if let Some(c) = &self.clock_sub {
            while let Ok(Some((m, _))) = c.take() {
                super::set_sim_time(m.clock.to_nanos());
            }
        }
    }

    /// Takes every waiting `/tf_static` message into the static tree; a transform that would
    /// give a frame a second parent or close a loop is refused with a warning naming the
    /// frames, and counted.
    pub(super) fn follow_tf_static(&mut self, stats: &Shared<Stats>) {
        let Some(sub) = &self.tf_static_sub else {
            return;
        };
        loop {
            match sub.take() {
                Ok(Some((m, _))) => {
                    let mut tree = lock(&self.static_tree);
                    for t in &m.transforms {
                        if let Err(e) = tree.insert(t) {
                            tracing::warn!("{e}");
                            lock(stats).count_bad(e.cause());
                        }
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    lock(stats).bad("undecodable tf_static", &format!("{e:?}"));
                    break;
                }
            }
        }
    }

    /// Drains every input subscription until all are empty: counts CameraInfo, hands images
    /// (of the one transport subscribed) to the pipeline's [`Ingest`], which decodes them and
    /// pairs them with CameraInfo as the replay does, and queues the pairs for the worker
    /// (dropping the oldest when the queue is full). Without a `queue` (the node is not
    /// active) images are taken and discarded undecoded. Bad input is counted by its
    /// [`DecodeError::cause`] in `stats`.
    pub(super) fn drain(&mut self, t: &Topics, stats: &Shared<Stats>, queue: Option<&Queue>) {
        let Reader {
            image_sub,
            info_sub,
            depth_sub,
            ingest,
            ..
        } = self;
        // An owned handle, as the reader thread holds it, so that `lock(&stats)` below takes
        // the Arc itself.
        let stats = stats.clone();
        let handle = |p: Ingested<()>| match p {
            Ingested::Unpaired { header: h, .. } => {
                let mut st = lock(&stats);
                st.no_camera_info += 1;
                if st.no_camera_info == 1 {
                    tracing::warn!(
                        "no camera_info received on {} yet; image {} stamped {}.{:09} dropped \
                         (logged once; counted in /diagnostics)",
                        t.camera_info,
                        h.frame_id,
                        h.stamp.sec,
                        h.stamp.nanosec
                    );
                }
            }
            Ingested::StaleInfo {
                header: h,
                info_stamp_ns,
                ..
            } => {
                let info = crate::msgs::Time::from_nanos(info_stamp_ns);
                lock(&stats).stale(
                    STALE_CAMERA_INFO,
                    &format!(
                        "image {:?} stamped {}.{:09}, latest camera_info on {} stamped \
                         {}.{:09}",
                        h.frame_id,
                        h.stamp.sec,
                        h.stamp.nanosec,
                        t.camera_info,
                        info.sec,
                        info.nanosec
                    ),
                );
            }
            Ingested::Undecodable { header, error, .. } => {
                let detail = match header {
                    Some(h) => format!("{error} (frame {:?})", h.frame_id),
                    None => error.to_string(),
                };
                lock(&stats).bad(error.cause(), &detail);
            }
            Ingested::Frame(f) => {
                lock(&stats)
                    .decode_ms
                    .push(f.decode_time.as_secs_f64() * 1e3);
                let Some(queue) = queue else { return };
                let dropped = queue.push(Work {
                    header: f.header,
                    rgb: f.rgb,
                    info: f.info,
                    decode: f.decode_time,
                });
                if dropped > 0 {
                    lock(&stats).queue_dropped += dropped;
                }
            }
        };
        // Edge-triggered: drain every subscription until empty, whatever woke us, but at most
        // MAX_TAKES rounds, so that a peer flooding faster than the node decodes cannot hold
        // off `/diagnostics`; what is left is taken after the next poll, at most 100 ms on.
        for _ in 0..MAX_TAKES {
            let mut any = false;
            match info_sub.take() {
                Ok(Some((info, _))) => {
                    any = true;
                    let mut st = lock(&stats);
                    st.camera_infos += 1;
                    if let Some((field, values)) = non_finite(&info) {
                        // Kept out of the pairing: an image of the same stamp then takes the
                        // nearest or latest usable CameraInfo instead of being rejected later.
                        st.bad(
                            CAMERA_INFO_NOT_FINITE,
                            &format!("{field} = {values:?} (frame {:?})", info.header.frame_id),
                        );
                    } else {
                        st.last_camera_info = Some(Instant::now());
                        drop(st);
                        if let Some(p) = ingest.push_info(info) {
                            handle(p);
                        }
                    }
                }
                Ok(None) => {}
                Err(e) => {
                    any = true;
                    lock(&stats).bad("undecodable camera_info", &format!("{e:?}"));
                }
            }
            if let Some(m) = depth_sub.as_ref().and_then(|s| s.take().transpose()) {
                any = true;
                let depth = match m {
                    Ok((m, _)) => DepthImage::from_msg(&m),
                    Err(e) => Err(Rejected {
                        reason: UNDECODABLE_DEPTH,
                        detail: format!("{e:?}"),
                    }),
                };
                let dropped = match (depth, queue) {
                    (Ok(d), Some(q)) => q.push_depth(d),
                    (Ok(_), None) => None,
                    (Err(r), _) => Some(r),
                };
                if let Some(r) = dropped {
                    lock(&stats).bad(r.reason, &r.detail);
                }
            }
            if let Some(g) = image_sub.take() {
                any = true;
                lock(&stats).images += 1;
                if queue.is_none() {
                    continue;
                }
                let out = match g {
                    Ok(msg) => ingest.push_image(&msg, ()),
                    Err(error) => vec![Ingested::Undecodable {
                        header: None,
                        error,
                        tag: (),
                    }],
                };
                for p in out {
                    handle(p);
                }
            }
            if !any {
                break;
            }
        }
    }
}

/// Registers the reader's subscriptions on `poll` (tokens 0..=3).
pub(super) fn register(poll: &mio1::Poll, reader: &mut Reader) -> std::io::Result<()> {
    let r = poll.registry();
    match &mut reader.image_sub {
        ImageSub::Raw(s) => r.register(s, mio1::Token(0), mio1::Interest::READABLE)?,
        ImageSub::Compressed(s) => r.register(s, mio1::Token(0), mio1::Interest::READABLE)?,
    }
    r.register(
        &mut reader.info_sub,
        mio1::Token(1),
        mio1::Interest::READABLE,
    )?;
    if let Some(c) = reader.clock_sub.as_mut() {
        r.register(c, mio1::Token(2), mio1::Interest::READABLE)?;
    }
    if let Some(c) = reader.tf_static_sub.as_mut() {
        r.register(c, mio1::Token(3), mio1::Interest::READABLE)?;
    }
    if let Some(d) = reader.depth_sub.as_mut() {
        r.register(d, mio1::Token(4), mio1::Interest::READABLE)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_camera_info_names_the_matrix() {
        let mut info = CameraInfo::centred(Default::default(), 4, 2, 3.0);
        assert!(non_finite(&info).is_none());
        info.d = vec![0.0, f64::INFINITY];
        assert_eq!(non_finite(&info).map(|(f, _)| f), Some("d"));
        info.d.clear();
        info.p[3] = f64::NAN;
        assert_eq!(non_finite(&info).map(|(f, _)| f), Some("p"));
        info.k[0] = f64::NAN;
        assert_eq!(non_finite(&info).map(|(f, _)| f), Some("k"));
    }

    fn is_reliable(q: &QosProfile) -> bool {
        matches!(q.reliability, Reliability::Reliable { .. })
    }

    #[test]
    fn small_outputs_are_reliable_and_large_ones_follow_the_parameters() {
        let large = [OutputTopic::Points, OutputTopic::Motion, OutputTopic::Depth];
        let mut s = Settings::default();
        assert!(
            !s.output_reliable,
            "output_qos.reliability defaults to best_effort"
        );
        for t in OutputTopic::ALL {
            let q = output_qos(t, &s);
            assert_eq!(is_reliable(&q), !large.contains(&t), "{t:?} by default");
        }
        s.output_reliable = true;
        s.output_depth = 7;
        for t in large {
            let q = output_qos(t, &s);
            assert!(
                is_reliable(&q),
                "{t:?} with output_qos.reliability reliable"
            );
            assert_eq!(q.history, History::KeepLast { depth: 7 }, "{t:?}");
        }
        // The parameters leave the small outputs alone.
        s.output_reliable = false;
        s.output_depth = 1;
        for t in [
            OutputTopic::Tracks,
            OutputTopic::TrackMarkers,
            OutputTopic::WindowState,
        ] {
            let q = output_qos(t, &s);
            assert!(is_reliable(&q), "{t:?}");
            assert_eq!(q.history, History::KeepLast { depth: 10 }, "{t:?}");
        }
    }

    #[test]
    fn type_names_split_the_package() {
        let t = type_name::<PointCloud2>();
        assert_eq!(t.dds_msg_type(), "sensor_msgs::msg::dds_::PointCloud2_");
        assert_eq!(
            type_name::<WindowState>().dds_msg_type(),
            "dept3r_msgs::msg::dds_::WindowState_"
        );
    }
}
