//! The node's parameters: declarations with types and limits, YAML values from `-p` and
//! `--params-file`, validation, and the typed settings the node runs with.
//!
//! Apply order (as in rcl): declared defaults, then each params file in order, then `-p`.
//! A params file is `{<node key>: {ros__parameters: {...}}}`; the key is the node's fully
//! qualified name (with or without the leading `/`), or a pattern where `*` matches one name
//! token and `**` any number (`/**` matches every node). Nested maps flatten to dotted names.

use super::args::RosArgs;
use crate::pipeline::{
    ConfidenceFilter, EngineConfig, MotionSource, RectifyMode, SyncConfig, TrackMode, TrackSource,
};
use crate::ranges::{self, Count, Real};
use anyhow::{anyhow, bail, Context};
use ros2_client::ParameterValue;
use serde_yaml::Value;
use std::collections::BTreeMap;
use std::path::Path;

/// Whether a parameter may change while the node runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Change {
    /// Takes effect at once (window settings: from the next window).
    Live,
    /// Fixed at start-up (model, device, QoS, queue): a set is rejected.
    Startup,
}

/// One declared parameter.
pub struct Decl {
    pub name: &'static str,
    pub default: ParameterValue,
    pub change: Change,
    pub description: &'static str,
    /// Extra check on a value of the right type; `Err` is the reason.
    pub check: fn(&ParameterValue) -> Result<(), String>,
}

fn any(_: &ParameterValue) -> Result<(), String> {
    Ok(())
}

/// An integer parameter in one of the shared ranges (the `dept3r replay` flags use the same).
fn count_in(v: &ParameterValue, range: &Count) -> Result<(), String> {
    match v {
        ParameterValue::Integer(i) => range.check_i64(*i).map(|_| ()).map_err(|e| e.0),
        _ => Ok(()),
    }
}

/// A double parameter in one of the shared ranges; NaN and the infinities never are.
fn real_in(v: &ParameterValue, range: &Real) -> Result<(), String> {
    match v {
        ParameterValue::Double(d) => range.check(*d).map(|_| ()).map_err(|e| e.0),
        _ => Ok(()),
    }
}

/// `confidence_threshold`: a double (an absolute confidence) or a string (`1.5`, `q0.5`), held
/// as the string of the parsed filter, so the parameter keeps one type in the store.
fn confidence_value(v: &ParameterValue) -> Result<ParameterValue, String> {
    let filter = match v {
        ParameterValue::Double(d) => ConfidenceFilter::absolute(*d)?,
        ParameterValue::Integer(i) => ConfidenceFilter::absolute(*i as f64)?,
        ParameterValue::String(s) => s.parse()?,
        other => {
            return Err(format!(
                "expected a double or a string ({}), got {} {other:?}",
                ConfidenceFilter::describe(),
                type_name(other)
            ))
        }
    };
    Ok(ParameterValue::String(filter.to_string()))
}

fn one_of(v: &ParameterValue, allowed: &[&str]) -> Result<(), String> {
    match v {
        ParameterValue::String(s) if allowed.contains(&s.as_str()) => Ok(()),
        ParameterValue::String(s) => Err(format!("{s:?} is not one of {allowed:?}")),
        _ => Ok(()),
    }
}

fn frame_id(v: &ParameterValue) -> Result<(), String> {
    match v {
        ParameterValue::String(s)
            if !s.is_empty()
                && !s.starts_with('/')
                && s.chars()
                    .all(|c| c.is_ascii_alphanumeric() || "_/".contains(c)) =>
        {
            Ok(())
        }
        ParameterValue::String(s) => Err(format!(
            "frame id {s:?} must be non-empty, without a leading /, of letters, digits, _ and /"
        )),
        _ => Ok(()),
    }
}

fn optional_frame_id(v: &ParameterValue) -> Result<(), String> {
    match v {
        ParameterValue::String(s) if s.is_empty() => Ok(()),
        other => frame_id(other),
    }
}

fn device(v: &ParameterValue) -> Result<(), String> {
    match v {
        ParameterValue::String(s)
            if s == "cpu"
                || s == "cuda"
                || s.strip_prefix("cuda:")
                    .is_some_and(|n| n.parse::<usize>().is_ok()) =>
        {
            Ok(())
        }
        ParameterValue::String(s) => Err(format!("device {s:?} is not cpu, cuda or cuda:N")),
        _ => Ok(()),
    }
}

use ParameterValue as P;

/// The spelling of an enum value, shared by the parameter and the `dept3r replay` flag.
pub fn value_name<E: clap::ValueEnum>(v: &E) -> String {
    v.to_possible_value()
        .map(|p| p.get_name().to_string())
        .unwrap_or_default()
}

fn value_names<E: clap::ValueEnum>() -> Vec<String> {
    E::value_variants().iter().map(value_name).collect()
}

fn one_of_enum<E: clap::ValueEnum>(v: &ParameterValue) -> Result<(), String> {
    let names = value_names::<E>();
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    one_of(v, &names)
}

fn parse_enum<E: clap::ValueEnum>(s: &str) -> Option<E> {
    E::from_str(s, false).ok()
}

