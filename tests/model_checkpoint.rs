//! Checkpoint names, strictness and bad-input handling.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use dept3r::model::loading::RecordingBackend;
use dept3r::model::{save_checkpoint, Checkpoint, Dept3r, LoadError, LoadOptions, ModelConfig};

#[path = "support/tensors.rs"]
mod tensors;
use tensors::max_abs_diff;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn tiny_weights() -> PathBuf {
    fixtures().join("vggt_tiny_a/weights.safetensors")
}

fn track_weights() -> PathBuf {
    fixtures().join("vggt_track_a/weights.safetensors")
}

/// The track fixture's weights without the tensors `drop` selects, as a new checkpoint.
fn track_weights_without(dir: &std::path::Path, drop: impl Fn(&str) -> bool) -> PathBuf {
    let ckpt = Checkpoint::open(&track_weights()).unwrap();
    let kept: std::collections::HashMap<String, Tensor> = ckpt
        .shapes()
        .keys()
        .filter(|n| !drop(n))
        .map(|n| (n.clone(), ckpt.tensor(n, &Device::Cpu).unwrap()))
        .collect();
    let path = dir.join("partial.safetensors");
    candle_core::safetensors::save(&kept, &path).unwrap();
    path
}

#[test]
fn track_head_config_json_loads_as_written_in_the_issue() {
    let text = r#"{"features": 32, "out_channels": [16, 32, 64, 64], "intermediate_layer_idx": [0, 0, 1, 1],
                   "hidden_size": 64, "corr_levels": 7, "corr_radius": 4, "stride": 2, "iters": 4}"#;
    let t: dept3r::model::TrackHeadConfig = serde_json::from_str(text).unwrap();
    assert_eq!(t, dept3r::model::TrackHeadConfig::tiny());
    assert_eq!((t.depth, t.num_heads, t.num_virtual_tracks), (6, 8, 64));
    let mut cfg: serde_json::Value = serde_json::from_str(&ModelConfig::tiny().to_json()).unwrap();
    cfg["img_size"] = 154.into();
    cfg["track_head"] = serde_json::from_str(text).unwrap();
    assert_eq!(
        ModelConfig::from_json(&cfg.to_string()).unwrap(),
        ModelConfig::tiny_track()
    );
}

#[test]
fn a_checkpoint_without_the_track_head_loads_with_the_head_off() {
    let dir = tempfile::tempdir().unwrap();
    let path = track_weights_without(dir.path(), |n| n.starts_with("track_head."));
    let model = Dept3r::load(
        &path,
        Some(ModelConfig::tiny_track()),
        &LoadOptions::default(),
        &Device::Cpu,
    )
    .unwrap();
    assert!(!model.has_tracker());
    assert!(model.config().track_head.is_none());
    // And the full one has it.
    let model = Dept3r::load(
        &track_weights(),
        Some(ModelConfig::tiny_track()),
        &LoadOptions::default(),
        &Device::Cpu,
    )
    .unwrap();
    assert!(model.has_tracker());
}

#[test]
fn a_partial_track_head_is_an_error_naming_the_missing_tensor() {
    let dir = tempfile::tempdir().unwrap();
    let missing = "track_head.tracker.updateformer.time_blocks.3.attn.in_proj_weight";
    let path = track_weights_without(dir.path(), |n| n == missing);
    let e = err_of(Dept3r::load(
        &path,
        Some(ModelConfig::tiny_track()),
        &LoadOptions::default(),
        &Device::Cpu,
    ));
    assert!(e.contains(missing), "{e}");
}

#[test]
fn bad_track_head_configs_name_the_value() {
    let with = |edit: &dyn Fn(&mut dept3r::model::TrackHeadConfig)| {
        let mut c = ModelConfig::tiny_track();
        edit(c.track_head.as_mut().unwrap());
        format!("{:#}", c.validate().unwrap_err())
    };
    let e = with(&|t| t.num_heads = 5);
    assert!(
        e.contains("hidden_size 64") && e.contains("num_heads 5"),
        "{e}"
    );
    let e = with(&|t| t.corr_levels = 0);
    assert!(e.contains("corr_levels") && e.contains('0'), "{e}");
    let e = with(&|t| t.intermediate_layer_idx = [0, 0, 1, 9]);
    assert!(e.contains("intermediate_layer_idx 9"), "{e}");
    let e = with(&|t| t.features = 30);
    assert!(e.contains("features") && e.contains("30"), "{e}");
}

