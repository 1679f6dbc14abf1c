//! The forecast `report.html` charts: error against horizon per model, sample forecasts
//! against the truth on a lon/lat map, and accuracy and time against sampling steps.

use std::path::Path;

use anyhow::Result;
use plotters::prelude::*;

use super::evaluate::{ErrorCurve, Example, StepTiming};
use crate::engine::html::{bounds, err, side_legend, Mark, Palette, LEGEND_W};
use crate::engine::metrics::MetricRow;

/// The forecast domain's models in their report order.
const FORECAST_MODELS: [&str; 5] = ["constant_velocity", "kalman_cv", "flightbert", "tcfm", "ddpm"];

/// A model's name for a reader (legends), from its id in the metric rows.
pub fn label(model: &str) -> String {
    let (base, rest) = FORECAST_MODELS
        .iter()
        .filter(|m| model == **m || model.starts_with(&format!("{m}_")))
        .max_by_key(|m| m.len())
        .map_or((model, ""), |m| (*m, &model[m.len()..]));
    let name = match base {
        "constant_velocity" => "constant velocity",
        "kalman_cv" => "CV Kalman",
        "flightbert" => "FlightBERT-style",
        "tcfm" => "T-CFM",
        "ddpm" => "DDPM",
        other => other,
    };
    format!("{name}{}", rest.replace('_', " "))
}

fn error_vs_horizon(curves: &[ErrorCurve], step_s: i64) -> Result<String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (720 + LEGEND_W, 420)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (plot, side) = root.split_horizontally(720);
        let h = curves.iter().map(|c| c.km.len()).max().unwrap_or(1);
        let ymax = curves.iter().flat_map(|c| c.km.iter().copied()).fold(1e-9, f64::max) * 1.05;
        let xmax = h as f64 * step_s as f64 / 60.0;
        let mut chart = ChartBuilder::on(&plot)
            .caption("Geodesic error of the mean forecast vs horizon", ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..xmax, 0.0..ymax)
            .map_err(err)?;
        chart.configure_mesh().x_desc("minutes ahead").y_desc("km").draw().map_err(err)?;
        let palette = Palette::new(&FORECAST_MODELS);
        for c in curves {
            let col = palette.of(&c.model);
            let pts: Vec<(f64, f64)> = c.km.iter().enumerate().map(|(j, v)| ((j + 1) as f64 * step_s as f64 / 60.0, *v)).collect();
            chart.draw_series(LineSeries::new(pts, col.stroke_width(2))).map_err(err)?;
        }
        side_legend(&side, &curves.iter().map(|c| (label(&c.model), Mark::Line(palette.of(&c.model)))).collect::<Vec<_>>(), 12)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

fn example_map(ex: &Example) -> Result<String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (520 + LEGEND_W, 460)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (plot, side) = root.split_horizontally(520);
        let (x0, x1, y0, y1) = bounds(ex.history.iter().chain(&ex.truth).chain(ex.forecasts.values().flatten().flatten()));
        // Equal distances east and north: a degree of longitude is cos(lat) of one of latitude,
        // and the plotting area (about 432 × 388 px) keeps that ratio.
        let k = ((y0 + y1) / 2.0).to_radians().cos().max(0.05);
        let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        let (mut dx, mut dy) = (((x1 - x0) * k).max(1e-3), (y1 - y0).max(1e-3));
        let ratio = 432.0 / 388.0;
        if dx / dy > ratio {
            dy = dx / ratio
        } else {
            dx = dy * ratio
        }
        let (dx, dy) = (dx * 1.1 / k, dy * 1.1);
        let (x0, x1, y0, y1) = (cx - dx / 2.0, cx + dx / 2.0, cy - dy / 2.0, cy + dy / 2.0);
        let mut chart = ChartBuilder::on(&plot)
            .caption(format!("{}: history, truth and forecasts", ex.flight_id), ("sans-serif", 14))
            .margin(10)
            .x_label_area_size(32)
            .y_label_area_size(68)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(err)?;
        chart.configure_mesh().x_desc("lon (deg)").y_desc("lat (deg)").draw().map_err(err)?;
        let palette = Palette::new(&FORECAST_MODELS);
        for (name, samples) in &ex.forecasts {
            let col = palette.of(name);
            for sample in samples {
                chart.draw_series(LineSeries::new(sample.iter().map(|p| (p[0], p[1])), col.mix(0.5).stroke_width(1))).map_err(err)?;
            }
        }
        chart.draw_series(LineSeries::new(ex.truth.iter().map(|p| (p[0], p[1])), BLACK.stroke_width(2))).map_err(err)?;
        chart.draw_series(ex.history.iter().map(|p| Circle::new((p[0], p[1]), 3, BLACK.filled()))).map_err(err)?;
        let mut entries: Vec<(String, Mark)> = ex.forecasts.keys().map(|m| (label(m), Mark::Line(palette.of(m)))).collect();
        entries.push(("truth".into(), Mark::Line(BLACK)));
        entries.push(("history".into(), Mark::Dot(BLACK)));
        side_legend(&side, &entries, 12)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

