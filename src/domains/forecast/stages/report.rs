//! Report: metrics → `<workdir>/report/report.md` (the paper-style table), `report.html`
//! (the same with SVG charts), `metrics.json`,
//! `metrics.parquet`, `provenance.json`; copied to `<reports_dir>/<run-id>/`.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use serde::Serialize;

use crate::domains::forecast::config::ForecastConfig;
use crate::engine::metrics::{mean_std, MetricRow};
use crate::engine::report::{cell, git_commit, run_id, write_report};
use crate::engine::stage::StageSummary;

#[derive(Serialize)]
pub struct Provenance {
    pub run_id: String,
    pub created_at: String,
    pub commit: Option<String>,
    pub store_fingerprint: String,
    pub windows: serde_json::Value,
    pub seeds: u64,
    pub split_seed: u64,
    pub config: ForecastConfig,
}

/// The mean over seeds of a share, as a percentage with `digits` decimals ("–" when absent).
fn share_cell(rows: &[&MetricRow], digits: usize) -> String {
    if rows.is_empty() {
        return "–".into();
    }
    format!("{:.digits$} %", 100.0 * rows.iter().map(|r| r.value).sum::<f64>() / rows.len() as f64)
}

/// Markdown tables: models as rows, feature × horizon as columns, mean ± std over seeds.
pub fn tables(rows: &[MetricRow]) -> String {
    let mut models: Vec<String> = rows.iter().map(|r| r.model.clone()).collect();
    models.sort();
    models.dedup();
    let mut horizons: Vec<f64> = rows.iter().filter(|r| r.feature != "pos").map(|r| r.horizon_min).collect();
    horizons.sort_by(f64::total_cmp);
    horizons.dedup();
    let mut md = String::new();
    for aggregate in ["mean_of_k", "best_of_k"] {
        for metric in ["mae", "rmse"] {
            let _ = writeln!(md, "\n### {} ({})\n", metric.to_uppercase(), aggregate.replace('_', " "));
            let mut head = "| model |".to_string();
            let mut rule = "|---|".to_string();
            for f in ["lon (deg)", "lat (deg)", "alt (ft)"] {
                for h in &horizons {
                    let _ = write!(head, " {f} {h} min |");
                    rule.push_str("---|");
                }
            }
            let _ = writeln!(md, "{head}\n{rule}");
            for m in &models {
                let mut line = format!("| {m} |");
                for f in ["lon", "lat", "alt_ft"] {
                    for h in &horizons {
                        let sel: Vec<&MetricRow> = rows
                            .iter()
                            .filter(|r| {
                                &r.model == m && r.aggregate == aggregate && r.metric == metric && r.feature == f && r.horizon_min == *h
                            })
                            .collect();
                        let _ = write!(line, " {} |", cell(&sel));
                    }
                }
                let _ = writeln!(md, "{line}");
            }
        }
        let _ = writeln!(md, "\n### ADE / FDE, km ({})\n\n| model | ADE | FDE |\n|---|---|---|", aggregate.replace('_', " "));
        for m in &models {
            let pick = |metric: &str| -> Vec<&MetricRow> {
                rows.iter().filter(|r| &r.model == m && r.aggregate == aggregate && r.metric == metric).collect()
            };
            let _ = writeln!(md, "| {m} | {} | {} |", cell(&pick("ade_km")), cell(&pick("fde_km")));
        }
    }
    md
}

/// CRPS, the central-80 % coverage and the implausible share per model (aggregate `ensemble`).
pub fn distribution_table(rows: &[MetricRow], plaus: Option<&crate::domains::forecast::stages::evaluate::Plausibility>) -> String {
    let mut models: Vec<String> = rows.iter().filter(|r| r.aggregate == "ensemble").map(|r| r.model.clone()).collect();
    models.sort();
    models.dedup();
    if models.is_empty() {
        return String::new();
    }
    let mut md = String::from(
        "\n## The distribution, not only its mean\n\nCRPS (ensemble estimator over the K samples; equals the MAE for a deterministic model), coverage of the samples' central 80 % \
         (10th–90th percentile; 0.80 is calibrated) and the implausible share: individual sampled grid steps, from the last history point on, whose ground speed, vertical rate or turn rate \
         lies beyond the training flights' 99.9th percentile.",
    );
    if let Some(p) = plaus {
        let e = &p.envelope;
        let _ = write!(
            md,
            " Envelope: {:.0} m/s, {:.1} m/s vertical, {:.2} °/s; the test flights themselves exceed it on {:.2} % of their steps.",
            e.speed_ms,
            e.vertical_ms,
            e.turn_deg_s,
            100.0 * p.test_truth_share
        );
    }
    md.push_str("\n\n| model | CRPS lon 15 / 30 min (deg) | CRPS lat 15 / 30 min (deg) | CRPS alt 15 / 30 min (ft) | coverage 80 % lon / lat / alt at 30 min | implausible steps | beyond speed / vertical / turn |\n|---|---|---|---|---|---|---|\n");
    for m in &models {
        let pick = |metric: &str, f: &str, h: Option<f64>| -> Vec<&MetricRow> {
            rows.iter()
                .filter(|r| {
                    &r.model == m
                        && r.aggregate == "ensemble"
                        && r.metric == metric
                        && r.feature == f
                        && h.is_none_or(|h| r.horizon_min == h)
                })
                .collect()
        };
        let two = |f: &str| format!("{} / {}", cell(&pick("crps", f, Some(15.0))), cell(&pick("crps", f, Some(30.0))));
        let cov: Vec<String> = ["lon", "lat", "alt_ft"].iter().map(|f| cell(&pick("coverage_80", f, Some(30.0)))).collect();
        let imp = share_cell(&pick("implausible_share", "pos", None), 2);
        let each: Vec<String> = crate::domains::forecast::metrics::IMPLAUSIBLE[1..]
            .iter()
            .map(|f| share_cell(&pick("implausible_share", f, None), 2))
            .collect();
        let each = if each.iter().all(|c| c == "–") { "–".to_string() } else { each.join(" / ") };
        let cov = if cov.iter().all(|c| c == "–") { "–".to_string() } else { cov.join(" / ") };
        let _ = writeln!(md, "| {m} | {} | {} | {} | {cov} | {imp} | {each} |", two("lon"), two("lat"), two("alt_ft"));
    }
    md
}