/// Every parameter the node declares. The defaults are [`Settings::default`], so the engine
/// and pairing ones are [`EngineConfig::default`] and [`SyncConfig::default`].
pub fn declarations() -> Vec<Decl> {
    let d = Settings::default();
    let b = |name, default: bool, description| Decl {
        name,
        default: P::Boolean(default),
        change: Change::Live,
        description,
        check: any,
    };
    let int = |v: usize| P::Integer(v as i64);
    vec![
        Decl {
            name: "model.weights",
            default: P::String(String::new()),
            change: Change::Startup,
            description: "safetensors weights; empty: the bundled default model",
            check: any,
        },
        Decl {
            name: "model.config",
            default: P::String(String::new()),
            change: Change::Startup,
            description: "model config name (tiny, vggt-1b, ...) or JSON path; empty: inferred",
            check: any,
        },
        Decl {
            name: "model.input_width",
            default: P::Integer(0),
            change: Change::Startup,
            description: "model input width in pixels, a multiple of 14 in 14..=1036; 0: the model's own",
            check: |v| match v {
                P::Integer(0) => Ok(()),
                v => count_in(v, &ranges::INPUT_WIDTH),
            },
        },
        Decl {
            name: "model.precision",
            default: P::String(String::new()),
            change: Change::Startup,
            description: "precision of the transformer's matrix products: f32, bf16 or f16; \
                          empty: bf16 on CUDA, f32 on the CPU (bf16 is ~1.8x faster on CPUs with AMX)",
            check: |v| match v {
                P::String(p) if p.is_empty() => Ok(()),
                P::String(p) => p
                    .parse::<crate::model::MatmulPrecision>()
                    .map(|_| ())
                    .map_err(|e| e.to_string()),
                _ => Ok(()),
            },
        },
        Decl {
            name: "device",
            default: P::String(d.device.clone()),
            change: Change::Startup,
            description: "cpu, cuda or cuda:N",
            check: device,
        },
        Decl {
            name: "window_size",
            default: int(d.window_size),
            change: Change::Live,
            description: "frames per window (2..=64); a change applies from the next window",
            check: |v| count_in(v, &ranges::WINDOW),
        },
        Decl {
            name: "stride",
            default: int(d.stride),
            change: Change::Live,
            description: "run the model every `stride` frames (1..=64)",
            check: |v| count_in(v, &ranges::STRIDE),
        },
        Decl {
            name: "track_mode",
            default: P::String(value_name(&d.track_mode)),
            change: Change::Live,
            description: "query (one pass per window) or over_window (one pass per frame time)",
            check: one_of_enum::<TrackMode>,
        },
        Decl {
            name: "track_source",
            default: P::String(value_name(&d.track_source)),
            change: Change::Live,
            description: "tracker (the track head), motion (the motion head) or auto (the motion head when the model has one, else the track head)",
            check: one_of_enum::<TrackSource>,
        },
        Decl {
            name: "track_chunk",
            default: int(d.track_chunk),
            change: Change::Startup,
            description: "queries per track-head run, 0 for as many as fit a 4 GiB budget; a chunk smaller than the track grid changes the tracks (0..=1048576)",
            check: |v| count_in(v, &ranges::TRACK_CHUNK_PARAM),
        },
        Decl {
            name: "track_step",
            default: int(d.track_step),
            change: Change::Live,
            description: "spacing of the track grid in model-input pixels (1..=1036)",
            check: |v| count_in(v, &ranges::TRACK_STEP),
        },
        Decl {
            name: "motion_source",
            default: P::String(value_name(&d.motion_source)),
            change: Change::Live,
            description: "frame whose motion ~/motion shows: oldest or previous",
            check: one_of_enum::<MotionSource>,
        },
        Decl {
            name: "confidence_threshold",
            default: P::String(d.confidence_threshold.to_string()),
            change: Change::Live,
            description: "pixels this filter drops are NaN and start no track: an absolute \
                          confidence (a double or a string, 0..=1e6) or qQ, a per-frame quantile \
                          (q0.5 drops each frame's least confident half)",
            check: |v| confidence_value(v).map(|_| ()),
        },
        Decl {
            name: "world_frame",
            default: P::String(d.world_frame.clone()),
            change: Change::Live,
            description: "frame of ~/window_state's per-run world (the window's oldest camera); not on TF",
            check: frame_id,
        },
        Decl {
            name: "odom_frame",
            default: P::String(d.world.odom_frame.clone()),
            change: Change::Live,
            description: "persistent odometry frame (REP-103 axes at the first camera) of ~/odom, ~/path, ~/map and TF",
            check: frame_id,
        },
        Decl {
            name: "base_frame",
            default: P::String(d.world.base_frame.clone()),
            change: Change::Startup,
            description: "\"\": TF <image frame> -> odom_frame; a frame (base_link): read base_frame -> image frame off /tf_static and publish odom_frame -> base_frame",
            check: optional_frame_id,
        },
        Decl {
            name: "path.max_poses",
            default: int(d.world.path_max_poses),
            change: Change::Live,
            description: "poses ~/path keeps, the oldest dropped first (1..=1000000)",
            check: |v| count_in(v, &ranges::PATH_POSES),
        },
        Decl {
            name: "map.voxel_size",
            default: P::Double(d.world.map_voxel_size),
            change: Change::Live,
            description: "voxel edge of ~/map in odom_frame units (1e-6..=1000)",
            check: |v| real_in(v, &ranges::MAP_VOXEL),
        },
        Decl {
            name: "map.max_points",
            default: int(d.world.map_max_points),
            change: Change::Live,
            description: "points ~/map keeps, the oldest voxels dropped first (1..=10000000)",
            check: |v| count_in(v, &ranges::MAP_POINTS),
        },
        Decl {
            name: "map.rate",
            default: P::Double(d.world.map_rate),
            change: Change::Live,
            description: "largest ~/map rate in Hz of image stamps (0.001..=100)",
            check: |v| real_in(v, &ranges::MAP_RATE),
        },
        Decl {
            name: "depth_topic",
            default: P::String(String::new()),
            change: Change::Startup,
            description: "depth image topic (sensor_msgs/Image 16UC1 mm or 32FC1 m, registered to the image): outputs in metres; empty: none, the model's scale",
            check: any,
        },
        Decl {
            name: "sync_slop",
            default: P::Double(d.sync_slop_ns as f64 / 1e9),
            change: Change::Startup,
            description: "largest image/camera_info stamp difference for a nearest match, s (0..=10)",
            check: |v| real_in(v, &ranges::SYNC_SLOP_S),
        },
        Decl {
            name: "queue_size",
            default: int(d.queue_size),
            change: Change::Startup,
            description: "paired frames waiting for the worker (1..=1000); when full the oldest is dropped",
            check: |v| count_in(v, &ranges::QUEUE),
        },
        Decl {
            name: "rectify",
            default: P::String(value_name(&d.rectify)),
            change: Change::Startup,
            description: "undistort by camera_info D/R/P before preprocessing: auto (when D is non-zero), on or off (the images are rectified)",
            check: one_of_enum::<RectifyMode>,
        },
        Decl {
            name: "info_max_age",
            default: P::Double(d.info_max_age_ns as f64 / 1e9),
            change: Change::Startup,
            description: "largest image/camera_info stamp difference for falling back to the \
                          latest camera_info, s (0..=86400); further, the image is dropped as stale",
            check: |v| real_in(v, &ranges::INFO_MAX_AGE_S),
        },
        Decl {
            name: "image_transport",
            default: P::String(d.image_transport.name().into()),
            change: Change::Startup,
            description: "raw: subscribe <image> (sensor_msgs/Image); compressed: subscribe \
                          <image>/compressed (sensor_msgs/CompressedImage) instead",
            check: |v| one_of(v, &[ImageTransport::Raw.name(), ImageTransport::Compressed.name()]),
        },
        Decl {
            name: "subscribe_compressed",
            default: P::Boolean(false),
            change: Change::Startup,
            description: "deprecated alias: true means image_transport compressed",
            check: any,
        },
        Decl {
            name: "lifecycle",
            default: P::Boolean(d.lifecycle),
            change: Change::Startup,
            description: "managed node: start unconfigured and follow lifecycle_msgs transitions \
                          (configure loads the model, activate starts publishing)",
            check: any,
        },
        Decl {
            name: "use_sim_time",
            default: P::Boolean(d.use_sim_time),
            change: Change::Startup,
            description: "report times (diagnostics stamps, latency) on the /clock time \
                          (rosgraph_msgs/Clock) instead of the system clock",
            check: any,
        },
        Decl {
            name: "output_qos.reliability",
            default: P::String(if d.output_reliable { "reliable" } else { "best_effort" }.into()),
            change: Change::Startup,
            description: "QoS of the large outputs (points, motion, depth); the others are reliable",
            check: |v| one_of(v, &["best_effort", "reliable"]),
        },
        Decl {
            name: "output_qos.depth",
            default: int(d.output_depth),
            change: Change::Startup,
            description: "history depth of the large outputs (1..=1000)",
            check: |v| count_in(v, &ranges::QUEUE),
        },
        b("publish_tf", d.publish.tf, "publish <image frame> -> odom_frame (odom_frame -> base_frame with base_frame) on /tf"),
        b("publish_points", d.publish.points, "publish ~/points"),
        b("publish_motion", d.publish.motion, "publish ~/motion"),
        b("publish_tracks", d.publish.tracks, "publish ~/tracks (TrackArray)"),
        b(
            "publish_track_markers",
            d.publish.track_markers,
            "publish ~/track_markers (MarkerArray)",
        ),
        b("publish_depth", d.publish.depth, "publish ~/depth"),
        b(
            "publish_window_state",
            d.publish.window_state,
            "publish ~/window_state (WindowState)",
        ),
        b("publish_odom", d.publish.odom, "publish ~/odom (Odometry)"),
        b("publish_path", d.publish.path, "publish ~/path (Path)"),
        b("publish_map", d.publish.map, "publish ~/map (PointCloud2)"),
        Decl {
            name: "ipc.enable",
            default: P::Boolean(d.ipc_enable),
            change: Change::Startup,
            description: "also publish points, motion, depth and tracks over iceoryx2 shared memory (services dept3r/<node>/...)",
            check: any,
        },
    ]
}

