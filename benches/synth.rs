//! Render-time benchmark of the synthetic renderer: 8 frames of 224x168 (the default), plus the
//! ground truth the eval needs (dense M_{0->q} and visibility for every q).
//! Run with `cargo bench --bench synth`; prints the median of several runs.

use dept3r::synth::{Sequence, SynthConfig};
use std::time::Instant;

fn median_ms(mut f: impl FnMut(), runs: usize) -> f64 {
    let mut t: Vec<f64> = (0..runs)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(|a, b| a.total_cmp(b));
    t[runs / 2]
}

fn main() {
    let cfg = SynthConfig::default();
    println!(
        "threads: {}, {} frames of {}x{}",
        rayon::current_num_threads(),
        cfg.frames,
        cfg.width,
        cfg.height
    );
    let mut seed = 0;
    let render = median_ms(
        || {
            seed += 1;
            let seq = Sequence::render(&SynthConfig {
                seed,
                ..cfg.clone()
            })
            .unwrap();
            std::hint::black_box(&seq);
        },
        11,
    );
    println!("render (rgb, depth, points, ids): {render:.1} ms median of 11");
    let seq = Sequence::render(&cfg).unwrap();
    let gt = median_ms(
        || {
            for q in 0..seq.len() {
                std::hint::black_box(seq.motion_map(0, q));
            }
        },
        5,
    );
    println!("motion maps + visibility M_0->q for all q: {gt:.1} ms median of 5");
}
