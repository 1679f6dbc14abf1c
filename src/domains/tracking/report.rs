//! The tracking report: the paper's Table I layout (ADE and best-of-K at 0–120 min per dataset
//! and model, mean ± std over seeds), the samples as a distribution (energy score, the 80 %
//! band's coverage), detection rates against GrAMMI's, the sampling-steps study,
//! findings computed from the numbers, maps, provenance.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use plotters::prelude::*;
use serde::Serialize;

use super::claims;
use super::dataset::Dataset;
use super::evaluate::{Curve, MapWindow, Timing, ENERGY_SCORE, HORIZONS, SAMPLE_MEAN};
use super::sim;
use super::{SimSummary, TrackingConfig};
use crate::engine::html::{bounds, err, line_chart, side_legend, Mark, Palette, LEGEND_W};
use crate::engine::metrics::{mean_std, MetricRow};
use crate::engine::report::{cell, git_commit};
use crate::engine::stage::StageSummary;

const MODELS: [&str; 4] = ["tcfm", "ddpm", "particle_filter", "constant_velocity"];

#[derive(Serialize)]
struct Provenance<'a> {
    run_id: String,
    created_at: String,
    commit: Option<String>,
    terrain_sha256: String,
    detection_rates: &'a [SimSummary],
    config: &'a TrackingConfig,
}

/// The mean value of dataset `d`'s rows of `model` that `keep` accepts (None: no such rows).
fn mean_where(rows: &[MetricRow], d: Dataset, model: &str, keep: impl Fn(&MetricRow) -> bool) -> Option<f64> {
    let v: Vec<f64> = rows.iter().filter(|r| r.key("dataset") == d.name() && r.model == model && keep(r)).map(|r| r.value).collect();
    (!v.is_empty()).then(|| mean_std(&v).0)
}

fn mean(rows: &[MetricRow], d: Dataset, model: &str, agg: &str, h: Option<f64>, steps: Option<i64>) -> Option<f64> {
    mean_where(rows, d, model, |r| {
        r.aggregate == agg && h.is_none_or(|h| r.horizon_min == h) && steps.is_none_or(|s| r.sampling_steps == s)
    })
}

/// What the numbers say, per dataset: T-CFM against each baseline at every horizon, 1 vs 100 steps, DDPM.
pub fn findings(rows: &[MetricRow], datasets: &[Dataset]) -> String {
    let mut md = String::from("## Findings\n\n");
    for &d in datasets {
        for base in ["particle_filter", "constant_velocity", "ddpm"] {
            let mut lost = Vec::new();
            let mut gaps = Vec::new();
            for &(_, h) in &HORIZONS {
                if let (Some(t), Some(b)) =
                    (mean(rows, d, "tcfm", "mean_of_k", Some(h), None), mean(rows, d, base, "mean_of_k", Some(h), None))
                {
                    gaps.push(format!("{h:.0} min {:+.0} %", 100.0 * (t - b) / b));
                    if t >= b {
                        lost.push(format!("{h:.0}"));
                    }
                }
            }
            if gaps.is_empty() {
                continue;
            }
            let verdict = if lost.is_empty() {
                "**beats** it at every horizon".to_string()
            } else {
                format!("does **not** beat it at {} min", lost.join(", "))
            };
            let _ = writeln!(md, "- {}: T-CFM against {base}: {verdict} (ADE, T-CFM relative to it: {}).", d.name(), gaps.join(", "));
        }
        md.push_str(&score_findings(d, "energy score", |m, h| ensemble_mean(rows, d, m, ENERGY_SCORE, "pos", h)));
        md.push_str(&score_findings(d, "samples' mean (ADE)", |m, h| mean(rows, d, m, SAMPLE_MEAN, Some(h), None)));
        for (agg, what) in [("mean_of_k", "ADE (mean of K)"), (SAMPLE_MEAN, "ADE of the samples' mean")] {
            for base in ["constant_velocity", "particle_filter"] {
                if let Some(lost) = claims::not_clearly_ahead(rows, d, "tcfm", base, agg) {
                    let verdict =
                        if lost.is_empty() { "at every horizon".to_string() } else { format!("**not** at {} min", claims::join(&lost)) };
                    // The issue's goal is stated in the paper's metric, mean of K.
                    let goal = if agg != "mean_of_k" {
                        ""
                    } else if lost.is_empty() {
                        " (goal met)"
                    } else {
                        " (goal not met)"
                    };
                    let _ = writeln!(
                        md,
                        "- {}: T-CFM ahead of {base} in {what} by more than two seed std of their per-seed difference: {verdict}{goal}.",
                        d.name()
                    );
                }
            }
        }
        let avg = |m: &str, n: i64| -> Option<f64> { mean(rows, d, m, "mean_of_k", None, Some(n)) };
        for m in ["tcfm", "ddpm"] {
            let study = format!("{m}_steps_study");
            if let (Some(one), Some(many)) = (avg(&study, 1), avg(&study, 100)) {
                let gap = 100.0 * (one - many) / many;
                // The criterion is that one step costs no accuracy: a 1-step ADE below the
                // 100-step one meets it (mean-of-K rewards samples near the conditional mean).
                let ok = if gap > 5.0 {
                    "**more than 5 %** worse"
                } else if gap < -5.0 {
                    "1 step is better; meets the criterion"
                } else {
                    "within 5 %"
                };
                let _ = writeln!(
                    md,
                    "- {}: {m} ADE averaged over the horizons with 1 sampling step {one:.4} vs 100 steps {many:.4} ({gap:+.1} %, {ok}).",
                    d.name()
                );
            }
        }
    }
    md.push('\n');
    md
}