/// How often the truth lies inside the samples' central 50, 80 and 95 % bands, per feature at
/// 15 and 30 min (mean ± std over seeds): a calibrated sampler covers each band's nominal share.
pub fn calibration_table(rows: &[MetricRow]) -> String {
    let mut models: Vec<String> = rows.iter().filter(|r| r.metric.starts_with("coverage_")).map(|r| r.model.clone()).collect();
    models.sort();
    models.dedup();
    if models.is_empty() {
        return String::new();
    }
    let mut md = String::from(
        "\n## Calibration: the truth inside the samples' central bands\n\nShare of test windows whose true value lies between the samples' (100 − p)/2-th and (100 + p)/2-th \
         percentiles (read at plotting positions p·(K + 1): a calibrated ensemble of K samples covers p %), per band p, feature and horizon (15 / 30 min, mean ± std over seeds); a calibrated sampler covers p % (the reliability diagram below draws every band from \
         10 to 95 %). A band wider than (K − 1)/(K + 1) (82 % for K = 10) has the extreme samples for edges and covers at most that share.\n\n| model | band | lon 15 / 30 min | lat 15 / 30 min | alt 15 / 30 min |\n|---|---|---|---|---|\n",
    );
    for m in &models {
        for band in [50, 80, 95] {
            let metric = format!("coverage_{band}");
            let at = |f: &str, h: f64| -> String {
                cell(
                    &rows
                        .iter()
                        .filter(|r| &r.model == m && r.metric == metric && r.feature == f && r.horizon_min == h)
                        .collect::<Vec<_>>(),
                )
            };
            let pair = |f: &str| format!("{} / {}", at(f, 15.0), at(f, 30.0));
            let _ = writeln!(md, "| {m} | {band} % | {} | {} | {} |", pair("lon"), pair("lat"), pair("alt_ft"));
        }
    }
    md
}

/// Accuracy and time per window against the number of sampling steps.
fn steps_table(rows: &[MetricRow], metrics_dir: &Path, split: crate::domains::forecast::config::EvalSplit) -> String {
    let timings: Vec<crate::domains::forecast::stages::evaluate::StepTiming> =
        std::fs::read_to_string(metrics_dir.join("steps_study.json")).ok().and_then(|t| serde_json::from_str(&t).ok()).unwrap_or_default();
    if timings.is_empty() {
        return String::new();
    }
    let mut md = format!(
        "\n## Accuracy and time vs sampling steps (T-CFM: Euler steps; DDPM: strided DDIM steps, ancestral at N = T)\n\n{} {} windows, K = {}; mean ± std over seeds.\n\n| model | steps | ADE km (mean of K) | FDE km (mean of K) | ADE km (best of K) | implausible steps | ms per window (K samples) |\n|---|---|---|---|---|---|---|\n",
        timings[0].windows,
        split.name(),
        timings[0].k
    );
    for t in &timings {
        let study = format!("{}_steps_study", t.model);
        // Every column here is a whole-trajectory figure (feature `pos`).
        let pick = |metric: &str, agg: &str| -> Vec<&MetricRow> {
            rows.iter()
                .filter(|r| {
                    r.model == study
                        && r.sampling_steps == t.sampling_steps as i64
                        && r.metric == metric
                        && r.aggregate == agg
                        && r.feature == "pos"
                })
                .collect()
        };
        let imp = share_cell(&pick("implausible_share", "ensemble"), 1);
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {imp} | {:.1} |",
            t.model,
            t.sampling_steps,
            cell(&pick("ade_km", "mean_of_k")),
            cell(&pick("fde_km", "mean_of_k")),
            cell(&pick("ade_km", "best_of_k")),
            t.seconds_per_window * 1e3
        );
    }
    md
}

/// Mean over seeds of one metric cell (None when absent).
fn mean_of(rows: &[MetricRow], model: &str, steps: Option<i64>, metric: &str, feature: &str, horizon: Option<f64>) -> Option<f64> {
    mean_in(rows, "mean_of_k", model, steps, metric, feature, horizon)
}

/// [`mean_of`] over the rows of another aggregate (`ensemble`: CRPS, coverage).
fn mean_in(
    rows: &[MetricRow],
    aggregate: &str,
    model: &str,
    steps: Option<i64>,
    metric: &str,
    feature: &str,
    horizon: Option<f64>,
) -> Option<f64> {
    let v: Vec<f64> = rows
        .iter()
        .filter(|r| {
            r.model == model
                && r.aggregate == aggregate
                && r.metric == metric
                && r.feature == feature
                && steps.is_none_or(|s| r.sampling_steps == s)
                && horizon.is_none_or(|h| (r.horizon_min - h).abs() < 1e-9)
        })
        .map(|r| r.value)
        .collect();
    (!v.is_empty()).then(|| mean_std(&v).0)
}

/// A model's name in the Findings' prose.
fn model_name(model: &str) -> &str {
    match model {
        "tcfm" => "T-CFM",
        "ddpm" => "DDPM",
        "constant_velocity" => "constant velocity",
        "kalman_cv" => "the CV Kalman filter",
        "flightbert" => "FlightBERT-style",
        m => m,
    }
}