fn requested_names(cfg: &ModelConfig) -> BTreeMap<String, Vec<usize>> {
    let requested = Arc::new(Mutex::new(BTreeMap::new()));
    let vb = VarBuilder::from_backend(
        Box::new(RecordingBackend {
            requested: requested.clone(),
        }),
        DType::F32,
        Device::Cpu,
    );
    Dept3r::new(vb, cfg).unwrap();
    let names = requested.lock().unwrap().clone();
    names
}

#[test]
fn vggt_1b_config_asks_for_exactly_the_checkpoint_names() {
    let text = std::fs::read_to_string(fixtures().join("vggt1b_names.txt")).unwrap();
    let mut expected = BTreeMap::new();
    for line in text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
    {
        let mut parts = line.split_whitespace();
        let name = parts.next().unwrap().to_string();
        let shape: Vec<usize> = parts
            .next()
            .unwrap()
            .trim_matches(|c| c == '[' || c == ']')
            .split(',')
            .filter(|s| !s.is_empty())
            .map(|s| s.parse().unwrap())
            .collect();
        expected.insert(name, shape);
    }
    // The full checkpoint, track head included: 1403 + 394 track_head.* tensors.
    assert_eq!(expected.len(), 1797);
    assert_eq!(
        expected
            .keys()
            .filter(|k| k.starts_with("track_head."))
            .count(),
        394
    );
    let got = requested_names(&ModelConfig::vggt_1b());
    let missing: Vec<_> = expected.keys().filter(|k| !got.contains_key(*k)).collect();
    let extra: Vec<_> = got.keys().filter(|k| !expected.contains_key(*k)).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "missing {missing:?}\nextra {extra:?}"
    );
    for (name, shape) in &expected {
        assert_eq!(&got[name], shape, "shape of {name}");
    }
}

#[test]
fn dept3r_1b_adds_exactly_the_three_additions() {
    let base = requested_names(&ModelConfig::vggt_1b());
    let full = requested_names(&ModelConfig::dept3r_1b());
    let added: Vec<&String> = full.keys().filter(|k| !base.contains_key(*k)).collect();
    assert_eq!(added.len(), 62 + 1 + 2, "{added:?}");
    assert_eq!(full["aggregator.query_embed"], vec![1, 1, 1024]);
    assert_eq!(full["aggregator.intrinsic_embed.weight"], vec![1024, 3]);
    for (name, shape) in &base {
        if let Some(rest) = name.strip_prefix("point_head.") {
            assert_eq!(&full[&format!("motion_head.{rest}")], shape);
        }
    }
}

fn err_of<T, E: Into<anyhow::Error>>(r: Result<T, E>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => format!("{:#}", e.into()),
    }
}

fn load_error(path: &std::path::Path, config: Option<ModelConfig>) -> LoadError {
    match Dept3r::load(path, config, &LoadOptions::default(), &Device::Cpu) {
        Ok(_) => panic!("{} loaded", path.display()),
        Err(e) => e,
    }
}

#[test]
fn checkpoint_of_another_config_names_tensor_and_shapes() {
    let mut cfg = ModelConfig::tiny();
    cfg.dpt.features = 64;
    let e = err_of(Dept3r::load(
        &tiny_weights(),
        Some(cfg),
        &LoadOptions::default(),
        &Device::Cpu,
    ));
    assert!(
        e.contains("layer1_rn.weight") || e.contains("refinenet"),
        "{e}"
    );
    assert!(e.contains("[32,") && e.contains("[64,"), "{e}");
    let mut cfg = ModelConfig::tiny();
    cfg.dpt.features = 64;
    match load_error(&tiny_weights(), Some(cfg)) {
        LoadError::ShapeMismatch {
            name,
            found,
            expected,
            ..
        } => {
            assert!(name.contains(".scratch."), "{name}");
            assert_ne!(found, expected);
        }
        other => panic!("not a shape mismatch: {other}"),
    }
}