/// A table's header: the leading columns, then one column group over the horizons per group name.
fn horizons_header(md: &mut String, lead: &[&str], groups: &[&str]) {
    md.push('|');
    for c in lead {
        let _ = write!(md, " {c} |");
    }
    for g in groups {
        for (_, h) in HORIZONS {
            let _ = write!(md, " {g} {h:.0} min |");
        }
    }
    md.push_str("\n|");
    md.push_str(&"---|".repeat(lead.len() + groups.len() * HORIZONS.len()));
    md.push('\n');
}

/// The models a table lists for dataset `d`: ours and the baselines, then the published models
/// where this run trained them.
fn table_models(rows: &[MetricRow], d: Dataset) -> impl Iterator<Item = &'static str> + '_ {
    let refs = ["tcfm_ref", "cadence_ref"].into_iter().filter(move |m| rows.iter().any(|r| r.key("dataset") == d.name() && r.model == *m));
    MODELS.into_iter().chain(refs)
}

fn table_one(rows: &[MetricRow], datasets: &[Dataset]) -> String {
    let mut md = String::from("## Table I layout: ADE (mean of K) and best of K, fraction of the map side\n\n");
    horizons_header(&mut md, &["dataset", "model", "steps"], &["ADE", "best"]);
    for &d in datasets {
        for m in table_models(rows, d) {
            let of = |agg: &str, h: f64| -> Vec<&MetricRow> {
                rows.iter().filter(|r| r.key("dataset") == d.name() && r.model == m && r.aggregate == agg && r.horizon_min == h).collect()
            };
            let steps = rows.iter().find(|r| r.key("dataset") == d.name() && r.model == m).map_or(0, |r| r.sampling_steps);
            let _ = write!(md, "| {} | {m} | {steps} |", d.name());
            for agg in ["mean_of_k", "best_of_k"] {
                for (_, h) in HORIZONS {
                    let _ = write!(md, " {} |", cell(&of(agg, h)));
                }
            }
            md.push('\n');
        }
    }
    md.push_str(
        "\nThe paper's Table I is printed beside ours below. The authors' notebook output for the CADENCE (DDPM) baseline on their 4-detect (Medium) data \
         gives ADE 0.0455 / 0.0760 / 0.1034 and best-of-30 0.0288 / 0.0455 / 0.0603 at 0 / 30 / 60 min.\n\n",
    );
    md
}

/// The mean over seeds of a model's `ensemble` row (`metric`, `feature`, horizon `h`).
fn ensemble_mean(rows: &[MetricRow], d: Dataset, model: &str, metric: &str, feature: &str, h: f64) -> Option<f64> {
    mean_where(rows, d, model, |r| r.aggregate == "ensemble" && r.metric == metric && r.feature == feature && r.horizon_min == h)
}