fn steps_charts(timings: &[StepTiming], rows: &[MetricRow]) -> Result<String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (900 + LEGEND_W, 380)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (charts, side) = root.split_horizontally(900);
        let (left, right) = charts.split_horizontally(450);
        let mut models: Vec<String> = timings.iter().map(|t| t.model.clone()).collect();
        models.dedup();
        let nmax = timings.iter().map(|t| t.sampling_steps).max().unwrap_or(1) as f64;
        let ade = |m: &str, n: usize| -> f64 {
            let v: Vec<f64> = rows
                .iter()
                .filter(|r| {
                    r.model == format!("{m}_steps_study")
                        && r.sampling_steps == n as i64
                        && r.metric == "ade_km"
                        && r.aggregate == "mean_of_k"
                })
                .map(|r| r.value)
                .collect();
            v.iter().sum::<f64>() / v.len().max(1) as f64
        };
        let amax = timings.iter().map(|t| ade(&t.model, t.sampling_steps)).fold(1e-9, f64::max) * 1.1;
        let tmax = timings.iter().map(|t| t.seconds_per_window * 1e3).fold(1e-9, f64::max) * 1.1;
        let mut a = ChartBuilder::on(&left)
            .caption("ADE (mean of K) vs sampling steps", ("sans-serif", 15))
            .margin(10)
            .x_label_area_size(32)
            .y_label_area_size(50)
            .build_cartesian_2d((1.0..nmax.max(2.0)).log_scale(), 0.0..amax)
            .map_err(err)?;
        a.configure_mesh().x_desc("steps").y_desc("km").draw().map_err(err)?;
        let mut t = ChartBuilder::on(&right)
            .caption("time per window (K samples) vs steps", ("sans-serif", 15))
            .margin(10)
            .x_label_area_size(32)
            .y_label_area_size(60)
            .build_cartesian_2d((1.0..nmax.max(2.0)).log_scale(), 0.0..tmax)
            .map_err(err)?;
        t.configure_mesh().x_desc("steps").y_desc("ms").draw().map_err(err)?;
        let palette = Palette::new(&FORECAST_MODELS);
        for m in &models {
            let col = palette.of(m);
            let ts: Vec<&StepTiming> = timings.iter().filter(|x| &x.model == m).collect();
            a.draw_series(LineSeries::new(ts.iter().map(|x| (x.sampling_steps as f64, ade(m, x.sampling_steps))), col.stroke_width(2)))
                .map_err(err)?;
            t.draw_series(LineSeries::new(ts.iter().map(|x| (x.sampling_steps as f64, x.seconds_per_window * 1e3)), col.stroke_width(2)))
                .map_err(err)?;
        }
        side_legend(&side, &models.iter().map(|m| (label(m), Mark::Line(palette.of(m)))).collect::<Vec<_>>(), 12)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// The report's charts, from the evaluation's curves, examples and steps study.
