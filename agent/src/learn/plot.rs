//! The loss curve of a run (`loss.png`): training L1 and KL, validation L1, and (right axis)
//! the validation rollout score, over optimizer steps.

use crate::run::metrics::MetricsRow;
use plotters::prelude::*;
use std::path::Path;

/// Fonts tried for labels (Debian's fonts-dejavu-core); without one the curve has no text.
const FONTS: &[&str] = &["/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf", "/usr/share/fonts/TTF/DejaVuSans.ttf"];

fn register_font() -> bool {
    static ONCE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ONCE.get_or_init(|| {
        FONTS.iter().filter_map(|p| std::fs::read(p).ok()).any(|bytes| {
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok()
        })
    })
}

/// Draws a run's `metrics.csv` (train L1 and KL, validation L1) over optimizer steps to `out`.
pub fn loss_curve(metrics: &Path, out: &Path) -> Result<(), String> {
    let rows = crate::run::metrics::read(metrics).map_err(|e| e.to_string())?;
    let (w, h) = (720u32, 420u32);
    let mut buffer = vec![255u8; (w * h * 3) as usize];
    let labels = register_font();
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        type Value = fn(&MetricsRow) -> f64;
        let series: [(Value, &str, RGBColor); 3] = [
            (|r| r.train_l1, "train L1", BLUE),
            (|r| r.val_l1.unwrap_or(f64::NAN), "validation L1 (z = 0)", RED),
            (|r| r.train_kl, "train KL", GREEN),
        ];
        let x_max = rows.iter().map(|r| r.step as f64).fold(1.0, f64::max);
        let positive =
            rows.iter().flat_map(|r| series.map(|(value, _, _)| value(r))).filter(|v| v.is_finite() && *v > 0.0);
        let (lo, hi) = positive.fold((f64::INFINITY, 0.0f64), |(lo, hi), v| (lo.min(v), hi.max(v)));
        let (lo, hi) = if hi > 0.0 { (lo * 0.8, hi * 1.25) } else { (1e-3, 1.0) };
        let mut builder = ChartBuilder::on(&root);
        builder.margin(12).x_label_area_size(if labels { 36 } else { 4 }).y_label_area_size(if labels {
            60
        } else {
            4
        });
        if labels {
            builder.caption("MACT training loss", ("sans-serif", 20));
        }
        let scores: Vec<(f64, f64)> =
            rows.iter().filter_map(|r| Some((r.step as f64, r.rollout_score.filter(|v| v.is_finite())?))).collect();
        // Scores are -100..100 at most; the axis spans what was seen, and at least 0..100.
        let s_lo = scores.iter().map(|p| p.1).fold(0.0f64, f64::min).floor();
        let s_hi = scores.iter().map(|p| p.1).fold(100.0f64, f64::max).ceil();
        if labels && !scores.is_empty() {
            builder.right_y_label_area_size(50);
        }
        let mut chart = builder
            .build_cartesian_2d(0f64..x_max, (lo..hi).log_scale())
            .map_err(|e| e.to_string())?
            .set_secondary_coord(0f64..x_max, s_lo..s_hi);
        if labels {
            chart
                .configure_mesh()
                .x_desc("optimizer step")
                .y_desc("loss (log)")
                .y_label_formatter(&|v| format!("{v:.3}"))
                .draw()
                .map_err(|e| e.to_string())?;
        }
        if !scores.is_empty() {
            if labels {
                chart
                    .configure_secondary_axes()
                    .y_desc("validation rollout score")
                    .draw()
                    .map_err(|e| e.to_string())?;
            }
            let color = RGBColor(160, 80, 0);
            let line = LineSeries::new(scores.clone(), color.stroke_width(2));
            let drawn = chart.draw_secondary_series(line).map_err(|e| e.to_string())?;
            if labels {
                drawn
                    .label("validation rollout score (right)")
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], color));
            }
            let dots = scores.iter().map(|&p| Circle::new(p, 3, color.filled()));
            chart.draw_secondary_series(dots).map_err(|e| e.to_string())?;
        }
        for (value, name, color) in series {
            let points: Vec<(f64, f64)> =
                rows.iter().map(|r| (r.step as f64, value(r))).filter(|p| p.1.is_finite() && p.1 > 0.0).collect();
            let drawn = chart.draw_series(LineSeries::new(points, color.stroke_width(2))).map_err(|e| e.to_string())?;
            if labels {
                drawn.label(name).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], color));
            }
        }
        if labels {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(|e| e.to_string())?;
        }
        root.present().map_err(|e| e.to_string())?;
    }
    let png = tissue_scan_core::image_io::encode_rgb_png(w, h, &buffer);
    crate::files::atomic_write(out, &png).map_err(|e| e.to_string())
}

/// A score curve (`points` as (x, score), each dot labelled) to `out`, e.g. DAgger's validation
/// score over labelled frames, one dot per round.
pub fn score_curve(points: &[(f64, f64, String)], caption: &str, x_desc: &str, out: &Path) -> Result<(), String> {
    let (w, h) = (720u32, 420u32);
    let mut buffer = vec![255u8; (w * h * 3) as usize];
    let labels = register_font();
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let x_max = points.iter().map(|p| p.0).fold(1.0, f64::max) * 1.05;
        let y_lo = points.iter().map(|p| p.1).fold(0.0f64, f64::min).floor();
        let mut builder = ChartBuilder::on(&root);
        builder.margin(12).x_label_area_size(if labels { 36 } else { 4 }).y_label_area_size(if labels {
            50
        } else {
            4
        });
        if labels {
            builder.caption(caption, ("sans-serif", 20));
        }
        let mut chart = builder.build_cartesian_2d(0f64..x_max, y_lo..100f64).map_err(|e| e.to_string())?;
        if labels {
            chart.configure_mesh().x_desc(x_desc).y_desc("validation score").draw().map_err(|e| e.to_string())?;
        }
        let color = RGBColor(160, 80, 0);
        let line = points.iter().map(|p| (p.0, p.1));
        chart.draw_series(LineSeries::new(line, color.stroke_width(2))).map_err(|e| e.to_string())?;
        chart
            .draw_series(points.iter().map(|p| Circle::new((p.0, p.1), 4, color.filled())))
            .map_err(|e| e.to_string())?;
        if labels {
            let text = points.iter().map(|p| Text::new(p.2.clone(), (p.0, p.1), ("sans-serif", 14)));
            chart.draw_series(text).map_err(|e| e.to_string())?;
        }
        root.present().map_err(|e| e.to_string())?;
    }
    let png = tissue_scan_core::image_io::encode_rgb_png(w, h, &buffer);
    crate::files::atomic_write(out, &png).map_err(|e| e.to_string())
}