/// Per dataset, T-CFM's score `what` (`value(model, horizon)`, lower is better) against each
/// baseline at every horizon (a line each).
fn score_findings(d: Dataset, what: &str, value: impl Fn(&str, f64) -> Option<f64>) -> String {
    let mut md = String::new();
    for base in ["particle_filter", "constant_velocity"] {
        let pairs: Vec<(f64, f64, f64)> = HORIZONS.iter().filter_map(|&(_, h)| Some((h, value("tcfm", h)?, value(base, h)?))).collect();
        if pairs.is_empty() {
            continue;
        }
        let lost: Vec<String> = pairs.iter().filter(|(_, t, b)| t >= b).map(|(h, _, _)| format!("{h:.0}")).collect();
        let gaps: Vec<String> = pairs.iter().map(|(h, t, b)| format!("{h:.0} min {:+.0} %", 100.0 * (t - b) / b)).collect();
        let verdict =
            if lost.is_empty() { "lower at every horizon".to_string() } else { format!("**not** lower at {} min", lost.join(", ")) };
        let _ = writeln!(md, "- {}: T-CFM's {what} against {base}: {verdict} ({}).", d.name(), gaps.join(", "));
    }
    md
}

/// The samples as a distribution: energy score and the central 80 % band's coverage per axis.
fn distribution_table(rows: &[MetricRow], datasets: &[Dataset]) -> String {
    if !rows.iter().any(|r| r.metric == ENERGY_SCORE) {
        return String::new();
    }
    let mut md = String::from(
        "## The samples as a distribution: energy score, the 80 % band, the samples' mean\n\n\
         Energy score E‖X − y‖ − ½ E‖X − X′‖ over the K samples X (the CRPS of a position, fraction of the map side; a single forecast's is its ADE, so \
         constant velocity's equals its row above), and the share of the scored windows whose true position lies inside the samples' central 80 % band \
         on each axis (x / y; nominal 80 %), mean over seeds. Mean of K charges a sampler its spread; the energy score credits the spread back where it \
         covers the truth, so a calibrated sampler scores below its mean of K and a collapsed one does not. Last, the ADE of the samples' mean taken \
         as one forecast (a single forecast's is its ADE): what the sampler knows beyond its spread. Where the motion cannot be told from the \
         detections a calibrated sampler's mean of K is up to √2 × this.\n\n",
    );
    horizons_header(&mut md, &["dataset", "model"], &["energy", "80 % x / y", "ADE of the mean"]);
    for &d in datasets {
        for m in table_models(rows, d) {
            let _ = write!(md, "| {} | {m} |", d.name());
            for (_, h) in HORIZONS {
                let _ = write!(md, " {} |", ensemble_mean(rows, d, m, ENERGY_SCORE, "pos", h).map_or("–".into(), |v| format!("{v:.4}")));
            }
            for (_, h) in HORIZONS {
                let band = |axis: &str| ensemble_mean(rows, d, m, "coverage_80", axis, h);
                let _ = match (band("x"), band("y")) {
                    (Some(x), Some(y)) => write!(md, " {:.0} / {:.0} % |", 100.0 * x, 100.0 * y),
                    _ => write!(md, " – |"),
                };
            }
            for (_, h) in HORIZONS {
                let _ = write!(md, " {} |", mean(rows, d, m, SAMPLE_MEAN, Some(h), None).map_or("–".into(), |v| format!("{v:.4}")));
            }
            md.push('\n');
        }
    }
    md.push('\n');
    md
}

fn steps_table(rows: &[MetricRow], timings: &[Timing], datasets: &[Dataset]) -> String {
    if timings.is_empty() {
        return String::new();
    }
    let (w, k) = (timings[0].windows, timings[0].k);
    let mut md = format!(
        "## ADE against sampling steps (seed 0, {w} of the scored test windows evenly spaced, K = {k})\n\nThe same windows and noise seed at every N; a subset of the main table's windows, so its figures are not the table's.\n\n| dataset | model | N | ADE 0 | ADE 60 min | ADE 120 min | mean over horizons | ms per window ({k} samples) |\n|---|---|---|---|---|---|---|---|\n"
    );
    for &d in datasets {
        for t in timings.iter().filter(|t| t.dataset == d) {
            let m = format!("{}_steps_study", t.model);
            let n = Some(t.sampling_steps as i64);
            let f = |h: Option<f64>| mean(rows, d, &m, "mean_of_k", h, n).map_or("–".into(), |v| format!("{v:.4}"));
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} | {} | {} | {:.1} |",
                d.name(),
                t.model,
                t.sampling_steps,
                f(Some(0.0)),
                f(Some(60.0)),
                f(Some(120.0)),
                f(None),
                t.seconds_per_window * 1e3
            );
        }
    }
    md.push('\n');
    md
}