#[test]
fn missing_and_unexpected_tensors_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = Checkpoint::open(&tiny_weights()).unwrap();
    let all: Vec<(String, Tensor)> = ckpt
        .shapes()
        .keys()
        .map(|n| (n.clone(), ckpt.tensor(n, &Device::Cpu).unwrap()))
        .collect();
    // Missing one.
    let fewer: Vec<_> = all
        .iter()
        .filter(|(n, _)| n != "camera_head.embed_pose.bias")
        .cloned()
        .collect();
    let p = dir.path().join("fewer.safetensors");
    save_checkpoint(&p, &fewer, &ModelConfig::tiny(), &[]).unwrap();
    let e = err_of(Dept3r::load(
        &p,
        None,
        &LoadOptions::default(),
        &Device::Cpu,
    ));
    assert!(
        e.contains("camera_head.embed_pose.bias") && e.contains("missing"),
        "{e}"
    );
    match load_error(&p, None) {
        LoadError::MissingTensor { name, shape, .. } => {
            assert_eq!(name, "camera_head.embed_pose.bias");
            assert!(shape.is_some());
        }
        other => panic!("not a missing-tensor error: {other}"),
    }
    // One extra (not track_head): rejected. A track_head tensor: accepted.
    let mut more = all.clone();
    more.push((
        "point_head.extra".into(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    ));
    let p = dir.path().join("more.safetensors");
    save_checkpoint(&p, &more, &ModelConfig::tiny(), &[]).unwrap();
    let e = err_of(Dept3r::load(
        &p,
        None,
        &LoadOptions::default(),
        &Device::Cpu,
    ));
    assert!(e.contains("point_head.extra"), "{e}");
    match load_error(&p, None) {
        LoadError::UnexpectedTensors { tensors, .. } => {
            assert_eq!(tensors, vec![("point_head.extra".to_string(), vec![3])]);
        }
        other => panic!("not an unexpected-tensor error: {other}"),
    }
    let mut tracked = all.clone();
    tracked.push((
        "track_head.tracker.fmap_norm.weight".into(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    ));
    let p = dir.path().join("track.safetensors");
    save_checkpoint(&p, &tracked, &ModelConfig::tiny(), &[]).unwrap();
    // The config travels in the metadata: no config argument needed.
    let m = Dept3r::load(&p, None, &LoadOptions::default(), &Device::Cpu).unwrap();
    assert_eq!(m.config(), &ModelConfig::tiny());
}

#[test]
fn truncated_and_corrupt_files_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(tiny_weights()).unwrap();
    let p = dir.path().join("cut.safetensors");
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    let e = err_of(Dept3r::load(
        &p,
        Some(ModelConfig::tiny()),
        &LoadOptions::default(),
        &Device::Cpu,
    ));
    assert!(
        e.contains("cut.safetensors") && e.contains("truncated or corrupt"),
        "{e}"
    );
    let p = dir.path().join("junk.safetensors");
    std::fs::write(&p, b"\xff\xff\xff\xff\xff\xff\xff\x7fnot a header").unwrap();
    let e = err_of(Dept3r::load(
        &p,
        Some(ModelConfig::tiny()),
        &LoadOptions::default(),
        &Device::Cpu,
    ));
    assert!(e.contains("junk.safetensors"), "{e}");
    let p = dir.path().join("junk.pt");
    std::fs::write(&p, b"PK\x03\x04 definitely not a zip").unwrap();
    let e = err_of(Dept3r::load(
        &p,
        Some(ModelConfig::tiny()),
        &LoadOptions::default(),
        &Device::Cpu,
    ));
    assert!(e.contains("junk.pt"), "{e}");
    let e = err_of(Dept3r::load(
        &dir.path().join("none.safetensors"),
        None,
        &LoadOptions::default(),
        &Device::Cpu,
    ));
    assert!(e.contains("does not exist"), "{e}");
    assert!(matches!(
        load_error(&dir.path().join("none.safetensors"), None),
        LoadError::NotFound { .. }
    ));
    assert!(matches!(
        load_error(&dir.path().join("cut.safetensors"), None),
        LoadError::Safetensors { .. }
    ));
    assert!(matches!(
        load_error(&dir.path().join("junk.pt"), None),
        LoadError::Pickle { .. }
    ));
}