/// The reliability diagram at 15 and 30 min: for each sampling model and feature, the share of
/// the truth inside the samples' central p % band (mean over seeds) against p, beside the
/// diagonal a calibrated sampler lies on. Empty when no model samples.
fn reliability_charts(rows: &[MetricRow]) -> Result<String> {
    use crate::domains::forecast::metrics::COVERAGE_LEVELS;
    let main: Vec<&MetricRow> = rows.iter().filter(|r| r.metric.starts_with("coverage_") && !r.model.ends_with("_steps_study")).collect();
    let mut models: Vec<&str> = main.iter().map(|r| r.model.as_str()).collect();
    models.sort();
    models.dedup();
    if models.is_empty() {
        return Ok(String::new());
    }
    let mut names = vec!["nominal".to_string()];
    for m in &models {
        names.extend(["lon", "lat", "alt"].map(|f| format!("{} {f}", label(m))));
    }
    let palette = crate::engine::html::Palette::new(&names.iter().map(String::as_str).collect::<Vec<_>>());
    let mut out = String::from("<div class=\"maps\">");
    for h in [15.0, 30.0] {
        let mut series = vec![("nominal".to_string(), COVERAGE_LEVELS.iter().map(|&p| (p as f64, p as f64)).collect::<Vec<_>>())];
        for m in &models {
            for (f, short) in [("lon", "lon"), ("lat", "lat"), ("alt_ft", "alt")] {
                let pts: Vec<(f64, f64)> = COVERAGE_LEVELS
                    .iter()
                    .filter_map(|&p| {
                        let v: Vec<f64> = main
                            .iter()
                            .filter(|r| r.model == *m && r.feature == f && r.horizon_min == h && r.metric == format!("coverage_{p}"))
                            .map(|r| r.value)
                            .collect();
                        (!v.is_empty()).then(|| (p as f64, 100.0 * v.iter().sum::<f64>() / v.len() as f64))
                    })
                    .collect();
                if !pts.is_empty() {
                    series.push((format!("{} {short}", label(m)), pts));
                }
            }
        }
        out.push_str(&crate::engine::html::line_chart(
            &format!("{h:.0} min ahead"),
            "nominal central band (%)",
            "truth inside the band (%)",
            &series,
            false,
            &palette,
        )?);
    }
    out.push_str("</div>\n");
    Ok(out)
}

pub fn charts(metrics_dir: &Path, rows: &[MetricRow], step_s: i64) -> Result<String> {
    let read = |name: &str| std::fs::read_to_string(metrics_dir.join(name)).unwrap_or_else(|_| "[]".into());
    let curves: Vec<ErrorCurve> = serde_json::from_str(&read("curves.json"))?;
    let examples: Vec<Example> = serde_json::from_str(&read("examples.json"))?;
    let timings: Vec<StepTiming> = serde_json::from_str(&read("steps_study.json"))?;
    let mut body = String::new();
    if !curves.is_empty() {
        body.push_str("<h2>Error vs horizon</h2>\n");
        body.push_str(&error_vs_horizon(&curves, step_s)?);
    }
    if !examples.is_empty() {
        body.push_str("<h2>Sample forecasts against the truth</h2>\n<div class=\"maps\">");
        for ex in &examples {
            body.push_str(&example_map(ex)?);
        }
        body.push_str("</div>\n");
    }
    let reliability = reliability_charts(rows)?;
    if !reliability.is_empty() {
        body.push_str("<h2>Reliability: central-band coverage against its nominal level</h2>\n");
        body.push_str(&reliability);
    }
    if !timings.is_empty() {
        body.push_str("<h2>Accuracy and time vs sampling steps</h2>\n");
        body.push_str(&steps_charts(&timings, rows)?);
    }
    Ok(body)
}

#[cfg(test)]
mod tests {
    #[test]
    fn legends_name_models_as_readers_know_them() {
        assert_eq!(super::label("kalman_cv"), "CV Kalman");
        assert_eq!(super::label("tcfm_steps_study"), "T-CFM steps study");
        assert_eq!(super::label("constant_velocity"), "constant velocity");
        assert_eq!(super::label("other"), "other");
    }
}