fn detection_table(sims: &[SimSummary], trackers: sim::Trackers) -> String {
    let mut md = String::from("## The simulated datasets\n\n| dataset | detection factor | episodes kept | discarded (≥ 2000 min) | reached a hideout | mean length (min) | detection rate | GrAMMI's |\n|---|---|---|---|---|---|---|---|\n");
    let (mut notes, mut off) = (Vec::new(), Vec::new());
    for s in sims {
        let (ours, paper) = (s.detection_rate * 100.0, s.dataset.paper_detection_rate() * 100.0);
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {:.0} | {ours:.1} % | {paper:.1} % |",
            s.dataset.name(),
            s.detection_factor,
            s.episodes,
            s.discarded_long,
            s.reached_hideout,
            s.mean_minutes
        );
        if (ours - paper).abs() > 5.0 {
            notes.push(format!("{} ({ours:.1} % vs {paper:.1} %)", s.dataset.name()));
        }
        if (ours - paper).abs() > 3.0 {
            off.push(s.dataset.name());
        }
    }
    if !sims.is_empty() {
        let _ = if off.is_empty() {
            writeln!(md, "\nDetection rates within 3 points of GrAMMI's on every dataset here (goal met).")
        } else {
            writeln!(md, "\nDetection rates **not** within 3 points of GrAMMI's on {} (goal not met).", off.join(", "))
        };
    }
    if !notes.is_empty() {
        let _ = writeln!(
            md,
            "\nOur detection rates differ from GrAMMI's by more than five points on {}. The trackers here: {} helicopter(s), helicopters that {}, the `{}` \
             intercept rule, detections acted on after {} min (`[simulate.trackers]`). No setting of these measured brings all three datasets within 3 points of \
             GrAMMI's (docs/log, 2026-12-22: every one that lifts Medium toward 44 % lifts High past 70 %); `simulate.detection_ranges = \"matched\"` (the default) \
             scales each dataset's detection ranges to GrAMMI's rates instead of the reference's factors. Other causes: \
             the forest map is the authors' rendered picture (ρ = G/255, dense patches 0.25 where the simulator's map has 0.2), the camera list is \
             `original_and_more.txt` while GrAMMI's datasets report 55 known / 26 unknown cameras (unverified); GrAMMI's rates themselves are unverified in our \
             reference.",
            notes.join(", "),
            trackers.helicopters,
            crate::engine::util::serde_name(&trackers.helicopter_chase),
            crate::engine::util::serde_name(&trackers.intercept),
            trackers.report_delay_min
        );
    }
    md.push('\n');
    md
}

