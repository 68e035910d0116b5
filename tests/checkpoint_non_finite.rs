//! A checkpoint holding NaN or an infinity is rejected at load, naming the tensor; the scan's
//! cost on the bundled model is printed (run with `--nocapture`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::Device;
use dept3r::model::loading::first_non_finite;
use dept3r::model::{Checkpoint, Dept3r, LoadOptions};
use safetensors::{Dtype, SafeTensors};

fn bundled() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/dept3r-tiny.safetensors")
}

/// The bundled checkpoint with element `index` of tensor `victim` (f32) set to `value`.
fn poisoned(out: &Path, victim: &str, index: usize, value: f32) {
    let bytes = std::fs::read(bundled()).unwrap();
    let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
    let metadata = meta.metadata().clone();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let mut owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    let t = owned.iter_mut().find(|t| t.0 == victim).unwrap();
    assert_eq!(t.1, Dtype::F32);
    t.3[4 * index..4 * index + 4].copy_from_slice(&value.to_le_bytes());
    let views: Vec<(String, safetensors::tensor::TensorView)> = owned
        .iter()
        .map(|(n, d, s, b)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap(),
            )
        })
        .collect();
    let metadata: Option<HashMap<String, String>> = metadata;
    safetensors::serialize_to_file(views, metadata, out).unwrap();
}

#[test]
fn a_nan_tensor_is_rejected_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let victim = "aggregator.frame_blocks.1.attn.qkv.weight";
    for (value, what) in [(f32::NAN, "NaN"), (f32::NEG_INFINITY, "an infinity")] {
        let p = dir.path().join("poisoned.safetensors");
        poisoned(&p, victim, 7, value);
        let e = match Dept3r::load(&p, None, &LoadOptions::default(), &Device::Cpu) {
            Ok(_) => panic!("a checkpoint with {what} in {victim} loaded"),
            Err(e) => format!("{e:#}"),
        };
        assert!(
            e.contains(victim) && e.contains(what) && e.contains("element 7"),
            "{e}"
        );
    }
    // The untouched checkpoint loads: the check rejects the poisoned tensor, not the file.
    Dept3r::load(&bundled(), None, &LoadOptions::default(), &Device::Cpu).unwrap();
}

#[test]
fn the_scan_is_cheap_on_the_bundled_model() {
    let ckpt = Checkpoint::open(&bundled()).unwrap();
    let bytes = std::fs::read(bundled()).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let t0 = std::time::Instant::now();
    let mut scanned = 0usize;
    for (name, view) in st.tensors() {
        let dtype = match view.dtype() {
            Dtype::F32 => candle_core::DType::F32,
            Dtype::F16 => candle_core::DType::F16,
            Dtype::BF16 => candle_core::DType::BF16,
            _ => continue,
        };
        assert_eq!(first_non_finite(view.data(), dtype), None, "{name}");
        scanned += view.data().len();
    }
    let dt = t0.elapsed();
    eprintln!(
        "non-finite scan: {} tensors, {:.1} MB in {:.2?} ({:.2} GB/s)",
        ckpt.shapes().len(),
        scanned as f64 / 1e6,
        dt,
        scanned as f64 / dt.as_secs_f64().max(1e-9) / 1e9
    );
    assert!(scanned > 1_000_000);
}
