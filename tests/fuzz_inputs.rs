//! A stable-Rust fuzzer over the targets of tests/support/fuzz_targets.rs: each test starts
//! from seed inputs (fuzz/corpus/<target>/ plus a few built here), mutates them at random
//! (bit flips, interesting bytes and integers, inserts, deletes, splices, truncation) and runs
//! the target on each result. A panic or a slow input fails the test and leaves the input in
//! target/fuzz-failures/ to become a regression test.
//!
//! `DEPT3R_FUZZ_SECS` sets the time per target (default 1 s, so `cargo test` stays quick; CI
//! runs 40 s each), `DEPT3R_FUZZ_SEED` the random seed (default: from the clock, printed).
//! Coverage-guided runs: `cargo fuzz` on the same targets, see docs/fuzzing.md.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[path = "support/fuzz_targets.rs"]
mod targets;

/// Longest any one input may take: every target handles small inputs in milliseconds, so
/// more is a hang (unbounded loop or allocation) in the making.
const SLOW: Duration = Duration::from_secs(5);
/// Inputs grow by mutation up to this size.
const MAX_LEN: usize = 64 << 10;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The committed seeds of `target`, plus ones built here.
fn seeds(target: &str) -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    if let Ok(dir) = std::fs::read_dir(root().join("fuzz/corpus").join(target)) {
        let mut paths: Vec<PathBuf> = dir.flatten().map(|e| e.path()).collect();
        paths.sort();
        for p in paths {
            if let Ok(b) = std::fs::read(&p) {
                out.push(b);
            }
        }
    }
    out.extend(built_seeds(target));
    if out.is_empty() {
        out.push(Vec::new());
    }
    out
}

fn built_seeds(target: &str) -> Vec<Vec<u8>> {
    use dept3r::msgs::sensor::{CameraInfo, CompressedImage, Image};
    use dept3r::msgs::to_cdr;
    let png = small_png();
    match target {
        "cdr" => {
            let img = Image {
                width: 2,
                height: 2,
                encoding: "rgb8".into(),
                step: 6,
                data: vec![7; 12],
                ..Image::default()
            };
            let comp = CompressedImage {
                format: "png".into(),
                data: png,
                ..CompressedImage::default()
            };
            let info = CameraInfo {
                width: 2,
                height: 2,
                distortion_model: "plumb_bob".into(),
                d: vec![0.0; 5],
                k: [1.0, 0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0],
                ..CameraInfo::default()
            };
            vec![
                to_cdr(&img).unwrap(),
                to_cdr(&comp).unwrap(),
                to_cdr(&info).unwrap(),
            ]
        }
        "image" => {
            let mut v = Vec::new();
            for (w, h, step, enc) in [(2u32, 2u32, 6u32, 0u8), (3, 1, 3, 4), (2, 2, 4, 5)] {
                let mut b = Vec::new();
                b.extend_from_slice(&w.to_le_bytes());
                b.extend_from_slice(&h.to_le_bytes());
                b.extend_from_slice(&step.to_le_bytes());
                b.push(enc);
                b.push(0);
                b.extend(std::iter::repeat_n(9u8, (step * h) as usize));
                v.push(b);
            }
            v
        }
        "compressed" => {
            let mut p = vec![0u8];
            p.extend_from_slice(&png);
            let mut j = vec![1u8];
            j.extend_from_slice(&small_jpeg());
            vec![p, j]
        }
        "preprocess" => {
            let mut b = Vec::new();
            b.extend_from_slice(&20u32.to_le_bytes());
            b.extend_from_slice(&15u32.to_le_bytes());
            b.push(0);
            b.push(255);
            for x in [10.0f64, 0.0, 10.0, 0.0, 10.0, 7.0, 0.0, 0.0, 1.0] {
                b.extend_from_slice(&x.to_le_bytes());
            }
            b.extend(std::iter::repeat_n(100u8, 20 * 15 * 3));
            vec![b]
        }
        "config" => dept3r::model::config::PRESETS
            .iter()
            .filter_map(|p| dept3r::model::ModelConfig::preset(p))
            .map(|c| c.to_json().into_bytes())
            .collect(),
        _ => Vec::new(),
    }
}