/// A map of one window: mountain, hideouts, detections, truth and samples of each model.
fn map_svg(w: &MapWindow) -> Result<String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (460 + LEGEND_W, 460)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (plot, side) = root.split_horizontally(460);
        let (x0, x1, y0, y1) = bounds(w.truth.iter().chain(&w.detections).chain(w.samples.values().flatten().flatten()));
        // Equal scales on both axes: a square view around everything drawn.
        let half = ((x1 - x0).max(y1 - y0) / 2.0 + 40.0).max(100.0);
        let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        let mut chart = ChartBuilder::on(&plot)
            .caption(format!("{} window {}", w.dataset.name(), w.window_id), ("sans-serif", 13))
            .margin(8)
            .x_label_area_size(28)
            .y_label_area_size(56)
            .build_cartesian_2d((cx - half)..(cx + half), (cy - half)..(cy + half))
            .map_err(err)?;
        chart.configure_mesh().x_desc("x (cells)").y_desc("y (cells)").draw().map_err(err)?;
        let (mx, my) = (super::world::MOUNTAIN.0 as f64, super::world::MOUNTAIN.1 as f64);
        let (a, b) = (super::world::MOUNTAIN_ARM as f64, super::world::MOUNTAIN_HALF_WIDTH as f64);
        chart
            .draw_series([
                Rectangle::new([(mx - a, my - b), (mx + a, my + b)], RGBColor(150, 150, 150).filled()),
                Rectangle::new([(mx - b, my - a), (mx + b, my + a)], RGBColor(150, 150, 150).filled()),
            ])
            .map_err(err)?;
        let palette = Palette::new(&MODELS);
        for m in MODELS.iter() {
            let Some(samples) = w.samples.get(*m) else { continue };
            let col = palette.of(m);
            for sample in samples {
                chart.draw_series(LineSeries::new(sample.iter().map(|p| (p[0], p[1])), col.mix(0.45).stroke_width(1))).map_err(err)?;
            }
        }
        chart.draw_series(LineSeries::new(w.truth.iter().map(|p| (p[0], p[1])), BLACK.stroke_width(2))).map_err(err)?;
        chart.draw_series(w.detections.iter().map(|p| Cross::new((p[0], p[1]), 4, RED.stroke_width(2)))).map_err(err)?;
        chart.draw_series(std::iter::once(TriangleMarker::new((w.known_hideout[0], w.known_hideout[1]), 6, BLUE.filled()))).map_err(err)?;
        let mut entries: Vec<(String, Mark)> =
            MODELS.iter().filter(|m| w.samples.contains_key(**m)).map(|m| (m.to_string(), Mark::Line(palette.of(m)))).collect();
        entries.extend([
            ("truth".to_string(), Mark::Line(BLACK)),
            ("detections".to_string(), Mark::Cross(RED)),
            ("known hideout".to_string(), Mark::Triangle(BLUE)),
        ]);
        side_legend(&side, &entries, 11)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// The report's charts per dataset: ADE against the horizon and against sampling steps, maps.
fn charts(ds: &[Dataset], curves: &[Curve], timings: &[Timing], rows: &[MetricRow], maps: &[MapWindow]) -> Result<String> {
    let mut body = String::new();
    for &d in ds {
        let series: Vec<(String, Vec<(f64, f64)>)> = MODELS
            .iter()
            .filter_map(|m| curves.iter().find(|c| c.dataset == d && c.model == *m))
            .map(|c| (c.model.clone(), c.per_step.iter().enumerate().map(|(j, v)| (j as f64, *v)).collect()))
            .collect();
        let _ = write!(body, "<h2>{}</h2>\n<div class=\"maps\">", d.name());
        body.push_str(&line_chart(
            &format!("{}: ADE (mean of K) vs minutes ahead", d.name()),
            "minutes ahead",
            "ADE (map fraction)",
            &series,
            false,
            &Palette::new(&MODELS),
        )?);
        let study: Vec<(String, Vec<(f64, f64)>)> = ["tcfm", "ddpm"]
            .iter()
            .map(|m| {
                let pts = timings
                    .iter()
                    .filter(|t| t.dataset == d && t.model == *m)
                    .filter_map(|t| {
                        mean(rows, d, &format!("{m}_steps_study"), "mean_of_k", None, Some(t.sampling_steps as i64))
                            .map(|v| (t.sampling_steps as f64, v))
                    })
                    .collect();
                (m.to_string(), pts)
            })
            .collect();
        body.push_str(&line_chart(
            &format!("{}: ADE vs sampling steps", d.name()),
            "sampling steps (log)",
            "ADE (map fraction)",
            &study,
            true,
            &Palette::new(&MODELS),
        )?);
        for w in maps.iter().filter(|w| w.dataset == d) {
            body.push_str(&map_svg(w)?);
        }
        body.push_str("</div>\n");
    }
    Ok(body)
}