/// The baseline of least CRPS in a cell (metric feature name, horizon) and that CRPS.
fn best_baseline(rows: &[MetricRow], feature: &str, h: f64) -> Option<(&'static str, f64)> {
    ["constant_velocity", "kalman_cv", "flightbert"]
        .into_iter()
        .filter_map(|m| Some((m, mean_in(rows, "ensemble", m, None, "crps", feature, Some(h))?)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

/// The flight bootstrap's intervals of the goal cells (T-CFM's 80 % band and CRPS gain over
/// each cell's best baseline), from the evaluation's per-window scores.
fn goal_intervals(rows: &[MetricRow], metrics_dir: &Path, cfg: &ForecastConfig) -> Result<Option<super::intervals::FlightIntervals>> {
    let Some(per) = super::intervals::PerFlight::read(&metrics_dir.join("window_errors.parquet"))? else { return Ok(None) };
    Ok(per.intervals(cfg.evaluate.flight_bootstrap, cfg.evaluate.bootstrap_seed, |f, h| {
        best_baseline(rows, FEATURES[f].0, h).map(|(m, _)| m.to_string())
    }))
}

/// The first step again on the windows whose last history point lies within one grid step of a
/// raw report, when the evaluation scored them apart (`mae_last_reported`, a store reporting
/// more sparsely than the grid: see `evaluate::SPARSE_SHARE`); empty otherwise.
fn first_step_where_reported(rows: &[MetricRow]) -> String {
    let first = first_step_ratios(rows, "mae_last_reported");
    let Some(share) = mean_of(rows, "constant_velocity", None, "last_reported_share", "pos", Some(0.0)) else { return String::new() };
    if first.is_empty() {
        return String::new();
    }
    format!(
        "  - {:.0} % of the scored windows end their history on a point interpolated between raw reports more than one grid step apart: \
         the store reports more sparsely than the grid, and constant velocity's first step there extrapolates a line the resample \
         stage drew (exactly, where the next point lies on the same line). On the other {:.0} % (whose first future point may \
         still be one such): {}.\n",
        100.0 * (1.0 - share),
        100.0 * share,
        first_step_cells(&first)
    )
}

/// Per feature, T-CFM's first-step `metric` (mean of K, horizon 0) over constant velocity's.
fn first_step_ratios<'a>(rows: &[MetricRow], metric: &str) -> Vec<(&'a str, f64)> {
    FEATURES
        .iter()
        .filter_map(|(f, fl)| {
            Some((
                *fl,
                mean_of(rows, "tcfm", None, metric, f, Some(0.0))? / mean_of(rows, "constant_velocity", None, metric, f, Some(0.0))?,
            ))
        })
        .collect()
}

/// "lon 0.81×, lat 0.81×, alt 1.02× (goal within 1.1×: met)".
fn first_step_cells(first: &[(&str, f64)]) -> String {
    let cells: Vec<String> = first.iter().map(|(f, r)| format!("{f} {r:.2}×")).collect();
    let ok = first.iter().all(|(_, r)| *r <= 1.1);
    format!("{} (goal within 1.1×: {})", cells.join(", "), if ok { "met" } else { "**not met**" })
}

/// T-CFM judged as a probabilistic forecaster, goal by goal: its first step (30 s ahead)
/// against constant velocity (within 1.1×), its central 80 % band's coverage at 15 and 30 min
/// (75–85 %), and its CRPS against the best baseline's in each cell (10 % better); each line
/// says met or not, beside the cells' intervals over the test flights when there are any.
fn goal_findings(rows: &[MetricRow], step_s: i64, iv: Option<&super::intervals::FlightIntervals>) -> String {
    let mut md = String::new();
    let verdict = |ok: bool| if ok { "met" } else { "**not met**" };
    let first = first_step_ratios(rows, "mae");
    if !first.is_empty() {
        let _ = writeln!(md, "- First step ({} ahead), T-CFM's MAE over constant velocity's: {}.", ahead(step_s), first_step_cells(&first));
        md.push_str(&first_step_where_reported(rows));
    }
    let (mut cover, mut crps) = (Vec::new(), Vec::new());
    // "[lo, hi]" of a cell's flight-bootstrap interval, when there is one.
    let bracket = |m: Option<&BTreeMap<(usize, i64), super::intervals::Interval>>, fi: usize, h: f64, scale: f64, signed: bool| {
        m.and_then(|m| m.get(&(fi, h as i64)))
            .map(|(lo, hi)| {
                if signed {
                    format!(" [{:+.0}, {:+.0}]", scale * lo, scale * hi)
                } else {
                    format!(" [{:.0}, {:.0}]", scale * lo, scale * hi)
                }
            })
            .unwrap_or_default()
    };
    for h in [15.0, 30.0] {
        for (fi, (f, fl)) in FEATURES.iter().enumerate() {
            if let Some(c) = mean_in(rows, "ensemble", "tcfm", None, "coverage_80", f, Some(h)) {
                cover.push((format!("{fl} {h:.0} min {:.0} %{}", 100.0 * c, bracket(iv.map(|i| &i.coverage), fi, h, 100.0, false)), c));
            }
            if let (Some(t), Some((m, b))) = (mean_in(rows, "ensemble", "tcfm", None, "crps", f, Some(h)), best_baseline(rows, f, h)) {
                let p = 100.0 * (t - b) / b.abs().max(1e-12);
                crps.push((format!("{fl} {h:.0} min {p:+.0} %{}", bracket(iv.map(|i| &i.crps_gain), fi, h, 1.0, true)), p, fi, h, m));
            }
        }
    }
    if !cover.is_empty() {
        let cells: Vec<&str> = cover.iter().map(|(l, _)| l.as_str()).collect();
        let ok = cover.iter().all(|(_, c)| (0.75..=0.85).contains(c));
        let _ = writeln!(md, "- T-CFM's central 80 % band holds the truth for {} (goal 75–85 %: {}).", cells.join(", "), verdict(ok));
    }
    if !crps.is_empty() {
        let cells: Vec<&str> = crps.iter().map(|(l, ..)| l.as_str()).collect();
        let ok = crps.iter().all(|(_, p, ..)| *p <= -10.0);
        let _ = writeln!(
            md,
            "- T-CFM's CRPS against the best baseline of each cell: {} (goal 10 % better everywhere: {}).",
            cells.join(", "),
            verdict(ok)
        );
    }
    // Whether the weakest cell's number is every flight's or one flight's.
    let weakest = crps.iter().max_by(|a, b| a.1.total_cmp(&b.1));
    if let Some((_, p, fi, h, m)) = weakest {
        if let Some(c) = iv.and_then(|i| i.costliest.get(&(*fi, *h as i64))) {
            let _ = writeln!(
                md,
                "- Flight by flight, in the weakest of these cells ({} {h:.0} min, {p:+.0} % against {}), T-CFM's CRPS is the higher on {} of {} \
                 flights; without `{}` ({:.0} % of the windows), the flight whose removal helps T-CFM most, the cell would read {:+.0} %.",
                FEATURES[*fi].1,
                model_name(m),
                c.behind,
                c.flights,
                c.flight,
                100.0 * c.share,
                c.without
            );
        }
    }
    if let Some(iv) = iv.filter(|i| !i.coverage.is_empty()) {
        let _ = writeln!(
            md,
            "- In brackets: the 90 % interval of the same number when the {} test flights are drawn again with replacement ({} draws, \
             `evaluate.flight_bootstrap`): how far it could move on other flights of the same kind. The verdicts read the numbers themselves.",
            iv.flights, iv.draws
        );
    }
    md
}

/// The paper's question answered from the numbers: T-CFM's mean-of-K MAE against each
/// baseline at 15 and 30 min, and 1-step against many-step sampling.
pub fn findings(
    rows: &[MetricRow],
    per_flight: Option<&[(String, usize)]>,
    step_s: i64,
    iv: Option<&super::intervals::FlightIntervals>,
) -> String {
    let mut md = String::from("\n## Findings (computed from the tables below)\n\n");
    if let Some(p) = per_flight {
        md.push_str(&sample_finding(p));
    }
    md.push_str(&ade_finding(rows));
    if !rows.iter().any(|r| r.model == "tcfm") {
        md.push_str("No T-CFM results in this run.\n");
        return md;
    }
    let names = [
        ("constant_velocity", "constant velocity"),
        ("kalman_cv", "the CV Kalman filter"),
        ("flightbert", "the FlightBERT-style model"),
        ("ddpm", "DDPM"),
    ];
    for (model, label) in names {
        let mut wins = Vec::new();
        let mut losses = Vec::new();
        for h in [15.0, 30.0] {
            for (f, fl) in FEATURES {
                if let (Some(a), Some(b)) = (mean_of(rows, "tcfm", None, "mae", f, Some(h)), mean_of(rows, model, None, "mae", f, Some(h)))
                {
                    let item = (format!("{fl} {h:.0}"), 100.0 * (a - b) / b.abs().max(1e-12));
                    if a < b {
                        wins.push(item)
                    } else {
                        losses.push(item)
                    }
                }
            }
        }
        if wins.is_empty() && losses.is_empty() {
            continue;
        }
        let verdict = match (wins.is_empty(), losses.is_empty()) {
            (false, true) => "**beats** it on every feature at 15 and 30 min".to_string(),
            (true, _) => "**does not beat** it on any feature at 15 or 30 min".to_string(),
            (false, false) => format!(
                "beats it on {} of {}, **not** on {} min",
                wins.len(),
                wins.len() + losses.len(),
                losses.iter().map(|(l, _)| l.as_str()).collect::<Vec<_>>().join(", ")
            ),
        };
        let pcts: Vec<String> = wins.iter().chain(&losses).map(|(l, pct)| format!("{l} min {pct:+.0} %")).collect();
        let _ = writeln!(md, "- T-CFM against {label}: {verdict} (T-CFM's MAE relative to it: {}).", pcts.join("; "));
    }
    if let Some(line) = paper_average_finding(rows) {
        md.push_str(&line);
    }
    md.push_str(&goal_findings(rows, step_s, iv));
    for (model, label) in [("tcfm", "T-CFM"), ("ddpm", "DDPM")] {
        let v: Vec<f64> =
            rows.iter().filter(|r| r.model == model && r.metric == "implausible_share" && r.feature == "pos").map(|r| r.value).collect();
        if !v.is_empty() {
            let share = 100.0 * mean_std(&v).0;
            let verdict = if share < 1.0 { "under the 1 % target" } else { "**above** the 1 % target" };
            let _ = writeln!(
                md,
                "- {label}'s individual samples: {share:.2} % of their grid steps lie outside the training flights' envelope ({verdict})."
            );
        }
    }
    let study: Vec<i64> = {
        let mut v: Vec<i64> = rows.iter().filter(|r| r.model == "tcfm_steps_study").map(|r| r.sampling_steps).collect();
        v.sort();
        v.dedup();
        v
    };
    if let (Some(&lo), Some(&hi)) = (study.first(), study.last()) {
        if let (Some(a), Some(b)) = (
            mean_of(rows, "tcfm_steps_study", Some(lo), "ade_km", "pos", None),
            mean_of(rows, "tcfm_steps_study", Some(hi), "ade_km", "pos", None),
        ) {
            let _ = writeln!(
                md,
                "- {lo}-step T-CFM: ADE {a:.2} km against {b:.2} km with {hi} steps ({:+.1} %, steps study windows).",
                100.0 * (a - b) / b.max(1e-12)
            );
        }
    }
    md
}

/// Fewer scored flights than this, or one flight holding more than [`MAX_FLIGHT_SHARE`] of the
/// scored windows, and the Findings say the report cannot judge a model: windows of one flight
/// are not independent draws, so its numbers describe those flights, not the forecaster.
const MIN_JUDGED_FLIGHTS: usize = 10;
const MAX_FLIGHT_SHARE: f64 = 1.0 / 3.0;

/// The first finding: how many flights the scored windows come from, and how unevenly.
fn sample_finding(per_flight: &[(String, usize)]) -> String {
    let n: usize = per_flight.iter().map(|f| f.1).sum();
    let Some((top, top_n)) = per_flight.iter().max_by(|a, b| a.1.cmp(&b.1).then(b.0.cmp(&a.0))) else {
        return "- Scored: no windows.\n".into();
    };
    let mut counts: Vec<usize> = per_flight.iter().map(|f| f.1).collect();
    counts.sort_unstable();
    let share = *top_n as f64 / n.max(1) as f64;
    let mut md = format!(
        "- Scored: {n} windows of {} flights (windows per flight: median {}, most {top_n}, {:.0} % of them, from `{top}`).",
        per_flight.len(),
        counts[counts.len() / 2],
        100.0 * share
    );
    if per_flight.len() < MIN_JUDGED_FLIGHTS || share > MAX_FLIGHT_SHARE {
        let _ = write!(
            md,
            " **Too few flights to judge a model** (fewer than {MIN_JUDGED_FLIGHTS} flights, or one flight above {:.0} % of the windows): the comparisons below describe these flights, not how the models forecast other flying.",
            100.0 * MAX_FLIGHT_SHARE
        );
    }
    md.push('\n');
    md
}

/// Every model's ADE (mean of K) against constant velocity's; a model worse than constant
/// velocity is flagged (a baseline below it is broken or meets flying it cannot forecast).
fn ade_finding(rows: &[MetricRow]) -> String {
    let ade = |m: &str| mean_of(rows, m, None, "ade_km", "pos", None);
    let Some(cv) = ade("constant_velocity") else { return String::new() };
    let mut cells = Vec::new();
    let mut worse = Vec::new();
    for m in ["tcfm", "ddpm", "flightbert", "kalman_cv"] {
        let label = model_name(m);
        if let Some(a) = ade(m) {
            cells.push(format!("{label} {a:.1} km ({:+.0} %)", 100.0 * (a - cv) / cv.max(1e-12)));
            if a > cv {
                worse.push(label);
            }
        }
    }
    if cells.is_empty() {
        return String::new();
    }
    let flag = if worse.is_empty() {
        "every model is ahead of constant velocity".to_string()
    } else {
        format!("**worse than constant velocity: {}**", worse.join(", "))
    };
    format!("- ADE (mean of K) against constant velocity's {cv:.1} km: {}; {flag}.\n", cells.join(", "))
}

/// The scored windows per flight, from `evaluate/window_errors.parquet` (flight, windows);
/// None for an evaluation that did not write it.
fn windows_per_flight(metrics_dir: &Path) -> Result<Option<Vec<(String, usize)>>> {
    use arrow_array::{Int64Array, StringArray};
    let path = metrics_dir.join("window_errors.parquet");
    if !path.exists() {
        return Ok(None);
    }
    // Window ids are unique across the splits, so a window is counted once over the models.
    let mut per: BTreeMap<String, std::collections::BTreeSet<i64>> = BTreeMap::new();
    for b in crate::engine::parquet::read_batches(&path)? {
        let b = b?;
        let (f, w) = (
            crate::engine::parquet::column::<StringArray>(&b, "flight_id")?,
            crate::engine::parquet::column::<Int64Array>(&b, "window_id")?,
        );
        for i in 0..b.num_rows() {
            if let Some(set) = per.get_mut(f.value(i)) {
                set.insert(w.value(i));
            } else {
                per.insert(f.value(i).to_string(), [w.value(i)].into());
            }
        }
    }
    Ok(Some(per.into_iter().map(|(f, w)| (f, w.len())).collect()))
}

/// The paper's Table II (`../shared/reference/paper-tables.md`): per model, MAE then RMSE, each
/// lon, lat (deg) and alt (ft) at 0 / 15 / 30 min.
const TABLE_II: [(&str, [[f64; 9]; 2]); 2] = [
    (
        "FlightBERT",
        [
            [0.036, 0.127, 0.164, 0.024, 0.087, 0.102, 390.1, 1060.8, 1014.1],
            [0.057, 0.188, 0.267, 0.035, 0.122, 0.161, 509.9, 1430.6, 1375.1],
        ],
    ),
    (
        "T-CFM",
        [
            [0.010, 0.098, 0.130, 0.006, 0.067, 0.075, 145.3, 853.3, 782.6],
            [0.014, 0.160, 0.234, 0.009, 0.107, 0.141, 205.5, 1242.6, 1135.4],
        ],
    ),
];

/// The paper's Table II printed beside the same cells of this run, with what differs between
/// the two (data, split, horizons) and how T-CFM fares against FlightBERT-style in each.
fn table_ii(rows: &[MetricRow], step_s: i64, future: usize) -> String {
    let ours = [
        ("flightbert", "FlightBERT-style (ours)"),
        ("tcfm", "T-CFM (ours)"),
        ("constant_velocity", "constant velocity (ours)"),
        ("kalman_cv", "CV Kalman (ours)"),
    ];
    let cell = |m: &str, metric: &str, i: usize| -> Option<f64> {
        let (f, _) = FEATURES[i / 3];
        mean_of(rows, m, None, metric, f, Some([0.0, 15.0, 30.0][i % 3]))
    };
    let mut md = format!(
        "\n## The paper's Table II beside ours\n\nThe paper: one Cessna over two years, 474 trajectories, an 80/10/10 split, horizons 0 / 15 / 30 min. \
         Ours: the part of that aircraft's data its authors committed (36 segments of one month), their `segments.csv` train/test split, the quick profile; {}. \
         So the rows are the same aircraft and task, not the same test set, and a difference of a few percent is not a disagreement. Mean of K, lon/lat in degrees, altitude in feet.\n",
        horizon_text(step_s, future)
    );
    for (k, metric) in ["mae", "rmse"].iter().enumerate() {
        let up = metric.to_uppercase();
        let _ = writeln!(
            md,
            "\n| model | lon {up} 0 | 15 | 30 | lat {up} 0 | 15 | 30 | alt {up} 0 | 15 | 30 |\n|---|---|---|---|---|---|---|---|---|---|"
        );
        let fmt = |i: usize, v: f64| if i >= 6 { format!("{v:.1}") } else { format!("{v:.3}") };
        for (name, t) in TABLE_II {
            let c: Vec<String> = (0..9).map(|i| fmt(i, t[k][i])).collect();
            let _ = writeln!(md, "| {name} (paper) | {} |", c.join(" | "));
        }
        for (m, label) in ours {
            let c: Vec<String> = (0..9).map(|i| cell(m, metric, i).map(|v| fmt(i, v)).unwrap_or_else(|| "–".into())).collect();
            if c.iter().any(|x| x != "–") {
                let _ = writeln!(md, "| {label} | {} |", c.join(" | "));
            }
        }
    }
    // T-CFM against FlightBERT-style cell by cell, as the paper claims it.
    let gains: Vec<f64> = gains_over_flightbert(rows, "tcfm").into_iter().map(|(_, g)| g).collect();
    if !gains.is_empty() {
        let (better, cells, mean) = table_ii_gains();
        let _ = writeln!(
            md,
            "\nT-CFM better than FlightBERT-style on {} of {} cells here, {:.1} % on average (the paper: {better} of {cells}, {:.1} %).",
            gains.iter().filter(|g| **g > 0.0).count(),
            gains.len(),
            100.0 * gains.iter().sum::<f64>() / gains.len() as f64,
            100.0 * mean
        );
    }
    md
}

/// 1 − model / FlightBERT-style per MAE and RMSE cell (lon/lat/alt at 0/15/30 min, mean of K),
/// each with its label: the paper's Table II comparison, cells absent from `rows` left out.
fn gains_over_flightbert(rows: &[MetricRow], model: &str) -> Vec<(String, f64)> {
    let mut v = Vec::new();
    for metric in ["mae", "rmse"] {
        for (f, fl) in FEATURES {
            for h in [0.0, 15.0, 30.0] {
                if let (Some(a), Some(b)) =
                    (mean_of(rows, model, None, metric, f, Some(h)), mean_of(rows, "flightbert", None, metric, f, Some(h)))
                {
                    v.push((format!("{fl} {} {h:.0} min", metric.to_uppercase()), 1.0 - a / b.abs().max(1e-12)));
                }
            }
        }
    }
    v
}

/// The same comparison in the paper's own Table II: (cells where T-CFM is better, cells, mean
/// gain), from [`TABLE_II`] (18 of 18, 35.4 %).
fn table_ii_gains() -> (usize, usize, f64) {
    let [(_, fb), (_, t)] = TABLE_II;
    let g: Vec<f64> = (0..2).flat_map(|k| (0..9).map(move |i| 1.0 - t[k][i] / fb[k][i])).collect();
    (g.iter().filter(|x| **x > 0.0).count(), g.len(), g.iter().sum::<f64>() / g.len() as f64)
}

/// The forecast features of the findings: metric-row name and label.
const FEATURES: [(&str, &str); 3] = [("lon", "lon"), ("lat", "lat"), ("alt_ft", "alt")];

/// The paper's average against the FlightBERT-style model, 1 − model / FlightBERT-style over
/// every MAE and RMSE cell (lon/lat/alt at 0/15/30 min, mean of K), for T-CFM (and DDPM beside
/// it), with T-CFM's three weakest cells; None without both models.
fn paper_average_finding(rows: &[MetricRow]) -> Option<String> {
    let cells = |model: &str| gains_over_flightbert(rows, model);
    let avg = |c: &[(String, f64)]| c.iter().map(|(_, x)| x).sum::<f64>() / c.len() as f64;
    let mut t = cells("tcfm");
    if t.is_empty() {
        return None;
    }
    let a = avg(&t);
    let d = cells("ddpm");
    let ddpm = if d.is_empty() { String::new() } else { format!("; DDPM {:.1} %", 100.0 * avg(&d)) };
    t.sort_by(|x, y| x.1.total_cmp(&y.1));
    // Worded, not signed: the line before prints T-CFM's relative error, where + means worse.
    let weakest: Vec<String> =
        t.iter().take(3).map(|(l, x)| format!("{l} {:.0} % {}", 100.0 * x.abs(), if *x < 0.0 { "worse" } else { "better" })).collect();
    Some(format!(
        "- T-CFM against the FlightBERT-style model on the paper's average (1 − T-CFM / FlightBERT-style over the {} MAE and RMSE cells, lon/lat/alt at 0/15/30 min, mean of K): {:.1} % {} (the paper's Table II: {:.1} % better on its data{ddpm}); its weakest cells: {}. The paper's metric, not a goal here: a mean over samples rewards a collapsed sampler, so the goals below judge the forecaster by CRPS and coverage.\n",
        t.len(),
        100.0 * a.abs(),
        if a >= 0.0 { "better" } else { "worse" },
        100.0 * table_ii_gains().2,
        weakest.join(", ")
    ))
}

/// What the train stage did, as " (trained: T-CFM 8800, DDPM 7600 steps; FlightBERT-style: the
/// weights of step 300 of up to 4000)"; empty when the models were not trained here.
fn trained_text(steps: &BTreeMap<String, u64>, flightbert_cap: usize) -> String {
    let (Some(t), Some(d)) = (steps.get("tcfm_steps"), steps.get("ddpm_steps")) else { return String::new() };
    let fb = steps
        .get("flightbert_steps")
        .map(|f| format!("; FlightBERT-style: the weights of step {f} of up to {flightbert_cap}"))
        .unwrap_or_default();
    format!(" (trained: T-CFM {t}, DDPM {d} steps{fb})")
}

/// What the seeds' spread holds: with `models.replicas` > 1, the trainings' as well as the draws'.
fn replicas_text(counts: &BTreeMap<String, u64>, seeds: u64) -> String {
    match counts.get("replicas").copied().unwrap_or(1) {
        0 | 1 => "; the learnt models were trained once, so that spread is the sampling's alone".into(),
        n => format!(
            "; every learnt model (FlightBERT-style too) was trained {n} times (training seeds moved by 0–{}) and evaluation seed s samples training s mod {n}, \
             so that spread holds the trainings' as well as the draws' (the steps trained below are the first training's){}",
            n - 1,
            if seeds % n != 0 { format!("; {seeds} seeds over {n} trainings weigh them unevenly") } else { String::new() }
        ),
    }
}

/// The report's title and the paragraphs before its findings: what was scored, the models and
/// their training, adopted models, the split file.
fn opening(
    cfg: &ForecastConfig,
    meta: &serde_json::Value,
    rows: &[MetricRow],
    run_id: &str,
    trained_steps: &BTreeMap<String, u64>,
    adopted: Option<&crate::domains::forecast::stages::train::Adopted>,
) -> String {
    let counts: BTreeMap<String, serde_json::Value> = serde_json::from_value(meta["counts"].clone()).unwrap_or_default();
    let scored: Option<u64> = match cfg.evaluate.split {
        crate::domains::forecast::config::EvalSplit::All => Some(counts.values().filter_map(|c| c["windows"].as_u64()).sum()),
        one => counts.get(one.name()).and_then(|c| c["windows"].as_u64()),
    };
    let mut md = String::new();
    let _ = writeln!(md, "# Forecast report `{run_id}`: OpenSky {}\n", data_label(&cfg.run));
    let _ = writeln!(
        md,
        "{} split: {} windows (history {} × {} s, future {} steps); every model is scored on {}. Errors un-normalised: lon/lat in degrees, altitude in feet; \
         horizons {} (index 0 is the first forecast step, one grid step after the last history point). \
         Each cell: mean ± std over {} seeds{}.\n",
        match cfg.evaluate.split {
            crate::domains::forecast::config::EvalSplit::Test => "Test",
            crate::domains::forecast::config::EvalSplit::Val => "Validation (evaluate.split = \"val\": for judging model choices, not a result)",
            crate::domains::forecast::config::EvalSplit::All => "Every",
        },
        scored.map(|n| n.to_string()).unwrap_or_default(),
        cfg.window.history,
        cfg.resample.step_s,
        cfg.window.future,
        rows.first()
            .map(|_| match scored {
                // Fewer windows than `eval_windows`: every one of them is scored.
                Some(n) if cfg.models.eval_windows == 0 || n <= cfg.models.eval_windows as u64 => "all of them".to_string(),
                _ => format!("the same {} of them (evenly spaced)", cfg.models.eval_windows),
            })
            .unwrap_or_else(|| "none of them".into()),
        horizon_text(cfg.resample.step_s, cfg.window.future),
        cfg.evaluate.seeds,
        replicas_text(trained_steps, cfg.evaluate.seeds)
    );
    let _ = writeln!(
        md,
        "Models: constant velocity, constant-velocity Kalman, a FlightBERT-style transformer, and T-CFM and DDPM on the same U-Net ({} profile: U-Net dim {}, up to {} training steps each{}, \
         target {}{}; T-CFM with {} Euler steps, DDPM (T = {}) with {} sampling steps; K = {} samples; {} windows of the {} split).\n",
        crate::engine::util::serde_name(&cfg.models.profile), cfg.models.unet.dim, cfg.models.train.steps, trained_text(trained_steps, cfg.models.flightbert.steps), crate::engine::util::serde_name(&cfg.models.target),
        match cfg.models.augment {
            crate::domains::forecast::data::Augment::None => String::new(),
            crate::domains::forecast::data::Augment::Rotations => format!("; the learnt models trained on the train windows and {} turned and mirrored copies of each", cfg.models.augment_copies),
            crate::domains::forecast::data::Augment::RotationsAndSpeeds => format!(
                "; the learnt models trained on the train windows and {} turned and mirrored copies of each, flown at up to {}× or 1/{}× the speed",
                cfg.models.augment_copies, cfg.models.augment_speed_max, cfg.models.augment_speed_max
            ),
        },
        cfg.models.sampling_steps, cfg.models.ddpm_timesteps, cfg.models.ddpm_sampling_steps, cfg.evaluate.k, cfg.models.eval_windows, cfg.evaluate.split.name()
    );
    if let Some(a) = adopted {
        let steps: Vec<String> = a.steps.iter().map(|(m, n)| format!("{m} {n}")).collect();
        let _ = writeln!(
            md,
            "Models not trained here: they are those of `{}` (trained on store `{}`, optimiser steps {}), scored on every window of this store, \
             with their own normalisation and the plausibility envelope of their own training flights. The training-step count above is this config's, not theirs.\n",
            a.source.display(),
            &a.source_store_fingerprint[..12.min(a.source_store_fingerprint.len())],
            steps.join(", ")
        );
    }
    if let Some(f) = &cfg.window.split_file {
        let _ = writeln!(
            md,
            "Split: the committed split file `{}` (sha256 `{}`), not the seeded split by flight; its spans are the flights. \
             For the T-CFM authors' n202ga data this is their train/test split (`report.paper_table = \"table_ii\"` prints the paper's Table II beside ours){}.\n",
            f.display(),
            crate::engine::util::sha256_file(f).map(|h| h[..12].to_string()).unwrap_or_else(|_| "unreadable".into()),
            if cfg.window.split_file_val > 0.0 {
                format!(
                    "; {:.0} % of its train spans (a seeded hash, `window.split_file_val`) are held out as validation flights, so the models train on fewer",
                    100.0 * cfg.window.split_file_val
                )
            } else {
                String::new()
            }
        );
    }
    md
}

#[allow(clippy::too_many_arguments)]
pub fn run(
    metrics_dir: &Path,
    window_dir: &Path,
    cfg: &ForecastConfig,
    trained_steps: &BTreeMap<String, u64>,
    store_fingerprint: &str,
    fingerprint: &str,
    reports_dir: Option<&Path>,
    out_dir: &Path,
) -> Result<StageSummary> {
    let t0 = std::time::Instant::now();
    let mut s = StageSummary::new("report");
    let text = std::fs::read_to_string(metrics_dir.join("metrics.json")).context("reading metrics.json")?;
    let rows: Vec<MetricRow> = serde_json::from_str(&text).context("parsing metrics.json")?;
    s.rows_in = rows.len() as u64;
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(window_dir.join("metadata.json")).context("reading window metadata")?)?;
    let run_id = run_id(fingerprint);
    let prov = Provenance {
        run_id: run_id.clone(),
        created_at: crate::engine::util::now_iso(),
        commit: git_commit(),
        store_fingerprint: store_fingerprint.to_string(),
        windows: meta["counts"].clone(),
        seeds: cfg.evaluate.seeds,
        split_seed: cfg.window.seed,
        config: cfg.clone(),
    };
    let adopted: Option<crate::domains::forecast::stages::train::Adopted> =
        crate::engine::util::read_json_if_present(&metrics_dir.join("adopted.json"))?;
    let mut md = opening(cfg, &meta, &rows, &run_id, trained_steps, adopted.as_ref());
    let main: Vec<MetricRow> = rows.iter().filter(|r| !r.model.ends_with("_steps_study")).cloned().collect();
    let iv = goal_intervals(&rows, metrics_dir, cfg)?;
    md.push_str(&findings(&rows, windows_per_flight(metrics_dir)?.as_deref(), cfg.resample.step_s, iv.as_ref()));
    if cfg.report.paper_table == crate::domains::forecast::config::PaperTable::TableII {
        md.push_str(&table_ii(&main, cfg.resample.step_s, cfg.window.future));
    }
    md.push_str(&tables(&main));
    let plaus: Option<crate::domains::forecast::stages::evaluate::Plausibility> =
        crate::engine::util::read_json_if_present(&metrics_dir.join("plausibility.json"))?;
    md.push_str(&distribution_table(&main, plaus.as_ref()));
    md.push_str(&calibration_table(&main));
    md.push_str(&steps_table(&rows, metrics_dir, cfg.evaluate.split));
    let _ = writeln!(
        md,
        "\n## Provenance\n\n- commit: `{}`\n- store fingerprint: `{}`\n- split seed: {}; evaluation seeds: 0..{}\n- windows: {}\n- config: see `provenance.json`\n",
        prov.commit.as_deref().unwrap_or("unknown"),
        store_fingerprint,
        cfg.window.seed,
        cfg.evaluate.seeds,
        meta["counts"]
    );
    let body = super::html::charts(metrics_dir, &rows, cfg.resample.step_s)?;
    // The charts follow the findings, ahead of the tables they summarise.
    write_report(out_dir, metrics_dir, "Forecast report", &md, &body, Some("### "), &prov, reports_dir, &run_id)?;
    s.rows_out = rows.len() as u64;
    s.seconds = t0.elapsed().as_secs_f64();
    Ok(s)
}

/// "0/15/30 min are future indices 0, 29 and 59 (30 s, 15 min and 30 min ahead)" for the grid.
pub fn horizon_text(step_s: i64, future: usize) -> String {
    let h = crate::domains::forecast::metrics::horizons(step_s, future);
    let labels: Vec<String> = h.iter().map(|(_, m)| format!("{m:.0}")).collect();
    let idx: Vec<String> = h.iter().map(|(i, _)| i.to_string()).collect();
    let ahead: Vec<String> = h.iter().map(|(i, _)| ahead((*i as i64 + 1) * step_s)).collect();
    format!("{} min are future indices {} ({} ahead)", labels.join("/"), idx.join(", "), ahead.join(", "))
}

/// A lead time as the report writes it: "30 s", "1 min", "15 min".
fn ahead(s: i64) -> String {
    if s < 60 {
        format!("{s} s")
    } else {
        format!("{} min", s as f64 / 60.0)
    }
}

/// What data a report is about, for its title: the store or the inputs, each by its last two
/// path components (`opensky/savan`), as the config names them.
fn data_label(run: &crate::domains::forecast::config::RunConfig) -> String {
    let short = |p: &Path| {
        let parts: Vec<String> = p
            .components()
            .filter_map(|c| if let std::path::Component::Normal(s) = c { Some(s.to_string_lossy().into_owned()) } else { None })
            .collect();
        parts[parts.len().saturating_sub(2)..].join("/")
    };
    match &run.store {
        Some(store) => format!("store {}", short(store)),
        None => run.input.iter().map(|p| short(p)).collect::<Vec<_>>().join(", "),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(model: &str, steps: i64, seed: u64, metric: &str, feature: &str, horizon: f64, value: f64) -> MetricRow {
        MetricRow {
            keys: Default::default(),
            model: model.into(),
            sampling_steps: steps,
            seed,
            aggregate: "mean_of_k".into(),
            k: 10,
            metric: metric.into(),
            feature: feature.into(),
            horizon_min: horizon,
            value,
        }
    }

    #[test]
    fn findings_state_wins_and_losses_from_the_numbers() {
        let mut rows = Vec::new();
        for seed in 0..2 {
            for h in [0.0, 15.0, 30.0] {
                for f in ["lon", "lat", "alt_ft"] {
                    // T-CFM: better than CV everywhere; better than FlightBERT except altitude.
                    let t = if f == "alt_ft" { 700.0 } else { 0.2 } * (1.0 + h / 30.0) + seed as f64 * 0.001;
                    rows.push(row("tcfm", 10, seed, "mae", f, h, t));
                    rows.push(row("constant_velocity", 0, seed, "mae", f, h, t * 2.0));
                    rows.push(row("flightbert", 0, seed, "mae", f, h, if f == "alt_ft" { t * 0.8 } else { t * 1.25 }));
                }
            }
            rows.push(row("tcfm_steps_study", 1, seed, "ade_km", "pos", f64::NAN, 21.0));
            rows.push(row("tcfm_steps_study", 100, seed, "ade_km", "pos", f64::NAN, 20.0));
        }
        for (f, cv) in [("lon", 0.01), ("lat", 0.02), ("alt_ft", 50.0)] {
            // Step 0 (horizon 0) above: CV at 2×; CRPS and coverage at 15 and 30 min.
            for h in [15.0, 30.0] {
                let mut c = row("tcfm", 10, 0, "crps", f, h, 0.5 * cv);
                c.aggregate = "ensemble".into();
                let mut b = row("flightbert", 0, 0, "crps", f, h, if f == "alt_ft" { 0.52 * cv } else { cv });
                b.aggregate = "ensemble".into();
                let mut cov = row("tcfm", 10, 0, "coverage_80", f, h, if f == "lat" { 0.6 } else { 0.8 });
                cov.aggregate = "ensemble".into();
                rows.extend([c, b, cov]);
            }
        }
        for seed in 0..2 {
            // ADE: FlightBERT-style behind constant velocity, T-CFM ahead.
            for (m, v) in [("tcfm", 20.0), ("constant_velocity", 40.0), ("flightbert", 50.0)] {
                rows.push(row(m, if m == "tcfm" { 10 } else { 0 }, seed, "ade_km", "pos", 30.0, v));
            }
        }
        // Two flights, one with 96 of the 100 windows: the report cannot judge.
        let few = [("a".to_string(), 96), ("b".to_string(), 4)];
        let md = findings(&rows, Some(&few), 30, None);
        let line = |who: &str| md.lines().find(|l| l.contains(who)).unwrap_or_else(|| panic!("no line for {who}:\n{md}")).to_string();
        assert!(md.lines().nth(3).unwrap().starts_with("- Scored: 100 windows of 2 flights"), "the sample comes first:\n{md}");
        let scored = line("- Scored:");
        assert!(scored.contains("most 96, 96 % of them, from `a`") && scored.contains("**Too few flights to judge a model**"), "{scored}");
        let ade = line("- ADE (mean of K)");
        assert!(
            ade.contains("constant velocity's 40.0 km")
                && ade.contains("T-CFM 20.0 km (-50 %)")
                && ade.contains("**worse than constant velocity: FlightBERT-style**"),
            "{ade}"
        );
        // Fifteen flights of 10 windows each: judged, no flag.
        let many: Vec<(String, usize)> = (0..15).map(|i| (format!("f{i}"), 10)).collect();
        let md_many = findings(&rows, Some(&many), 60, None);
        assert!(md_many.contains("150 windows of 15 flights (windows per flight: median 10") && !md_many.contains("Too few"), "{md_many}");
        assert!(
            md.contains("First step (30 s ahead)") && md_many.contains("First step (1 min ahead)"),
            "the first step is one grid step ahead"
        );
        assert!(line("First step").contains("lon 0.50×") && line("First step").contains("(goal within 1.1×: met)"), "{md}");
        let band = line("80 % band");
        assert!(band.contains("lat 15 min 60 %") && band.contains("**not met**"), "{band}");
        let crps = line("CRPS against the best baseline");
        assert!(crps.contains("lon 15 min -50 %") && crps.contains("alt 30 min -4 %") && crps.contains("**not met**"), "{crps}");
        assert!(!md.contains("Flight by flight"), "no per-window scores, no flights named");
        // With the flights' scores, the weakest cell (the altitude, −4 %) names the flight it rests on.
        let cost = super::super::intervals::FlightCost { behind: 1, flights: 4, flight: "d".into(), share: 0.4, without: -48.0 };
        let iv = super::super::intervals::FlightIntervals {
            flights: 4,
            draws: 10,
            coverage: Default::default(),
            crps_gain: Default::default(),
            costliest: [((2, 30), cost)].into_iter().collect(),
        };
        let md_iv = findings(&rows, Some(&many), 30, Some(&iv));
        let by = md_iv.lines().find(|l| l.starts_with("- Flight by flight")).unwrap_or_else(|| panic!("{md_iv}"));
        assert!(
            by.contains("(alt 30 min, -4 % against FlightBERT-style)")
                && by.contains("the higher on 1 of 4 flights")
                && by.contains("without `d` (40 % of the windows)")
                && by.ends_with("would read -48 %."),
            "{by}"
        );
        assert!(line("T-CFM against constant velocity").contains("**beats** it on every feature"), "{md}");
        let fb = line("T-CFM against the FlightBERT-style model:");
        assert!(
            fb.contains("beats it on 4 of 6") && fb.contains("**not** on alt 15, alt 30 min") && fb.contains("alt 15 min +25 %"),
            "{fb}"
        );
        assert!(!md.contains("Kalman"), "absent baselines are not judged");
        assert!(line("1-step").contains("+5.0 %"), "{md}");
        // 6 position cells 20 % better, 3 altitude cells 25 % worse: (1.2 − 0.75) / 9 = 5 %.
        let avg = line("paper's average");
        assert!(
            avg.contains("over the 9 MAE and RMSE cells")
                && avg.contains(": 5.0 % better (the paper's Table II: 35.4 %")
                && !avg.contains("not met")
                && avg.contains("alt MAE 0 min 25 % worse"),
            "{avg}"
        );
        // Table II: the paper's rows, ours beside them, and the cell count as the paper claims it.
        let t2 = table_ii(&rows, 60, 60);
        assert!(t2.contains("| T-CFM (paper) | 0.010 | 0.098 | 0.130 | 0.006 | 0.067 | 0.075 | 145.3 | 853.3 | 782.6 |"), "{t2}");
        assert!(t2.contains("| T-CFM (ours) | 0.20") && t2.contains("| FlightBERT-style (ours) | 0.25"), "{t2}");
        assert!(
            t2.contains("T-CFM better than FlightBERT-style on 6 of 9 cells here")
                && t2.contains("0/15/30 min are future indices 0, 14, 29"),
            "{t2}"
        );
        assert!(t2.contains("(the paper: 18 of 18, 35.4 %)"), "the paper's figures follow from its table: {t2}");
        assert!(!md.contains("more sparsely than the grid"), "no windows scored apart, no line: {md}");
    }

    /// A store reporting more sparsely than the grid: the first step's line is followed by the
    /// same ratio on the windows that end on a report, with the share of the others.
    #[test]
    fn the_first_step_on_windows_ending_on_a_report_follows_the_first_step() {
        let mut rows = Vec::new();
        for (f, cv, t, cv_rep, t_rep) in
            [("lon", 0.001, 0.004, 0.002, 0.0021), ("lat", 0.001, 0.002, 0.002, 0.00218), ("alt_ft", 50.0, 54.0, 60.0, 63.0)]
        {
            rows.push(row("constant_velocity", 0, 0, "mae", f, 0.0, cv));
            rows.push(row("tcfm", 10, 0, "mae", f, 0.0, t));
            rows.push(row("constant_velocity", 0, 0, "mae_last_reported", f, 0.0, cv_rep));
            rows.push(row("tcfm", 10, 0, "mae_last_reported", f, 0.0, t_rep));
        }
        rows.push(row("constant_velocity", 0, 0, "last_reported_share", "pos", 0.0, 0.48));
        let md = goal_findings(&rows, 30, None);
        let lines: Vec<&str> = md.lines().collect();
        assert!(lines[0].contains("lon 4.00×") && lines[0].contains("**not met**"), "{md}");
        assert!(
            lines[1].starts_with("  - 52 % of the scored windows end their history on a point interpolated")
                && lines[1].contains("On the other 48 %")
                && lines[1].contains("lon 1.05×, lat 1.09×, alt 1.05× (goal within 1.1×: met)"),
            "{md}"
        );
    }
}
