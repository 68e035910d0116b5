//! The node's DDS side: QoS profiles, publishers, subscriptions, and the reader loop that
//! takes input messages, decodes and pairs them, queues them for the worker and publishes
//! `/diagnostics`.

use super::diagnostics::{DiagnosticsClock, Stats};
use super::launch::Topics;
use super::worker::{Queue, Work};
use super::{lock, Shared};
use crate::msgs::dept3r::{TrackArray, WindowState};
use crate::msgs::diagnostic::DiagnosticArray;
use crate::msgs::sensor::{CameraInfo, CompressedImage, Image, PointCloud2};
use crate::msgs::tf2::TFMessage;
use crate::msgs::visualization::MarkerArray;
use crate::msgs::RosMessage;
use crate::pipeline::image::DecodeError;
use crate::pipeline::ingest::{ImageMessage, Ingest, Ingested};
use crate::pipeline::sync::SyncConfig;
use crate::ros::names::to_client_name;
use crate::ros::params::Settings;
use anyhow::{anyhow, Context as _};
use ros2_client::dds::rustdds::mio1;
use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::{MessageTypeName, Node, Publisher, QosProfile, Subscription};
use std::sync::atomic::{AtomicBool, Ordering};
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

/// QoS of the large outputs.
pub fn large_qos(s: &Settings) -> QosProfile {
    if s.output_reliable {
        reliable_qos(s.output_depth)
    } else {
        QosProfile::subscription_default().history(History::KeepLast {
            depth: s.output_depth,
        })
    }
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
}

impl Outputs {
    pub(super) fn new(node: &mut Node, t: &Topics, s: &Settings) -> anyhow::Result<Self> {
        Ok(Outputs {
            points: publisher(node, &t.points, large_qos(s))?,
            motion: publisher(node, &t.motion, large_qos(s))?,
            tracks: publisher(node, &t.tracks, large_qos(s))?,
            track_markers: publisher(node, &t.track_markers, reliable_qos(10))?,
            depth: publisher(node, &t.depth, large_qos(s))?,
            window_state: publisher(node, &t.window_state, reliable_qos(10))?,
            tf: publisher(node, &t.tf, reliable_qos(100))?,
        })
    }
}

/// The `/diagnostics` publisher.
pub(super) fn diagnostics_publisher(
    node: &mut Node,
    t: &Topics,
) -> anyhow::Result<Publisher<DiagnosticArray>> {
    publisher(node, &t.diagnostics, reliable_qos(10))
}

use crate::pipeline::rectify::non_finite;
/// Drop cause of a CameraInfo with a NaN or infinite entry in D, K, R or P.
pub use crate::pipeline::rectify::CAMERA_INFO_NOT_FINITE;

/// Rounds of takes (one message per subscription each) in one [`Reader::drain`].
const MAX_TAKES: usize = 256;

/// The input subscriptions and the image/CameraInfo pairing state.
pub(super) struct Reader {
    image_sub: Subscription<Image>,
    info_sub: Subscription<CameraInfo>,
    compressed_sub: Option<Subscription<CompressedImage>>,
    ingest: Ingest<()>,
}

impl Reader {
    pub(super) fn new(
        node: &mut Node,
        t: &Topics,
        s: &Settings,
        limits: crate::pipeline::ImageLimits,
    ) -> anyhow::Result<Self> {
        let image_sub = subscription::<Image>(node, &t.image)?;
        let info_sub = subscription::<CameraInfo>(node, &t.camera_info)?;
        let compressed_sub = if s.subscribe_compressed {
            Some(subscription::<CompressedImage>(node, &t.image_compressed)?)
        } else {
            None
        };
        let ingest = Ingest::new(SyncConfig {
            slop_ns: s.sync_slop_ns,
            ..Default::default()
        })
        .with_limits(limits)
        .with_rectify(s.rectify);
        Ok(Reader {
            image_sub,
            info_sub,
            compressed_sub,
            ingest,
        })
    }

    /// Drains every input subscription until all are empty: counts CameraInfo, hands images
    /// (raw, or compressed when subscribed) to the pipeline's [`Ingest`], which decodes them
    /// and pairs them with CameraInfo as the replay does, and queues the pairs for the worker
    /// (dropping the oldest when the queue is full). Bad input is counted by its
    /// [`DecodeError::cause`] in `stats`.
    fn drain(&mut self, t: &Topics, stats: &Shared<Stats>, queue: &Queue) {
        let Reader {
            image_sub,
            info_sub,
            compressed_sub,
            ingest,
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
            let mut got: Option<Result<ImageMessage, DecodeError>> = None;
            match image_sub.take() {
                Ok(Some((img, _))) => got = Some(Ok(ImageMessage::Raw(img))),
                Ok(None) => {}
                Err(e) => got = Some(Err(DecodeError::Message(format!("{e:?}")))),
            }
            if got.is_none() {
                if let Some(c) = compressed_sub.as_ref() {
                    match c.take() {
                        Ok(Some((img, _))) => got = Some(Ok(ImageMessage::Compressed(img))),
                        Ok(None) => {}
                        Err(e) => got = Some(Err(DecodeError::Message(format!("{e:?}")))),
                    }
                }
            }
            if let Some(g) = got {
                any = true;
                lock(&stats).images += 1;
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

/// Reads input until `shutdown` is set, publishing `/diagnostics` at 1 Hz. Never waits on
/// the worker.
pub(super) fn read_until_shutdown(
    reader: &mut Reader,
    diagnostics: &Publisher<DiagnosticArray>,
    t: &Topics,
    fqn: &str,
    stats: &Shared<Stats>,
    queue: &Queue,
    shutdown: &AtomicBool,
) -> anyhow::Result<()> {
    let mut poll = mio1::Poll::new()?;
    let mut events = mio1::Events::with_capacity(16);
    const IMAGE: mio1::Token = mio1::Token(0);
    const INFO: mio1::Token = mio1::Token(1);
    const COMPRESSED: mio1::Token = mio1::Token(2);
    poll.registry()
        .register(&mut reader.image_sub, IMAGE, mio1::Interest::READABLE)?;
    poll.registry()
        .register(&mut reader.info_sub, INFO, mio1::Interest::READABLE)?;
    if let Some(c) = reader.compressed_sub.as_mut() {
        poll.registry()
            .register(c, COMPRESSED, mio1::Interest::READABLE)?;
    }

    let mut clock = DiagnosticsClock::new();
    while !shutdown.load(Ordering::SeqCst) {
        if let Err(e) = poll.poll(&mut events, Some(clock.wait())) {
            if e.kind() != std::io::ErrorKind::Interrupted {
                return Err(e).context("waiting on the input subscriptions");
            }
        }
        reader.drain(t, stats, queue);
        let msg = clock.due(fqn, &lock(stats));
        if let Some(msg) = msg {
            if diagnostics.publish(msg).is_err() {
                lock(stats).publish_errors += 1;
            }
        }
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