/// The report's title and its Data and Models paragraphs.
fn opening(cfg: &TrackingConfig, run_id: &str, terrain_sha: &str) -> String {
    let ds = &cfg.run.datasets;
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# Tracking report `{run_id}`: Prisoner Escape, {} (simulated)\n",
        ds.iter().map(|d| d.name()).collect::<Vec<_>>().join(", ")
    );
    if cfg.evaluate.split == super::EvalSplit::Val {
        md.push_str(
            "**Scored on the validation episodes** (`evaluate.split = \"val\"`, where model choices are judged), not the test ones.\n\n",
        );
    }
    let sc = &cfg.simulate;
    let _ = writeln!(
        md,
        "Data: episodes simulated in Rust on the authors' terrain picture (`{}`, sha256 `{}`), train seeds {}–{}, validation {}–{}, test {}–{} (split by episode); \
         train windows every {} minutes, test windows every {} minutes, {} of them scored per dataset (evenly spaced; 0 = all). \
         ADE: Euclidean distance over 2428 (the map side) at future indices 0, 29, 59, 89, 119 (0/30/60/90/120 min; index 0 is the position at the window's start), \
         for the mean over K = {} samples and for the best of K (the sample with the smallest summed distance); mean ± std over {} evaluation seeds{}.\n",
        cfg.run.terrain.display(),
        &terrain_sha[..12.min(terrain_sha.len())],
        sc.train_seeds[0],
        sc.train_seeds[1] - 1,
        sc.val_seeds[0],
        sc.val_seeds[1] - 1,
        sc.test_seeds[0],
        sc.test_seeds[1] - 1,
        cfg.window.train_stride,
        cfg.window.eval_stride,
        cfg.evaluate.eval_windows,
        cfg.evaluate.k,
        cfg.evaluate.seeds,
        match cfg.models.replicas {
            1 => " (sampling one training of each model: the ± is the draws', not a retraining's)".to_string(),
            n => format!(
                " (seed s samples training s mod {n} of T-CFM and of DDPM, trained with seeds {}–{}: the ± holds a retraining's spread; the published models and the ablation's variants trained once)",
                cfg.models.train.seed,
                cfg.models.train.seed + n as u64 - 1
            ),
        }
    );
    let m = &cfg.models;
    let _ = writeln!(
        md,
        "Models: T-CFM and DDPM (the CADENCE-style baseline, T = {}) on the same U-Net ({:?} profile: dim {}, an LSTM over the last ≤ 32 detections{} + the global vector \
         [known hideout, start time], {} training steps of batch {}, lr {}), target {}{}, T-CFM's network predicting {} ({}) with {} Euler steps and DDPM with {} sampling steps in the main table; a particle filter \
         ({} particles, the same detections, the mountain, {} % of particles heading for the known hideout); constant velocity from the last two detections.\n",
        m.ddpm_timesteps,
        m.profile,
        m.unet.dim,
        if m.token_motion { " (each token with its motion: Δt and displacement to the last detection; the reference's token is [Δt, x, y] alone)" } else { "" },
        m.train.steps,
        m.train.batch_size * m.train.accumulate,
        m.train.lr,
        crate::engine::util::serde_name(&m.target),
        if m.pin_detected_start { ", the start position pinned by inpainting where the last detection is at the window's start (the reference does not pin)" } else { "" },
        crate::engine::models::cfm::CfmPrediction::describe(m.cfm_prediction),
        if m.cfm_prediction == crate::engine::models::cfm::CfmPrediction::Velocity { "the reference" } else { "x1; the reference predicts the velocity, see ARCHITECTURE.md" },
        m.sampling_steps,
        m.ddpm_sampling_steps,
        cfg.evaluate.particle_filter.particles,
        (cfg.evaluate.particle_filter.hideout_share * 100.0).round()
    );
    md
}