#[test]
fn plain_vggt_checkpoint_runs_reconstruction_only_or_dept3r_init() {
    let mut cfg = ModelConfig::tiny();
    cfg.motion_head = true;
    cfg.query_embed = true;
    cfg.intrinsic_embed = true;
    let plain = Dept3r::load(
        &tiny_weights(),
        Some(cfg.clone()),
        &LoadOptions::default(),
        &Device::Cpu,
    )
    .unwrap();
    assert!(!plain.has_motion());
    let init = Dept3r::load(
        &tiny_weights(),
        Some(cfg),
        &LoadOptions {
            dept3r_init_from_vggt: true,
            ..Default::default()
        },
        &Device::Cpu,
    )
    .unwrap();
    assert!(init.has_motion());
    let images = Tensor::rand(0f32, 1.0, (2, 3, 28, 42), &Device::Cpu).unwrap();
    let k = Tensor::new(
        &[[30f32, 0.0, 21.0], [0.0, 30.0, 14.0], [0.0, 0.0, 1.0]],
        &Device::Cpu,
    )
    .unwrap()
    .unsqueeze(0)
    .unwrap()
    .repeat((2, 1, 1))
    .unwrap();
    let out = init.forward(&images, Some(&k), 1).unwrap();
    // Motion head copied from the point head and zero embeddings: motion == point map.
    let d = max_abs_diff(&out.motion.unwrap(), &out.world_points);
    assert!(d < 1e-6, "{d}");
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let m = Dept3r::load(
        &tiny_weights(),
        Some(ModelConfig::tiny()),
        &LoadOptions::default(),
        &Device::Cpu,
    )
    .unwrap();
    let dev = Device::Cpu;
    let e = err_of(m.forward(
        &Tensor::zeros((2, 3, 30, 42), DType::F32, &dev).unwrap(),
        None,
        0,
    ));
    assert!(
        e.contains("multiple of the patch size 14") && e.contains("42x30"),
        "{e}"
    );
    let e = err_of(m.forward(
        &Tensor::zeros((2, 4, 28, 42), DType::F32, &dev).unwrap(),
        None,
        0,
    ));
    assert!(e.contains("3 (RGB) channels, got 4"), "{e}");
    let e = err_of(m.forward(
        &Tensor::zeros((0, 3, 28, 42), DType::F32, &dev).unwrap(),
        None,
        0,
    ));
    assert!(e.contains("no frames"), "{e}");
    let e = err_of(m.forward(
        &Tensor::zeros((2, 3, 28, 42), DType::F32, &dev).unwrap(),
        None,
        2,
    ));
    assert!(e.contains("query frame 2 is out of range for 2"), "{e}");
    let nan = Tensor::new(
        &[[f32::NAN, 0.0, 1.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]],
        &dev,
    )
    .unwrap();
    let k = Tensor::stack(&[&nan, &nan], 0).unwrap();
    let e = err_of(m.forward(
        &Tensor::zeros((2, 3, 28, 42), DType::F32, &dev).unwrap(),
        Some(&k),
        0,
    ));
    assert!(e.contains("NaN"), "{e}");
    let e = err_of(m.forward(
        &Tensor::zeros((3, 28, 42), DType::F32, &dev).unwrap(),
        None,
        0,
    ));
    assert!(e.contains("rank 3"), "{e}");
    let imgs = Tensor::full(f32::NAN, (1, 3, 28, 42), &dev).unwrap();
    let e = err_of(m.forward(&imgs, None, 0));
    assert!(e.contains("NaN"), "{e}");
}