fn small_png() -> Vec<u8> {
    let img = image::RgbImage::from_fn(5, 4, |x, y| image::Rgb([x as u8 * 40, y as u8 * 60, 9]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

fn small_jpeg() -> Vec<u8> {
    let img = image::RgbImage::from_fn(8, 8, |x, y| image::Rgb([x as u8 * 30, y as u8 * 30, 90]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
    out.into_inner()
}

const INTERESTING: &[u64] = &[
    0,
    1,
    0x7f,
    0x80,
    0xff,
    0x7fff,
    0xffff,
    0x7fff_ffff,
    0xffff_ffff,
    0x1_0000_0000,
    u64::MAX,
    i64::MAX as u64,
];

/// One random mutation of `input`; `other` is a second corpus entry for splicing.
fn mutate(rng: &mut ChaCha8Rng, input: &mut Vec<u8>, other: &[u8]) {
    let len = input.len();
    match rng.gen_range(0..8) {
        0 if len > 0 => {
            let i = rng.gen_range(0..len);
            input[i] ^= 1 << rng.gen_range(0..8);
        }
        1 if len > 0 => {
            let i = rng.gen_range(0..len);
            input[i] = rng.gen();
        }
        2 if len > 0 => {
            // An interesting integer, little-endian, at a random place (lengths and sizes).
            let v = INTERESTING[rng.gen_range(0..INTERESTING.len())];
            let width = [1usize, 2, 4, 8][rng.gen_range(0..4)];
            let at = rng.gen_range(0..len);
            for (k, b) in v.to_le_bytes().iter().take(width).enumerate() {
                if let Some(x) = input.get_mut(at + k) {
                    *x = *b;
                }
            }
        }
        3 if len < MAX_LEN => {
            let at = rng.gen_range(0..=len);
            let n = rng.gen_range(1..=16.min(MAX_LEN - len));
            let fill: Vec<u8> = (0..n).map(|_| rng.gen()).collect();
            input.splice(at..at, fill);
        }
        4 if len > 0 => {
            let at = rng.gen_range(0..len);
            let n = rng.gen_range(1..=(len - at).min(64));
            input.drain(at..at + n);
        }
        5 if len > 0 => input.truncate(rng.gen_range(0..len)),
        6 if !other.is_empty() => {
            // Splice: our head, the other's tail.
            let a = rng.gen_range(0..=len);
            let b = rng.gen_range(0..other.len());
            input.truncate(a);
            input.extend_from_slice(&other[b..other.len().min(b + MAX_LEN - a)]);
        }
        _ if len > 1 => {
            // Copy a block within the input (repeated structures: records, fields).
            let from = rng.gen_range(0..len);
            let n = rng.gen_range(1..=(len - from).min(32));
            let to = rng.gen_range(0..len);
            let block = input[from..from + n].to_vec();
            for (k, b) in block.into_iter().enumerate() {
                if let Some(x) = input.get_mut(to + k) {
                    *x = b;
                }
            }
        }
        _ => input.push(rng.gen()),
    }
}

fn budget() -> Duration {
    let secs = std::env::var("DEPT3R_FUZZ_SECS")
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s >= 0.0)
        .unwrap_or(1.0);
    Duration::from_secs_f64(secs)
}

fn seed() -> u64 {
    std::env::var("DEPT3R_FUZZ_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_nanos() as u64)
                .unwrap_or(0)
        })
}

/// Saves a failing input and returns where.
fn keep(target: &str, input: &[u8]) -> PathBuf {
    let dir = root().join("target/fuzz-failures");
    let _ = std::fs::create_dir_all(&dir);
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in input {
        h = (h ^ *b as u64).wrapping_mul(0x100_0000_01b3);
    }
    let p = dir.join(format!("{target}-{h:016x}.bin"));
    let _ = std::fs::write(&p, input);
    p
}

fn run_one(target: &str, f: fn(&[u8]), input: &[u8]) {
    let t = Instant::now();
    if std::panic::catch_unwind(|| f(input)).is_err() {
        let p = keep(target, input);
        panic!("{target}: the input saved as {} panics", p.display());
    }
    if t.elapsed() > SLOW {
        let p = keep(target, input);
        panic!(
            "{target}: the input saved as {} took {:.1?}",
            p.display(),
            t.elapsed()
        );
    }
}

fn fuzz(target: &str) {
    let f = targets::TARGETS
        .iter()
        .find(|(n, _)| *n == target)
        .map(|(_, f)| *f)
        .unwrap();
    let corpus = seeds(target);
    for s in &corpus {
        run_one(target, f, s);
    }
    let seed = seed();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let budget = budget();
    let start = Instant::now();
    let mut runs = 0u64;
    // Quiet: the expected failures of mutated inputs are not news.
    while start.elapsed() < budget {
        let a = &corpus[rng.gen_range(0..corpus.len())];
        let b = &corpus[rng.gen_range(0..corpus.len())];
        let mut input = a.clone();
        for _ in 0..rng.gen_range(1..=8) {
            mutate(&mut rng, &mut input, b);
        }
        run_one(target, f, &input);
        runs += 1;
    }
    eprintln!(
        "fuzz {target}: {} seeds, {runs} mutated inputs in {:.1?} (DEPT3R_FUZZ_SEED={seed})",
        corpus.len(),
        start.elapsed()
    );
}

#[test]
fn fuzz_bag() {
    fuzz("bag");
}

#[test]
fn fuzz_cdr() {
    fuzz("cdr");
}

#[test]
fn fuzz_image() {
    fuzz("image");
}

#[test]
fn fuzz_compressed() {
    fuzz("compressed");
}

#[test]
fn fuzz_preprocess() {
    fuzz("preprocess");
}

#[test]
fn fuzz_config() {
    fuzz("config");
}

#[test]
fn fuzz_checkpoint() {
    fuzz("checkpoint");
}

#[test]
fn every_target_has_a_test() {
    let src = include_str!("fuzz_inputs.rs");
    for (name, _) in targets::TARGETS {
        assert!(src.contains(&format!("fn fuzz_{name}()")), "{name}");
    }
}