pub fn run(cfg: &TrackingConfig, ev: &Path, sim_dir: &Path, fingerprint: &str, out: &Path) -> Result<StageSummary> {
    let t0 = std::time::Instant::now();
    let mut s = StageSummary::new("report");
    let read = |name: &str| std::fs::read_to_string(ev.join(name)).with_context(|| format!("reading {}", ev.join(name).display()));
    let rows: Vec<MetricRow> = serde_json::from_str(&read("metrics.json")?)?;
    let curves: Vec<Curve> = serde_json::from_str(&read("curves.json")?)?;
    let timings: Vec<Timing> = serde_json::from_str(&read("steps_study.json")?)?;
    let maps: Vec<MapWindow> = serde_json::from_str(&read("maps.json")?)?;
    let sims: Vec<SimSummary> = cfg
        .run
        .datasets
        .iter()
        .map(|d| crate::engine::util::read_json(&sim_dir.join(d.name()).join("summary.json")))
        .collect::<Result<_>>()?;
    s.rows_in = rows.len() as u64;
    let run_id = crate::engine::report::run_id(fingerprint);
    let terrain_sha = crate::engine::util::sha256_file(&cfg.run.terrain).unwrap_or_default();
    let ds = &cfg.run.datasets;
    let mut md = opening(cfg, &run_id, &terrain_sha);
    let m = &cfg.models;
    md.push_str(&findings(&rows, ds));
    md.push_str(&claims::claims(&rows, ds, m.sampling_steps as i64));
    md.push_str(&detection_table(&sims, cfg.simulate.trackers));
    md.push_str(&table_one(&rows, ds));
    md.push_str(&distribution_table(&rows, ds));
    md.push_str(&claims::paper_table(&rows, ds));
    md.push_str(&claims::ablation_table(&rows, ds, &super::ablation::Departure::ours(&cfg.models)));
    md.push_str(&steps_table(&rows, &timings, ds));
    let commit = git_commit();
    let _ = writeln!(md, "## Provenance\n\n- commit: `{}`\n- config: `provenance.json` (whole), profile {:?}\n- seeds: episodes as above; training seeds {}..{} ({} trainings of T-CFM and DDPM); evaluation seeds 0..{}\n", commit.as_deref().unwrap_or("unknown"), m.profile, m.train.seed, m.train.seed + m.replicas as u64, m.replicas, cfg.evaluate.seeds);
    let body = charts(ds, &curves, &timings, &rows, &maps)?;
    let prov = Provenance {
        run_id: run_id.clone(),
        created_at: crate::engine::util::now_iso(),
        commit,
        terrain_sha256: terrain_sha,
        detection_rates: &sims,
        config: cfg,
    };
    crate::engine::report::write_report(out, ev, "Tracking report", &md, &body, None, &prov, cfg.run.reports_dir.as_deref(), &run_id)?;
    s.rows_out = rows.len() as u64;
    s.seconds = t0.elapsed().as_secs_f64();
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(model: &str, h: f64, v: f64) -> MetricRow {
        super::claims::tests::ade_row(Dataset::Low, model, 0, 0, h, v)
    }

    #[test]
    fn findings_say_where_tcfm_wins_and_loses() {
        let mut rows = Vec::new();
        for (_, h) in HORIZONS {
            rows.push(row("tcfm", h, 0.05 + h / 1000.0));
            rows.push(row("particle_filter", h, 0.06 + h / 1000.0));
            // Constant velocity better at 0 min only.
            rows.push(row("constant_velocity", h, if h == 0.0 { 0.01 } else { 0.5 }));
        }
        let f = findings(&rows, &[Dataset::Low]);
        assert!(f.contains("against particle_filter: **beats** it at every horizon"), "{f}");
        assert!(f.contains("against constant_velocity: does **not** beat it at 0 min"), "{f}");
        assert!(
            f.contains("low: T-CFM ahead of particle_filter in ADE (mean of K) by more than two seed std of their per-seed difference: at every horizon (goal met)"),
            "{f}"
        );
        assert!(f.contains("ahead of constant_velocity in ADE (mean of K) by more than two seed std of their per-seed difference: **not** at 0 min (goal not met)"), "{f}");
        assert!(!f.contains("energy score") && !f.contains("samples' mean"), "no energy or sample-mean rows, no such line: {f}");
    }

    #[test]
    fn a_run_scored_on_validation_episodes_says_so_before_anything_else() {
        let test: TrackingConfig = crate::engine::pipeline::parse_config("").unwrap();
        let val: TrackingConfig = crate::engine::pipeline::parse_config("[evaluate]\nsplit = \"val\"\n").unwrap();
        assert_eq!((test.evaluate.split.file(), val.evaluate.split.file()), ("test.parquet", "val.parquet"));
        assert!(!opening(&test, "r", "s").contains("validation episodes**"));
        let md = opening(&val, "r", "s");
        assert!(md.find("**Scored on the validation episodes**").is_some_and(|i| i < md.find("Data:").unwrap()), "{md}");
        assert!(
            crate::engine::pipeline::parse_config::<TrackingConfig>("[evaluate]\nsplit = \"train\"\n").is_err(),
            "an unknown split is an error"
        );
    }

    #[test]
    fn the_detection_table_says_whether_the_rates_are_within_three_points_of_grammis() {
        let sim = |dataset: Dataset, rate: f64| SimSummary {
            dataset,
            detection_factor: 2.7,
            episodes: 446,
            discarded_long: 4,
            reached_hideout: 400,
            mean_minutes: 900.0,
            detection_rate: rate,
            detection_rate_train: rate,
            seconds: 0.5,
        };
        let within = detection_table(&[sim(Dataset::Low, 0.126), sim(Dataset::High, 0.655)], sim::Trackers::default());
        assert!(within.contains("| low | 2.7 | 446 |") && within.contains("12.6 % | 12.9 % |"), "{within}");
        assert!(within.contains("within 3 points of GrAMMI's on every dataset here (goal met)"), "{within}");
        let off = detection_table(&[sim(Dataset::Low, 0.126), sim(Dataset::Medium, 0.40)], sim::Trackers::default());
        assert!(off.contains("**not** within 3 points of GrAMMI's on medium (goal not met)"), "{off}");
        assert!(!off.contains("more than five points"), "4 points off is not 5: {off}");
    }

    #[test]
    fn the_energy_score_is_judged_from_its_own_rows_and_tabled_with_the_bands() {
        let ens = |model: &str, metric: &str, feature: &str, h: f64, v: f64| MetricRow {
            aggregate: "ensemble".into(),
            metric: metric.into(),
            feature: feature.into(),
            ..row(model, h, v)
        };
        let mut rows = Vec::new();
        for (_, h) in HORIZONS {
            // Mean of K: T-CFM behind constant velocity everywhere; energy: ahead but at 120 min.
            rows.push(row("tcfm", h, 0.2));
            rows.push(row("constant_velocity", h, 0.1));
            rows.push(ens("tcfm", ENERGY_SCORE, "pos", h, if h == 120.0 { 0.3 } else { 0.05 }));
            rows.push(ens("constant_velocity", ENERGY_SCORE, "pos", h, 0.1));
            rows.push(ens("tcfm", "coverage_80", "x", h, 0.78));
            rows.push(ens("tcfm", "coverage_80", "y", h, 0.91));
            // A coverage row is never read as an energy score.
            rows.push(ens("constant_velocity", "coverage_80", "x", h, 0.0));
            // The samples' mean: ahead of constant velocity but at 0 min, by a margin clear of
            // the seeds' spread at 30 min only (seed 1 is far off elsewhere).
            for seed in 0..3u64 {
                let ours = if h == 0.0 {
                    0.12
                } else if h == 30.0 || seed != 1 {
                    0.08
                } else {
                    0.099
                };
                rows.push(MetricRow { aggregate: SAMPLE_MEAN.into(), seed, ..row("tcfm", h, ours) });
                rows.push(MetricRow { aggregate: SAMPLE_MEAN.into(), seed, ..row("constant_velocity", h, 0.1) });
            }
        }
        let f = findings(&rows, &[Dataset::Low]);
        assert!(f.contains("against constant_velocity: does **not** beat it at 0, 30, 60, 90, 120 min"), "{f}");
        assert!(f.contains("low: T-CFM's energy score against constant_velocity: **not** lower at 120 min (0 min -50 %"), "{f}");
        assert!(
            f.contains("low: T-CFM's samples' mean (ADE) against constant_velocity: **not** lower at 0 min (0 min +20 %, 30 min -20 %"),
            "{f}"
        );
        assert!(
            f.contains("low: T-CFM ahead of constant_velocity in ADE of the samples' mean by more than two seed std of their per-seed difference: **not** at 0, 60, 90, 120 min."),
            "{f}"
        );
        let t = distribution_table(&rows, &[Dataset::Low]);
        assert!(t.contains("| low | tcfm | 0.0500 | 0.0500 | 0.0500 | 0.0500 | 0.3000 | 78 / 91 % |"), "{t}");
        assert!(t.contains("| 0.1200 | 0.0800 | 0.0863 | 0.0863 | 0.0863 |\n"), "the samples' mean, last: {t}");
        assert!(t.contains("| low | constant_velocity | 0.1000 |"), "{t}");
        assert!(t.contains("| low | particle_filter | – |"), "{t}");
    }
}
