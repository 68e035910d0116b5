//! A PNG of the loss curves (plotters' bitmap backend, no text, so no fonts are needed).
//!
//! Log-scale losses against the step; one colour per curve: total black, camera red, depth
//! blue, point green, motion magenta. A grey vertical line marks the start of phase 2. Each
//! curve is a running mean over 1% of the steps (at least 1).

use std::path::Path;

use anyhow::Context;
use plotters::prelude::*;

use super::phase::Phase;
use super::trainer::LossRecord;

/// Colours of the curves, in the order total, camera, depth, point, motion.
pub const CURVE_COLOURS: [RGBColor; 5] = [BLACK, RED, BLUE, GREEN, MAGENTA];

fn smooth(v: &[f64], win: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(v.len());
    let mut sum = 0.0;
    for i in 0..v.len() {
        sum += v[i];
        if i >= win {
            sum -= v[i - win];
        }
        out.push(sum / (i + 1).min(win) as f64);
    }
    out
}

/// Draws the curves of `losses` into `path` (`width` x `height` pixels).
pub fn plot_losses(
    losses: &[LossRecord],
    path: &Path,
    width: u32,
    height: u32,
) -> anyhow::Result<()> {
    let mut buf = vec![255u8; (width * height * 3) as usize];
    draw(losses, &mut buf, width, height)?;
    let img = image::RgbImage::from_raw(width, height, buf).context("plot buffer size")?;
    crate::output_file::write_atomically(path, |tmp| {
        img.save_with_format(tmp, image::ImageFormat::Png)
            .with_context(|| format!("cannot write {}", path.display()))
    })
}

fn draw(losses: &[LossRecord], buf: &mut [u8], width: u32, height: u32) -> anyhow::Result<()> {
    let root = BitMapBackend::with_buffer(buf, (width, height)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
    if losses.is_empty() {
        return Ok(());
    }
    let win = (losses.len() / 100).max(1);
    let series: Vec<Vec<f64>> = [
        losses.iter().map(|r| r.total).collect::<Vec<_>>(),
        losses.iter().map(|r| r.camera).collect(),
        losses.iter().map(|r| r.depth).collect(),
        losses.iter().map(|r| r.point).collect(),
        losses.iter().map(|r| r.motion).collect(),
    ]
    .iter()
    .map(|s| smooth(s, win))
    .collect();
    let positive = series
        .iter()
        .flatten()
        .copied()
        .filter(|v| *v > 0.0 && v.is_finite());
    let (lo, hi) = positive.fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v), b.max(v)));
    let (lo, hi) = if lo <= hi {
        (lo * 0.9, hi * 1.1)
    } else {
        (1e-3, 1.0)
    };
    let x0 = losses[0].step as f64;
    let x1 = (losses[losses.len() - 1].step as f64).max(x0 + 1.0);
    let mut chart = ChartBuilder::on(&root)
        .margin(10)
        .build_cartesian_2d(x0..x1, (lo..hi).log_scale())
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    if let Some(p2) = losses.iter().find(|r| r.phase == Phase::Motion) {
        let x = p2.step as f64;
        chart
            .draw_series(LineSeries::new(
                vec![(x, lo), (x, hi)],
                RGBColor(160, 160, 160),
            ))
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    for (s, colour) in series.iter().zip(CURVE_COLOURS) {
        let pts: Vec<(f64, f64)> = losses
            .iter()
            .zip(s)
            .filter(|(_, v)| **v > 0.0 && v.is_finite())
            .map(|(r, v)| (r.step as f64, *v))
            .collect();
        chart
            .draw_series(LineSeries::new(pts, colour.stroke_width(2)))
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_a_png() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("loss.png");
        let losses: Vec<LossRecord> = (0..50)
            .map(|i| LossRecord {
                step: i,
                phase: if i < 25 {
                    Phase::Reconstruction
                } else {
                    Phase::Motion
                },
                total: 10.0 / (i + 1) as f64,
                camera: 1.0 / (i + 1) as f64,
                depth: 0.5,
                point: 0.4,
                motion: if i < 25 { 0.0 } else { 0.2 },
                ..Default::default()
            })
            .collect();
        plot_losses(&losses, &p, 320, 200).unwrap();
        let img = image::open(&p).unwrap();
        assert_eq!(img.width(), 320);
    }
}
