//! Error CDFs as PNG (plotters, bitmap backend, DejaVu Sans bundled — no
//! system fonts needed).

use std::path::Path;
use std::sync::Once;

use anyhow::{anyhow, Result};
use objloc_core::metrics::PoseError;
use plotters::prelude::*;
use plotters::style::FontStyle;

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular());
    });
}

fn cdf(values: &mut [f64], total: usize) -> Vec<(f64, f64)> {
    values.sort_by(f64::total_cmp);
    values.iter().enumerate().map(|(i, v)| (*v, 100.0 * (i + 1) as f64 / total.max(1) as f64)).collect()
}

/// Two panels — translation and rotation error CDFs, 3-D and planar — with
/// the paper's thresholds marked. Curves reach the localised share of `total`.
///
/// # Errors
/// When the PNG cannot be drawn or written.
pub fn error_cdfs(path: &Path, errors: &[PoseError], total: usize, title: &str) -> Result<()> {
    register_font();
    let root = BitMapBackend::new(path, (1200, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(|e| anyhow!("{e}"))?;
    let panels = root.split_evenly((1, 2));
    let series = [
        (
            "translation error (m)",
            2.5,
            [0.3, 0.5, 2.0],
            errors.iter().map(|e| e.rte_3d_m).collect::<Vec<_>>(),
            errors.iter().map(|e| e.rte_planar_m).collect::<Vec<_>>(),
        ),
        (
            "rotation error (°)",
            6.0,
            [1.0, 5.0, 5.0],
            errors.iter().map(|e| e.rre_3d_deg).collect(),
            errors.iter().map(|e| e.rre_yaw_deg).collect(),
        ),
    ];
    for (panel, (label, xmax, marks, mut full, mut planar)) in panels.iter().zip(series) {
        let mut chart = ChartBuilder::on(panel)
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..xmax, 0.0..100.0)
            .map_err(|e| anyhow!("{e}"))?;
        chart.configure_mesh().x_desc(label).y_desc("pairs (%)").draw().map_err(|e| anyhow!("{e}"))?;
        for m in marks {
            chart.draw_series(LineSeries::new([(m, 0.0), (m, 100.0)], BLACK.mix(0.3))).map_err(|e| anyhow!("{e}"))?;
        }
        chart
            .draw_series(LineSeries::new(cdf(&mut full, total), BLUE.stroke_width(2)))
            .map_err(|e| anyhow!("{e}"))?
            .label("3-D")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLUE.stroke_width(2)));
        chart
            .draw_series(LineSeries::new(cdf(&mut planar, total), RED.stroke_width(2)))
            .map_err(|e| anyhow!("{e}"))?
            .label(if label.starts_with("translation") { "planar (x, y)" } else { "yaw" })
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], RED.stroke_width(2)));
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .border_style(BLACK)
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
    }
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

/// The demo map (object centroids), the queries' true positions and the
/// server's estimates, in the demo's ENU frame.
///
/// # Errors
/// When the PNG cannot be drawn or written.
pub fn demo_map(
    path: &Path,
    caption: &str,
    map_label: &str,
    map: &[(f64, f64)],
    truth: &[(f64, f64)],
    estimates: &[(f64, f64)],
) -> Result<()> {
    register_font();
    let all: Vec<&(f64, f64)> = map.iter().chain(truth).collect();
    let (x0, x1) = all.iter().fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let (y0, y1) = all.iter().fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
    let root = BitMapBackend::new(path, (1000, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(caption, ("sans-serif", 20))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(x0 - 10.0..x1 + 10.0, y0 - 10.0..y1 + 10.0)
        .map_err(|e| anyhow!("{e}"))?;
    chart.configure_mesh().x_desc("east (m)").y_desc("north (m)").draw().map_err(|e| anyhow!("{e}"))?;
    chart
        .draw_series(map.iter().map(|p| Circle::new(*p, 1, BLACK.mix(0.25).filled())))
        .map_err(|e| anyhow!("{e}"))?
        .label(map_label)
        .legend(|(x, y)| Circle::new((x, y), 3, BLACK.mix(0.4).filled()));
    chart
        .draw_series(truth.iter().map(|p| Circle::new(*p, 5, GREEN.stroke_width(2))))
        .map_err(|e| anyhow!("{e}"))?
        .label("query, true (KITTI poses)")
        .legend(|(x, y)| Circle::new((x, y), 5, GREEN.stroke_width(2)));
    chart
        .draw_series(estimates.iter().map(|p| Cross::new(*p, 4, RED.stroke_width(2))))
        .map_err(|e| anyhow!("{e}"))?
        .label("query, estimated by the server")
        .legend(|(x, y)| Cross::new((x, y), 4, RED.stroke_width(2)));
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .border_style(BLACK)
        .background_style(WHITE)
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

/// Small multiples: each `(label, points)` a panel of that figure against
/// map size (km, log scale), points marked and joined.
///
/// # Errors
/// When the PNG cannot be drawn or written.
pub fn against_map_size(path: &Path, title: &str, panels: &[(&str, Vec<(f64, f64)>)]) -> Result<()> {
    register_font();
    let root = BitMapBackend::new(path, (1500, 800)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(|e| anyhow!("{e}"))?;
    let cells = root.split_evenly((2, panels.len().div_ceil(2)));
    for (cell, (label, points)) in cells.iter().zip(panels) {
        let xmax = points.iter().map(|p| p.0).fold(1.0, f64::max) * 1.3;
        let xmin = points.iter().map(|p| p.0).fold(xmax, f64::min).max(1e-3) / 1.3;
        let top = points.iter().map(|p| p.1).fold(0.0, f64::max);
        // An all-zero figure (wrong answers) gets a 0–1 axis.
        let ymax = if top > 0.0 { top * 1.2 } else { 1.0 };
        let mut chart = ChartBuilder::on(cell)
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d((xmin..xmax).log_scale(), 0.0..ymax)
            .map_err(|e| anyhow!("{e}"))?;
        chart.configure_mesh().x_desc("map (km)").y_desc(*label).draw().map_err(|e| anyhow!("{e}"))?;
        chart.draw_series(LineSeries::new(points.iter().copied(), BLUE.stroke_width(2))).map_err(|e| anyhow!("{e}"))?;
        chart.draw_series(points.iter().map(|&p| Circle::new(p, 4, BLUE.filled()))).map_err(|e| anyhow!("{e}"))?;
    }
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}