/// The shared range a numeric parameter is held to, for its descriptor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Bounds {
    Count(&'static Count),
    Real(&'static Real),
}

/// The range of the declared parameter `name`, if it has one (the same one its check uses;
/// a unit test holds the two together).
pub fn bounds(name: &str) -> Option<Bounds> {
    use Bounds::{Count as C, Real as R};
    Some(match name {
        "model.input_width" => C(&ranges::INPUT_WIDTH),
        "window_size" => C(&ranges::WINDOW),
        "stride" => C(&ranges::STRIDE),
        "track_step" => C(&ranges::TRACK_STEP),
        "track_chunk" => C(&ranges::TRACK_CHUNK_PARAM),
        "sync_slop" => R(&ranges::SYNC_SLOP_S),
        "info_max_age" => R(&ranges::INFO_MAX_AGE_S),
        "queue_size" | "output_qos.depth" => C(&ranges::QUEUE),
        "path.max_poses" => C(&ranges::PATH_POSES),
        "map.max_points" => C(&ranges::MAP_POINTS),
        "map.voxel_size" => R(&ranges::MAP_VOXEL),
        "map.rate" => R(&ranges::MAP_RATE),
        _ => return None,
    })
}

fn type_name(v: &ParameterValue) -> &'static str {
    match v {
        P::NotSet => "not set",
        P::Boolean(_) => "bool",
        P::Integer(_) => "integer",
        P::Double(_) => "double",
        P::String(_) => "string",
        P::ByteArray(_) => "byte array",
        P::BooleanArray(_) => "bool array",
        P::IntegerArray(_) => "integer array",
        P::DoubleArray(_) => "double array",
        P::StringArray(_) => "string array",
    }
}

/// Checks `value` for the declared parameter `name` and returns it with an integer widened to
/// a double where a double is declared.
pub fn validate(name: &str, value: &ParameterValue) -> Result<ParameterValue, String> {
    let decls = declarations();
    let Some(d) = decls.iter().find(|d| d.name == name) else {
        return Err(format!("parameter {name:?} is not declared by this node"));
    };
    if name == "confidence_threshold" {
        return confidence_value(value).map_err(|e| format!("parameter {name}: {e}"));
    }
    let v = match (&d.default, value) {
        (P::Double(_), P::Integer(i)) => P::Double(*i as f64),
        (a, b) if std::mem::discriminant(a) == std::mem::discriminant(b) => b.clone(),
        (a, b) => {
            return Err(format!(
                "parameter {name}: expected {}, got {} {b:?}",
                type_name(a),
                type_name(b)
            ))
        }
    };
    (d.check)(&v).map_err(|e| format!("parameter {name}: {e}"))?;
    Ok(v)
}

