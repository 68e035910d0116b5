//! `dept3r listen`: subscribe to one zero-copy output (iceoryx2) and print one line per sample.
//! Argument parsing and printing only; the work is `dept3r::ipc::OutputSubscriber`.

use dept3r::ipc::{
    self, DepthHeader, Event, MotionHeader, OutputHeader, OutputSubscriber, PointsHeader,
    TracksHeader,
};
use std::ops::ControlFlow;
use std::time::{Duration, Instant};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Service: a full name (`dept3r/<node>/points`) or one of points, motion, depth, tracks
    /// (then under --prefix/--node).
    #[arg(long, default_value = "points")]
    pub service: String,
    /// Service-name prefix (with a short --service).
    #[arg(long, default_value = ipc::DEFAULT_PREFIX)]
    pub prefix: String,
    /// Publishing node's name (with a short --service).
    #[arg(long, default_value = "dept3r")]
    pub node: String,
    /// Exit after this many samples (at least 1).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub count: Option<u64>,
    /// Report a silent publisher after this many milliseconds without a sample, 1..=3600000.
    #[arg(long, default_value_t = 2000, value_parser = |s: &str| dept3r::ranges::DEADLINE_MS.parse(s))]
    pub deadline_ms: u64,
    /// Give up (exit status 2) after this many seconds without any sample (finite, 0..=86400).
    #[arg(long, value_parser = |s: &str| dept3r::ranges::LISTEN_TIMEOUT_S.parse(s))]
    pub timeout_s: Option<f64>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let full = if ipc::OUTPUTS.contains(&args.service.as_str()) {
        ipc::service_name(&args.prefix, &args.node, &args.service)
    } else {
        args.service.clone()
    };
    let output = full.rsplit('/').next().unwrap_or("");
    match output {
        "points" => listen::<PointsHeader>(&full, &args),
        "motion" => listen::<MotionHeader>(&full, &args),
        "depth" => listen::<DepthHeader>(&full, &args),
        "tracks" => listen::<TracksHeader>(&full, &args),
        _ => anyhow::bail!(
            "service {full:?} does not end in one of {}: cannot tell its header type",
            ipc::OUTPUTS.join(", ")
        ),
    }
}

fn listen<H: OutputHeader>(service: &str, args: &Args) -> anyhow::Result<()> {
    let deadline = Duration::from_millis(args.deadline_ms.max(1));
    let mut sub = OutputSubscriber::<H>::open(service, deadline)?.handle_termination(true);
    eprintln!("listening on {service} ({})", H::header_type_name());
    let started = Instant::now();
    let mut last_sample = Instant::now();
    let mut first: Option<Instant> = None;
    let mut received = 0u64;
    let mut timed_out = false;
    sub.run(|e| {
        match e {
            Event::Sample(s) => {
                let now = Instant::now();
                let m = *s.meta();
                let now_ns = ipc::now_ns();
                let stamp_ns = m.stamp_sec as i128 * 1_000_000_000 + m.stamp_nanosec as i128;
                let age_ms = (now_ns as i128 - stamp_ns) as f64 / 1e6;
                let transport_us = now_ns.saturating_sub(m.publish_time_ns) as f64 / 1e3;
                let t0 = *first.get_or_insert(now);
                let rate = if received > 0 {
                    received as f64 / now.duration_since(t0).as_secs_f64().max(1e-9)
                } else {
                    0.0
                };
                let p = s.payload();
                let nan = p.iter().filter(|v| v.is_nan()).count();
                println!(
                    "seq={} window={} size={}x{}x{} floats={} bytes={} frame_id={} age_ms={age_ms:.3} \
                     transport_us={transport_us:.1} rate_hz={rate:.2} nan={nan} digest={:016x}",
                    m.sequence,
                    m.window_index,
                    m.width,
                    m.height,
                    m.floats_per_point,
                    p.len(),
                    4 * p.len(),
                    m.frame_id_text(),
                    ipc::payload_digest(p)
                );
                received += 1;
                last_sample = now;
                if args.count.is_some_and(|c| received >= c) {
                    return ControlFlow::Break(());
                }
            }
            Event::Silent(d) => {
                eprintln!("no sample for {} ms", d.as_millis());
                let idle = if received == 0 { started } else { last_sample };
                if args
                    .timeout_s
                    .is_some_and(|t| idle.elapsed().as_secs_f64() >= t)
                {
                    timed_out = true;
                    return ControlFlow::Break(());
                }
            }
            Event::PublisherCreated => eprintln!("publisher appeared"),
            Event::PublisherLeft => eprintln!("publisher left"),
            Event::PublisherDead => eprintln!("publisher died"),
            Event::Invalid(why) => eprintln!("invalid sample: {why}"),
            Event::Terminated => return ControlFlow::Break(()),
        }
        ControlFlow::Continue(())
    })?;
    if timed_out {
        eprintln!("timed out after {received} samples");
        std::process::exit(2);
    }
    Ok(())
}