/// The value the parameter store holds for a set of `value`: the validated form (a double's
/// integer widened, `confidence_threshold`'s double as its string), so that a set in either
/// accepted type matches the declared one. A value that fails validation is passed on as it is,
/// for the store's own type check and the validator to refuse with their reasons; a bad
/// `confidence_threshold` number goes on as its string, so the refusal names the value
/// rather than a change of type.
pub fn stored_form(name: &str, value: ParameterValue) -> ParameterValue {
    match validate(name, &value) {
        Ok(v) => v,
        Err(_) if name == "confidence_threshold" => match value {
            P::Double(d) => P::String(d.to_string()),
            P::Integer(i) => P::String(i.to_string()),
            other => other,
        },
        Err(_) => value,
    }
}

/// A YAML value as a parameter value.
pub fn from_yaml(v: &Value) -> anyhow::Result<ParameterValue> {
    Ok(match v {
        Value::Bool(b) => P::Boolean(*b),
        Value::Number(n) => match n.as_i64() {
            Some(i) => P::Integer(i),
            None => P::Double(
                n.as_f64()
                    .ok_or_else(|| anyhow!("number {n} out of range"))?,
            ),
        },
        Value::String(s) => P::String(s.clone()),
        Value::Sequence(items) => {
            let all = |f: fn(&Value) -> bool| items.iter().all(f);
            if items.is_empty() {
                bail!("empty lists have no type; give at least one element")
            } else if all(Value::is_bool) {
                P::BooleanArray(items.iter().filter_map(Value::as_bool).collect())
            } else if all(|x| x.is_i64()) {
                P::IntegerArray(items.iter().filter_map(Value::as_i64).collect())
            } else if all(Value::is_number) {
                P::DoubleArray(items.iter().filter_map(Value::as_f64).collect())
            } else if all(Value::is_string) {
                P::StringArray(
                    items
                        .iter()
                        .filter_map(|x| x.as_str().map(String::from))
                        .collect(),
                )
            } else {
                bail!("list {v:?} mixes element types")
            }
        }
        Value::Null => bail!("null is not a parameter value"),
        Value::Mapping(_) => bail!("a map is not a parameter value here"),
        Value::Tagged(t) => from_yaml(&t.value)?,
    })
}

fn flatten(prefix: &str, v: &Value, out: &mut Vec<(String, Value)>) -> anyhow::Result<()> {
    match v {
        Value::Mapping(m) => {
            for (k, v) in m {
                let k = match k {
                    Value::String(s) => s.clone(),
                    Value::Number(n) => n.to_string(),
                    Value::Bool(b) => b.to_string(),
                    other => bail!("parameter key {other:?} under {prefix:?} is not a name"),
                };
                let name = if prefix.is_empty() {
                    k
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&name, v, out)?;
            }
        }
        other => out.push((prefix.to_string(), other.clone())),
    }
    Ok(())
}

/// Whether a params-file key (`/ns/name`, `name`, `/**`, `/ns/*`, `/**/name`) selects `fqn`.
pub fn key_matches(key: &str, fqn: &str) -> bool {
    let key = key.strip_prefix('/').unwrap_or(key);
    let k: Vec<&str> = key.split('/').collect();
    let n: Vec<&str> = fqn.trim_start_matches('/').split('/').collect();
    fn m(k: &[&str], n: &[&str]) -> bool {
        match (k.first(), n.first()) {
            (None, None) => true,
            (Some(&"**"), _) => m(&k[1..], n) || (!n.is_empty() && m(k, &n[1..])),
            (Some(&"*"), Some(_)) => m(&k[1..], &n[1..]),
            (Some(a), Some(b)) if a == b => m(&k[1..], &n[1..]),
            _ => false,
        }
    }
    m(&k, &n)
}

/// The `(name, value)` pairs a params file gives the node `fqn`, in file order.
pub fn params_from_file(path: &Path, fqn: &str) -> anyhow::Result<Vec<(String, Value)>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read params file {}", path.display()))?;
    params_from_str(&text, fqn).with_context(|| format!("params file {}", path.display()))
}

/// [`params_from_file`] on text.
pub fn params_from_str(text: &str, fqn: &str) -> anyhow::Result<Vec<(String, Value)>> {
    let doc: Value = serde_yaml::from_str(text).map_err(|e| anyhow!("not YAML: {e}"))?;
    let Value::Mapping(top) = doc else {
        bail!("the top level must be a map of node names");
    };
    let mut out = Vec::new();
    for (key, body) in &top {
        let Some(key) = key.as_str() else {
            bail!("top-level key {key:?} is not a node name");
        };
        if !key_matches(key, fqn) {
            continue;
        }
        let Some(params) = body.get("ros__parameters") else {
            bail!("entry {key:?} has no ros__parameters map");
        };
        if !params.is_mapping() {
            bail!("{key}.ros__parameters is not a map");
        }
        flatten("", params, &mut out)?;
    }
    Ok(out)
}

/// The parameter values at start-up: defaults, then params files, then `-p`. Unknown names and
/// invalid values are errors naming the parameter and its source.
pub fn initial_values(
    ros: &RosArgs,
    fqn: &str,
) -> anyhow::Result<BTreeMap<String, ParameterValue>> {
    let mut values: BTreeMap<String, ParameterValue> = declarations()
        .into_iter()
        .map(|d| (d.name.to_string(), d.default))
        .collect();
    let mut apply = |name: &str, v: &Value, source: &str| -> anyhow::Result<()> {
        let pv = from_yaml(v).map_err(|e| anyhow!("{source}: parameter {name}: {e}"))?;
        let pv = validate(name, &pv).map_err(|e| anyhow!("{source}: {e}"))?;
        values.insert(name.to_string(), pv);
        Ok(())
    };
    for f in &ros.params_files {
        for (name, v) in params_from_file(f, fqn)? {
            apply(&name, &v, &format!("params file {}", f.display()))?;
        }
    }
    for (name, v) in &ros.params {
        apply(name, v, "-p")?;
    }
    Ok(values)
}

/// Typed view of the parameter values.
#[derive(Debug, Clone, PartialEq)]
pub struct Settings {
    pub model_weights: Option<String>,
    pub model_config: Option<String>,
    pub model_input_width: Option<usize>,
    /// `None`: the device's default.
    pub model_precision: Option<crate::model::MatmulPrecision>,
    pub device: String,
    pub window_size: usize,
    pub stride: usize,
    pub track_mode: crate::pipeline::TrackMode,
    pub track_source: crate::pipeline::TrackSource,
    /// Queries per track-head run; 0 for the memory-budget default.
    pub track_chunk: usize,
    pub track_step: usize,
    pub motion_source: crate::pipeline::MotionSource,
    pub confidence_threshold: ConfidenceFilter,
    pub world_frame: String,
    /// The persistent odometry frame, base frame, path and map.
    pub world: crate::pipeline::world::WorldConfig,
    /// Depth image topic for the metric scale; empty: none.
    pub depth_topic: String,
    pub sync_slop_ns: i64,
    pub info_max_age_ns: i64,
    pub queue_size: usize,
    pub image_transport: ImageTransport,
    /// Start unconfigured and follow lifecycle transitions.
    pub lifecycle: bool,
    /// Report times on `/clock`.
    pub use_sim_time: bool,
    /// Undistortion of the input images (`pipeline::rectify`).
    pub rectify: RectifyMode,
    pub output_reliable: bool,
    pub output_depth: usize,
    pub publish: Publish,
    pub ipc_enable: bool,
}

/// Which image subscription the node makes (image_transport's transport hint).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum ImageTransport {
    /// `<image>`, sensor_msgs/Image.
    #[default]
    Raw,
    /// `<image>/compressed`, sensor_msgs/CompressedImage.
    Compressed,
}

impl ImageTransport {
    pub fn name(self) -> &'static str {
        match self {
            ImageTransport::Raw => "raw",
            ImageTransport::Compressed => "compressed",
        }
    }
}

/// The per-output enable flags.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Publish {
    pub tf: bool,
    pub points: bool,
    pub motion: bool,
    pub tracks: bool,
    pub track_markers: bool,
    pub depth: bool,
    pub window_state: bool,
    pub odom: bool,
    pub path: bool,
    pub map: bool,
}

impl Default for Publish {
    fn default() -> Self {
        Publish {
            tf: true,
            points: true,
            motion: true,
            tracks: true,
            track_markers: true,
            depth: true,
            window_state: true,
            odom: true,
            path: true,
            map: true,
        }
    }
}

impl Default for Settings {
    /// The one source of the node's defaults: the engine and pairing settings are the
    /// pipeline's own defaults (which `dept3r replay` uses too); the rest is the node's.
    fn default() -> Self {
        let e = EngineConfig::default();
        Settings {
            model_weights: None,
            model_config: None,
            model_input_width: None,
            model_precision: None,
            device: crate::pipeline::engine::DEFAULT_DEVICE.into(),
            window_size: e.window,
            stride: e.stride,
            track_mode: e.track_mode,
            track_source: e.track_source,
            track_chunk: 0,
            track_step: e.track_step,
            motion_source: e.motion_source,
            confidence_threshold: e.conf_threshold,
            world_frame: e.world_frame,
            world: e.world,
            sync_slop_ns: SyncConfig::default().slop_ns,
            depth_topic: String::new(),
            info_max_age_ns: SyncConfig::default().info_max_age_ns,
            queue_size: 2,
            image_transport: ImageTransport::Raw,
            lifecycle: false,
            use_sim_time: false,
            rectify: RectifyMode::default(),
            output_reliable: false,
            output_depth: 2,
            publish: Publish::default(),
            ipc_enable: false,
        }
    }
}

impl Settings {
    /// Builds the settings from validated values (missing names fall back to the defaults).
    pub fn from_values(values: &BTreeMap<String, ParameterValue>) -> Self {
        let decls = declarations();
        let get = |n: &str| -> ParameterValue {
            values
                .get(n)
                .cloned()
                .or_else(|| {
                    decls
                        .iter()
                        .find(|d| d.name == n)
                        .map(|d| d.default.clone())
                })
                .unwrap_or(P::NotSet)
        };
        let s = |n: &str| match get(n) {
            P::String(s) => s,
            _ => String::new(),
        };
        let i = |n: &str| match get(n) {
            P::Integer(i) => i.max(0) as usize,
            _ => 0,
        };
        let f = |n: &str| match get(n) {
            P::Double(d) => d,
            P::Integer(i) => i as f64,
            _ => 0.0,
        };
        let b = |n: &str| matches!(get(n), P::Boolean(true));
        let opt = |v: String| (!v.is_empty()).then_some(v);
        Settings {
            model_weights: opt(s("model.weights")),
            model_config: opt(s("model.config")),
            model_input_width: Some(i("model.input_width")).filter(|w| *w > 0),
            // Checked by the declaration, so a value that does not parse cannot get here.
            model_precision: s("model.precision").parse().ok(),
            device: s("device"),
            window_size: i("window_size"),
            stride: i("stride"),
            // Checked by the declarations, so the fallbacks are not reached.
            track_mode: parse_enum(&s("track_mode")).unwrap_or_default(),
            track_source: parse_enum(&s("track_source")).unwrap_or_default(),
            track_chunk: i("track_chunk"),
            track_step: i("track_step").max(1),
            motion_source: parse_enum(&s("motion_source")).unwrap_or_default(),
            confidence_threshold: confidence_value(&get("confidence_threshold"))
                .ok()
                .and_then(|v| match v {
                    P::String(s) => s.parse().ok(),
                    _ => None,
                })
                .unwrap_or_default(),
            world_frame: s("world_frame"),
            world: crate::pipeline::world::WorldConfig {
                odom_frame: s("odom_frame"),
                base_frame: s("base_frame"),
                path_max_poses: i("path.max_poses").max(1),
                map_voxel_size: f("map.voxel_size"),
                map_max_points: i("map.max_points").max(1),
                map_rate: f("map.rate"),
                ..Default::default()
            },
            depth_topic: s("depth_topic"),
            sync_slop_ns: (f("sync_slop") * 1e9).round() as i64,
            info_max_age_ns: (f("info_max_age") * 1e9).round() as i64,
            queue_size: i("queue_size").max(1),
            image_transport: if s("image_transport") == ImageTransport::Compressed.name()
                || b("subscribe_compressed")
            {
                ImageTransport::Compressed
            } else {
                ImageTransport::Raw
            },
            lifecycle: b("lifecycle"),
            use_sim_time: b("use_sim_time"),
            rectify: parse_enum(&s("rectify")).unwrap_or_default(),
            output_reliable: s("output_qos.reliability") == "reliable",
            output_depth: i("output_qos.depth").max(1),
            publish: Publish {
                tf: b("publish_tf"),
                points: b("publish_points"),
                motion: b("publish_motion"),
                tracks: b("publish_tracks"),
                track_markers: b("publish_track_markers"),
                depth: b("publish_depth"),
                window_state: b("publish_window_state"),
                odom: b("publish_odom"),
                path: b("publish_path"),
                map: b("publish_map"),
            },
            ipc_enable: b("ipc.enable"),
        }
    }

    /// Checks every count, size and threshold against [`crate::ranges`] (the table the
    /// `dept3r` flags use), naming the parameter. [`validate`] already holds each value set
    /// through a declaration to this; settings built some other way are checked here.
    pub fn validate(&self) -> Result<(), String> {
        let count = |name: &str, range: &Count, v: usize| {
            range
                .check_usize(v)
                .map(|_| ())
                .map_err(|e| format!("parameter {name}: {e}"))
        };
        let real = |name: &str, range: &Real, v: f64| {
            range
                .check(v)
                .map(|_| ())
                .map_err(|e| format!("parameter {name}: {e}"))
        };
        if let Some(w) = self.model_input_width {
            count("model.input_width", &ranges::INPUT_WIDTH, w)?;
        }
        count("window_size", &ranges::WINDOW, self.window_size)?;
        count("stride", &ranges::STRIDE, self.stride)?;
        count("track_step", &ranges::TRACK_STEP, self.track_step)?;
        self.confidence_threshold
            .check()
            .map_err(|e| format!("parameter confidence_threshold: {e}"))?;
        real(
            "sync_slop",
            &ranges::SYNC_SLOP_S,
            self.sync_slop_ns as f64 / 1e9,
        )?;
        real(
            "info_max_age",
            &ranges::INFO_MAX_AGE_S,
            self.info_max_age_ns as f64 / 1e9,
        )?;
        count("queue_size", &ranges::QUEUE, self.queue_size)?;
        count("output_qos.depth", &ranges::QUEUE, self.output_depth)?;
        let w = &self.world;
        count("path.max_poses", &ranges::PATH_POSES, w.path_max_poses)?;
        count("map.max_points", &ranges::MAP_POINTS, w.map_max_points)?;
        real("map.voxel_size", &ranges::MAP_VOXEL, w.map_voxel_size)?;
        real("map.rate", &ranges::MAP_RATE, w.map_rate)?;
        if self.device.is_empty() {
            return Err("parameter device: empty (cpu, cuda or cuda:N)".into());
        }
        Ok(())
    }

    /// The image/CameraInfo pairing these parameters select.
    pub fn sync(&self) -> SyncConfig {
        SyncConfig {
            slop_ns: self.sync_slop_ns,
            info_max_age_ns: self.info_max_age_ns,
            ..SyncConfig::default()
        }
    }

    /// The engine settings these parameters select.
    pub fn engine(&self) -> crate::pipeline::EngineConfig {
        crate::pipeline::EngineConfig {
            window: self.window_size,
            stride: self.stride,
            conf_threshold: self.confidence_threshold,
            motion_source: self.motion_source,
            track_mode: self.track_mode,
            track_source: self.track_source,
            track_step: self.track_step,
            world_frame: self.world_frame.clone(),
            world: self.world.clone(),
            depth_slop_ns: self.sync_slop_ns,
            ..Default::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_pipeline_defaults() {
        let s = Settings::from_values(&BTreeMap::new());
        assert_eq!(s, Settings::default());
        assert_eq!(s.engine(), EngineConfig::default());
        assert_eq!(s.sync_slop_ns, SyncConfig::default().slop_ns);
        let decl = |n: &str| {
            declarations()
                .into_iter()
                .find(|d| d.name == n)
                .unwrap()
                .default
        };
        assert_eq!(decl("sync_slop"), P::Double(0.02));
        assert_eq!(decl("track_mode"), P::String("query".into()));
        assert_eq!(
            value_name(&TrackMode::OverWindow),
            "over_window",
            "the node's spelling"
        );
    }

    #[test]
    fn launch_yaml_holds_every_parameter_at_its_default() {
        let text = include_str!("../../launch/dept3r.yaml");
        let pairs = params_from_str(text, "/dept3r").unwrap();
        let mut seen = std::collections::BTreeSet::new();
        for (name, v) in &pairs {
            let d = declarations().into_iter().find(|d| d.name == name);
            let d = d.unwrap_or_else(|| panic!("launch/dept3r.yaml: {name} is not declared"));
            let v = validate(name, &from_yaml(v).unwrap()).unwrap();
            assert_eq!(v, d.default, "launch/dept3r.yaml: {name}");
            assert!(
                seen.insert(name.clone()),
                "launch/dept3r.yaml: {name} twice"
            );
        }
        for d in declarations() {
            assert!(seen.contains(d.name), "launch/dept3r.yaml lacks {}", d.name);
        }
    }

    #[test]
    fn docs_list_every_parameter_and_output_topic() {
        let doc = include_str!("../../docs/ros.md");
        for d in declarations() {
            assert!(
                doc.contains(&format!("| `{}` |", d.name)),
                "docs/ros.md lacks {}",
                d.name
            );
        }
        for t in crate::pipeline::topics::OutputTopic::ALL {
            let row = format!("| `{}` | `{}` |", t.name(), t.type_name());
            assert!(doc.contains(&row), "docs/ros.md lacks {row}");
        }
    }

    #[test]
    fn bounds_are_the_ranges_the_checks_use() {
        for d in declarations() {
            let Some(b) = bounds(d.name) else {
                // A numeric parameter without bounds would describe no range.
                assert!(
                    !matches!(d.default, P::Integer(_) | P::Double(_)),
                    "{} has no bounds",
                    d.name
                );
                continue;
            };
            let (inside, below, above) = match b {
                Bounds::Count(c) => (
                    P::Integer(c.max as i64),
                    P::Integer(c.min as i64 - 1),
                    P::Integer(c.max as i64 + 1),
                ),
                Bounds::Real(r) => (
                    P::Double(r.max),
                    P::Double(r.min - 1.0),
                    P::Double(r.max * 2.0 + 1.0),
                ),
            };
            assert!(validate(d.name, &inside).is_ok(), "{}", d.name);
            assert!(validate(d.name, &above).is_err(), "{}", d.name);
            // model.input_width also takes 0 ("the model's own"), just below its range.
            if d.name != "model.input_width" {
                assert!(validate(d.name, &below).is_err(), "{}", d.name);
            }
        }
    }

    #[test]
    fn image_transport_info_max_age_and_sim_time_are_typed() {
        let values = BTreeMap::from([
            (
                "image_transport".to_string(),
                P::String("compressed".into()),
            ),
            ("info_max_age".to_string(), P::Double(2.5)),
            ("use_sim_time".to_string(), P::Boolean(true)),
            ("lifecycle".to_string(), P::Boolean(true)),
        ]);
        let s = Settings::from_values(&values);
        assert_eq!(s.image_transport, ImageTransport::Compressed);
        assert_eq!(s.info_max_age_ns, 2_500_000_000);
        assert_eq!(s.sync().info_max_age_ns, 2_500_000_000);
        assert!(s.use_sim_time && s.lifecycle);
        let e = validate("info_max_age", &P::Double(f64::NAN)).unwrap_err();
        assert!(e.contains("info_max_age"), "{e}");
        assert!(validate("image_transport", &P::String("theora".into())).is_err());
    }

    #[test]
    fn enum_values_are_checked_and_parsed() {
        assert!(validate("track_mode", &P::String("over_window".into())).is_ok());
        assert!(validate("track_mode", &P::String("over-window".into())).is_err());
        let values = BTreeMap::from([
            ("track_mode".to_string(), P::String("over_window".into())),
            ("motion_source".to_string(), P::String("previous".into())),
            ("track_step".to_string(), P::Integer(7)),
        ]);
        let e = Settings::from_values(&values).engine();
        assert_eq!(
            (e.track_mode, e.motion_source, e.track_step),
            (TrackMode::OverWindow, MotionSource::Previous, 7)
        );
    }

    #[test]
    fn yaml_typing() {
        let y = |s: &str| from_yaml(&serde_yaml::from_str(s).unwrap()).unwrap();
        assert_eq!(y("8"), P::Integer(8));
        assert_eq!(y("1.5"), P::Double(1.5));
        assert_eq!(y("true"), P::Boolean(true));
        assert_eq!(y("map"), P::String("map".into()));
        assert_eq!(y("'8'"), P::String("8".into()));
        assert_eq!(y("[1, 2]"), P::IntegerArray(vec![1, 2]));
        assert_eq!(y("[1, 2.5]"), P::DoubleArray(vec![1.0, 2.5]));
        assert_eq!(y("[a, b]"), P::StringArray(vec!["a".into(), "b".into()]));
        assert!(from_yaml(&serde_yaml::from_str("[1, a]").unwrap()).is_err());
    }

    #[test]
    fn model_precision_is_checked_and_typed() {
        use crate::model::MatmulPrecision;
        assert!(validate("model.precision", &P::String("bf16".into())).is_ok());
        assert!(validate("model.precision", &P::String(String::new())).is_ok());
        let e = validate("model.precision", &P::String("int8".into())).unwrap_err();
        assert!(e.contains("model.precision") && e.contains("int8"), "{e}");
        let settings = |v: &str| {
            let values = BTreeMap::from([("model.precision".to_string(), P::String(v.into()))]);
            Settings::from_values(&values).model_precision
        };
        assert_eq!(settings(""), None);
        assert_eq!(settings("bf16"), Some(MatmulPrecision::Bf16));
    }

    #[test]
    fn settings_validate_holds_each_field_to_the_shared_ranges() {
        assert_eq!(Settings::default().validate(), Ok(()));
        let bad = [
            (
                Settings {
                    window_size: usize::MAX,
                    ..Settings::default()
                },
                "window_size",
            ),
            (
                Settings {
                    stride: 0,
                    ..Settings::default()
                },
                "stride",
            ),
            (
                Settings {
                    model_input_width: Some(14000),
                    ..Settings::default()
                },
                "model.input_width",
            ),
            (
                Settings {
                    confidence_threshold: ConfidenceFilter::Absolute(f32::NAN),
                    ..Settings::default()
                },
                "confidence_threshold",
            ),
            (
                Settings {
                    sync_slop_ns: i64::MAX,
                    ..Settings::default()
                },
                "sync_slop",
            ),
            (
                Settings {
                    queue_size: 0,
                    ..Settings::default()
                },
                "queue_size",
            ),
        ];
        for (s, name) in bad {
            let e = s.validate().unwrap_err();
            assert!(e.contains(name) && e.contains("..="), "{name}: {e}");
        }
    }

    #[test]
    fn parameters_and_flags_share_the_ranges() {
        let e = validate("model.input_width", &P::Integer(14000)).unwrap_err();
        assert!(e.contains("14000") && e.contains("14..=1036"), "{e}");
        assert!(validate("model.input_width", &P::Integer(0)).is_ok());
        assert!(validate("model.input_width", &P::Integer(1036)).is_ok());
        let e = validate("window_size", &P::Integer(i64::MAX)).unwrap_err();
        assert!(e.contains("2..=64"), "{e}");
        let e = validate("window_size", &P::Integer(-5)).unwrap_err();
        assert!(e.contains("-5"), "{e}");
        let e = validate("sync_slop", &P::Double(f64::INFINITY)).unwrap_err();
        assert!(e.contains("sync_slop") && e.contains("finite"), "{e}");
        assert!(validate("sync_slop", &P::Double(0.5)).is_ok());
    }

    #[test]
    fn validation_names_the_reason() {
        assert_eq!(validate("window_size", &P::Integer(4)), Ok(P::Integer(4)));
        let e = validate("window_size", &P::Integer(1)).unwrap_err();
        assert!(
            e.contains("window_size") && e.contains("1 is outside"),
            "{e}"
        );
        let e = validate("window_size", &P::String("8".into())).unwrap_err();
        assert!(e.contains("expected integer"), "{e}");
        assert_eq!(
            validate("confidence_threshold", &P::Integer(2)),
            Ok(P::String("2".into()))
        );
        let e = validate("confidence_threshold", &P::Double(f64::NAN)).unwrap_err();
        assert!(e.contains("NaN"), "{e}");
        assert!(validate("track_mode", &P::String("sideways".into()))
            .unwrap_err()
            .contains("sideways"));
        assert!(validate("nope", &P::Integer(1))
            .unwrap_err()
            .contains("nope"));
        assert!(validate("world_frame", &P::String("/map".into())).is_err());
        assert!(validate("device", &P::String("cuda:1".into())).is_ok());
        assert!(validate("device", &P::String("tpu".into())).is_err());
        assert!(validate("model.input_width", &P::Integer(70)).is_ok());
        assert!(validate("model.input_width", &P::Integer(71)).is_err());
    }

    #[test]
    fn confidence_threshold_takes_a_double_or_either_string_form() {
        let ok = |v: P, want: &str| {
            assert_eq!(
                validate("confidence_threshold", &v),
                Ok(P::String(want.into())),
                "{v:?}"
            )
        };
        ok(P::Double(1.5), "1.5");
        ok(P::String("1.5".into()), "1.5");
        ok(P::String("q0.3".into()), "q0.3");
        ok(P::String(" Q0.3".into()), "q0.3");
        for (v, shown) in [
            (P::String("q1.5".into()), "\"q1.5\""),
            (P::String("q-0.1".into()), "\"q-0.1\""),
            (P::String("abc".into()), "\"abc\""),
            (P::String("qnan".into()), "\"qnan\""),
            (P::String(String::new()), "\"\""),
            (P::Double(f64::NAN), "NaN"),
            (P::Double(-2.0), "-2"),
            (P::Boolean(true), "bool"),
        ] {
            let e = validate("confidence_threshold", &v).unwrap_err();
            assert!(
                e.contains("confidence_threshold") && e.contains(shown),
                "{v:?}: {e}"
            );
        }
        // What the store is handed: one type, and a bad number as its string for the refusal.
        assert_eq!(
            stored_form("confidence_threshold", P::Double(2.5)),
            P::String("2.5".into())
        );
        assert_eq!(
            stored_form("confidence_threshold", P::Double(f64::NAN)),
            P::String("NaN".into())
        );
        assert_eq!(stored_form("window_size", P::Integer(1)), P::Integer(1));
        let values = BTreeMap::from([(
            "confidence_threshold".to_string(),
            P::String("q0.25".into()),
        )]);
        let s = Settings::from_values(&values);
        assert_eq!(s.confidence_threshold, ConfidenceFilter::Quantile(0.25));
        assert_eq!(s.engine().conf_threshold, ConfidenceFilter::Quantile(0.25));
        assert_eq!(
            Settings::default().confidence_threshold,
            ConfidenceFilter::DEFAULT
        );
    }

    #[test]
    fn params_file_keys_and_nesting() {
        let text = r#"
/**:
  ros__parameters:
    window_size: 4
    model:
      config: tiny
/cam0/recon:
  ros__parameters:
    stride: 2
other:
  ros__parameters:
    stride: 9
/cam0/*:
  ros__parameters:
    output_qos: {depth: 3}
"#;
        let p = params_from_str(text, "/cam0/recon").unwrap();
        let names: Vec<&str> = p.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(
            names,
            ["window_size", "model.config", "stride", "output_qos.depth"]
        );
        let p = params_from_str(text, "/other").unwrap();
        let names: Vec<&str> = p.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["window_size", "model.config", "stride"]);
        assert!(key_matches("/**/recon", "/a/b/recon"));
        assert!(key_matches("recon", "/recon"));
        assert!(!key_matches("/*", "/a/recon"));
        assert!(params_from_str("a: 1", "/a").is_err());
        assert!(params_from_str("[1]", "/a").is_err());
        assert!(params_from_str("/a: {foo: 1}", "/a").is_err());
    }

    #[test]
    fn apply_order_files_then_p() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("p.yaml");
        std::fs::write(
            &f,
            "/**:\n  ros__parameters:\n    window_size: 4\n    stride: 2\n",
        )
        .unwrap();
        let ros = RosArgs {
            params_files: vec![f.clone()],
            params: vec![("stride".into(), Value::Number(3.into()))],
            ..Default::default()
        };
        let v = initial_values(&ros, "/dept3r").unwrap();
        let s = Settings::from_values(&v);
        assert_eq!((s.window_size, s.stride), (4, 3));
        assert_eq!(s.world_frame, "dept3r_world");
        assert!(s.model_weights.is_none() && s.publish.points && !s.output_reliable);
        std::fs::write(&f, "/**:\n  ros__parameters:\n    window_size: 1\n").unwrap();
        let e = initial_values(&ros, "/dept3r").unwrap_err().to_string();
        assert!(e.contains("p.yaml") && e.contains("window_size"), "{e}");
        let ros = RosArgs {
            params: vec![("bogus".into(), Value::Number(3.into()))],
            ..Default::default()
        };
        let e = initial_values(&ros, "/dept3r").unwrap_err().to_string();
        assert!(e.contains("bogus"), "{e}");
    }
}
