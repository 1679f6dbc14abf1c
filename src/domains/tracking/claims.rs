//! The report's reading of the paper: its Table I beside ours, the ablation table (our
//! departures from the published models, one at a time) and "The paper's claims, checked",
//! each claim with our measurement and a verdict computed from the metric rows.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use super::ablation::{Departure, Variant};
use super::dataset::Dataset;
use super::evaluate::HORIZONS;
use crate::engine::metrics::{mean_std, MetricRow};
use crate::engine::models::Generative;

/// The paper's Table I (ADE, mean over samples, fraction of the map side, at 0/30/60/90/120 min;
/// `../shared/reference/paper-tables.md`).
pub const PAPER_TABLE_I: [(Dataset, &str, [f64; 5]); 15] = [
    (Dataset::Low, "Particle Filter", [0.120, 0.148, 0.161, 0.171, 0.183]),
    (Dataset::Low, "VRNN", [0.106, 0.093, 0.119, 0.146, 0.177]),
    (Dataset::Low, "GrAMMI", [0.060, 0.080, 0.110, 0.154, 0.163]),
    (Dataset::Low, "CADENCE", [0.057, 0.077, 0.100, 0.127, 0.154]),
    (Dataset::Low, "T-CFM", [0.055, 0.076, 0.101, 0.128, 0.153]),
    (Dataset::Medium, "Particle Filter", [0.099, 0.129, 0.141, 0.152, 0.163]),
    (Dataset::Medium, "VRNN", [0.172, 0.086, 0.110, 0.144, 0.167]),
    (Dataset::Medium, "GrAMMI", [0.049, 0.077, 0.110, 0.146, 0.167]),
    (Dataset::Medium, "CADENCE", [0.046, 0.076, 0.103, 0.129, 0.153]),
    (Dataset::Medium, "T-CFM", [0.030, 0.058, 0.088, 0.118, 0.146]),
    (Dataset::High, "Particle Filter", [0.041, 0.084, 0.102, 0.119, 0.133]),
    (Dataset::High, "VRNN", [0.105, 0.059, 0.100, 0.117, 0.145]),
    (Dataset::High, "GrAMMI", [0.015, 0.056, 0.092, 0.122, 0.162]),
    (Dataset::High, "CADENCE", [0.017, 0.054, 0.078, 0.099, 0.118]),
    (Dataset::High, "T-CFM", [0.018, 0.044, 0.067, 0.089, 0.110]),
];

/// The claims' percentages as the paper states them (T-CFM against CADENCE).
const CLAIMED_GAIN: [(Dataset, f64); 2] = [(Dataset::Medium, 17.0), (Dataset::High, 12.0)];

fn paper(d: Dataset, model: &str) -> Option<[f64; 5]> {
    PAPER_TABLE_I.iter().find(|(pd, m, _)| *pd == d && *m == model).map(|(_, _, v)| *v)
}

/// Mean over the horizons of the per-horizon ADE reduction of `a` against `b`, in percent (the
/// rule by which the paper's Table I gives its 17 % on Medium).
fn gain(a: &[f64], b: &[f64]) -> f64 {
    100.0 * a.iter().zip(b).map(|(x, y)| 1.0 - x / y).sum::<f64>() / a.len().max(1) as f64
}

/// A model's main-table ADE of aggregate `agg` (`mean_of_k`, the paper's, or `sample_mean`) per
/// seed: seed → the five horizons' values (complete only).
fn by_seed(rows: &[MetricRow], d: Dataset, model: &str, agg: &str) -> BTreeMap<u64, Vec<f64>> {
    let mut m: BTreeMap<u64, Vec<Option<f64>>> = BTreeMap::new();
    for r in rows.iter().filter(|r| r.key("dataset") == d.name() && r.model == model && r.aggregate == agg && r.metric == "ade") {
        if let Some(i) = HORIZONS.iter().position(|&(_, h)| h == r.horizon_min) {
            m.entry(r.seed).or_insert_with(|| vec![None; HORIZONS.len()])[i] = Some(r.value);
        }
    }
    m.into_iter().filter_map(|(s, v)| v.into_iter().collect::<Option<Vec<f64>>>().map(|v| (s, v))).collect()
}

/// `a`'s gain on `b` per shared seed: (mean, std over seeds), none without a shared seed.
fn seed_gain(rows: &[MetricRow], d: Dataset, a: &str, b: &str) -> Option<(f64, f64)> {
    let (x, y) = (by_seed(rows, d, a, "mean_of_k"), by_seed(rows, d, b, "mean_of_k"));
    let g: Vec<f64> = x.iter().filter_map(|(s, v)| y.get(s).map(|w| gain(v, w))).collect();
    (!g.is_empty()).then(|| mean_std(&g))
}

/// Horizons at which `a` is not ahead of `b` in ADE of aggregate `agg` by more than two seed std
/// of their per-seed difference (their labels in minutes); none when either has no rows.
pub(super) fn not_clearly_ahead(rows: &[MetricRow], d: Dataset, a: &str, b: &str, agg: &str) -> Option<Vec<f64>> {
    let (x, y) = (by_seed(rows, d, a, agg), by_seed(rows, d, b, agg));
    if x.is_empty() || y.is_empty() {
        return None;
    }
    Some(
        HORIZONS
            .iter()
            .enumerate()
            .filter(|&(i, _)| {
                let diff: Vec<f64> = x.iter().filter_map(|(s, v)| y.get(s).map(|w| w[i] - v[i])).collect();
                let (m, sd) = mean_std(&diff);
                !(m > 0.0 && m > 2.0 * sd)
            })
            .map(|(_, &(_, h))| h)
            .collect(),
    )
}

/// The paper's Table I beside ours (each dataset: the paper's rows, then ours, main table).
pub fn paper_table(rows: &[MetricRow], datasets: &[Dataset]) -> String {
    let mut md = String::from(
        "## The paper's Table I beside ours (ADE, mean of K, fraction of the map side)\n\n| dataset | source | model | 0 min | 30 min | 60 min | 90 min | 120 min |\n|---|---|---|---|---|---|---|---|\n",
    );
    for &d in datasets {
        for (_, m, v) in PAPER_TABLE_I.iter().filter(|(pd, _, _)| *pd == d) {
            let _ = writeln!(md, "| {} | paper | {m} | {} |", d.name(), v.map(|x| format!("{x:.3}")).join(" | "));
        }
        for m in ["particle_filter", "cadence_ref", "tcfm_ref", "ddpm", "tcfm"] {
            let s = by_seed(rows, d, m, "mean_of_k");
            if s.is_empty() {
                continue;
            }
            let cells: Vec<String> = (0..HORIZONS.len())
                .map(|i| {
                    let (mu, sd) = mean_std(&s.values().map(|v| v[i]).collect::<Vec<_>>());
                    format!("{mu:.3} ± {sd:.3}")
                })
                .collect();
            let _ = writeln!(md, "| {} | ours | {m} | {} |", d.name(), cells.join(" | "));
        }
    }
    md.push_str(
        "\nWhat differs: the paper's datasets are GrAMMI's, simulated by the authors' Python environment (detection rates 12.9 / 44.0 / 63.1 %); ours are simulated in \
         Rust from the same rules, each dataset's detection ranges scaled to GrAMMI's rates by default (`simulate.detection_ranges`; the rates are in the table \
         above). The paper trains for 500,000 steps at dim 32 with three models per method; here at this profile's budget `tcfm` and `ddpm` are trained \
         `models.replicas` times (3 in quick and standard; evaluation seed s samples training s mod replicas, so their ± holds a retraining's spread) and the \
         published models once (their ± is the draws' only). `cadence_ref` and `tcfm_ref` are the published models \
         (the reference's GaussianDiffusion and CFM: absolute target, no start pin, the token [Δt, x, y], T-CFM predicting the velocity); `ddpm` and `tcfm` \
         carry our departures (the ablation below).\n\n",
    );
    md
}

fn step_counts(rows: &[MetricRow], d: Dataset) -> Vec<i64> {
    let mut n: Vec<i64> =
        rows.iter().filter(|r| r.key("dataset") == d.name() && r.aggregate == "ablation_mean_of_k").map(|r| r.sampling_steps).collect();
    n.sort_unstable();
    n.dedup();
    n
}

fn ablation_value(rows: &[MetricRow], d: Dataset, model: &str, agg: &str, n: i64, h: f64) -> Option<f64> {
    rows.iter()
        .find(|r| r.key("dataset") == d.name() && r.model == model && r.aggregate == agg && r.sampling_steps == n && r.horizon_min == h)
        .map(|r| r.value)
}

fn ablation_mean(rows: &[MetricRow], d: Dataset, model: &str, n: i64) -> Option<f64> {
    let v: Option<Vec<f64>> = HORIZONS.iter().map(|&(_, h)| ablation_value(rows, d, model, "ablation_mean_of_k", n, h)).collect();
    v.map(|v| v.iter().sum::<f64>() / v.len() as f64)
}

/// The rows of one family's ablation: (model name, what it is).
fn family_rows(m: Generative, ours: &[Departure]) -> Vec<(String, String)> {
    let mut v: Vec<(String, String)> = Variant::all()
        .filter(|v| v.models().contains(&m))
        .map(|v| (v.model_name(m), v.0.map_or("the published model".to_string(), |d| format!("+ {}", d.name()))))
        .collect();
    let all: Vec<&str> = ours.iter().copied().filter(|d| d.applies_to(m)).map(Departure::name).collect();
    v.push((m.name().to_string(), format!("ours: + {}", all.join(", "))));
    v
}

/// Per ablation dataset and family: the reference, each departure alone, ours; at each step
/// count the mean ADE over the horizons and the change against the reference at 0, 60 and
/// 120 min, paired by window and averaged per episode first, ± its standard error over
/// episodes (bold: more than two standard errors from 0).
pub fn ablation_table(rows: &[MetricRow], datasets: &[Dataset], ours: &[Departure]) -> String {
    let ds: Vec<Dataset> = datasets.iter().copied().filter(|&d| !step_counts(rows, d).is_empty()).collect();
    if ds.is_empty() {
        return String::new();
    }
    let k = rows.iter().find(|r| r.aggregate == "ablation_mean_of_k").map_or(0, |r| r.k);
    let mut md = format!(
        "## Ablation: the published models, our departures one at a time (evaluation seed 0, K = {k}, the main table's test windows)\n\n\
         Each row is trained on the same windows with the same network and budget. Δ: change of the ADE against the published model of its family at that \
         horizon (negative: better), paired by window, averaged per episode first, ± its standard error over the test episodes; **bold** when more than \
         two standard errors from 0. `data_prediction` is T-CFM's alone: the reference's diffusion model already predicts x0.\n\n"
    );
    for d in ds {
        let ns = step_counts(rows, d);
        let _ = write!(md, "| {} | variant |", d.name());
        for n in &ns {
            let _ = write!(md, " N = {n}: mean ADE | Δ 0 min | Δ 60 min | Δ 120 min |");
        }
        md.push_str("\n|---|---|");
        md.push_str(&"---|---|---|---|".repeat(ns.len()));
        md.push('\n');
        for m in Generative::ALL {
            for (name, what) in family_rows(m, ours) {
                let _ = write!(md, "| `{name}` | {what} |");
                for &n in &ns {
                    let _ = write!(md, " {} |", ablation_mean(rows, d, &name, n).map_or("–".into(), |v| format!("{v:.4}")));
                    for h in [0.0, 60.0, 120.0] {
                        let c = ablation_value(rows, d, &name, "ablation_change", n, h);
                        let se = ablation_value(rows, d, &name, "ablation_change_se", n, h);
                        let cell = match (c, se) {
                            (Some(c), Some(se)) if c.abs() > 2.0 * se => format!("**{c:+.4}** ± {se:.4}"),
                            (Some(c), Some(se)) => format!("{c:+.4} ± {se:.4}"),
                            _ => "–".into(),
                        };
                        let _ = write!(md, " {cell} |");
                    }
                }
                md.push('\n');
            }
        }
        md.push('\n');
    }
    md
}

/// "The paper's claims, checked": each claim, the paper's own figure, ours with the published
/// models and with our departures, and the verdict.
pub fn claims(rows: &[MetricRow], datasets: &[Dataset], main_steps: i64) -> String {
    let mut md = String::from(
        "## The paper's claims, checked\n\n| claim | the paper's Table I | ours: published models | ours: with our departures | verdict |\n|---|---|---|---|---|\n",
    );
    for (d, claimed) in CLAIMED_GAIN {
        if !datasets.contains(&d) {
            continue;
        }
        let from_table = match (paper(d, "T-CFM"), paper(d, "CADENCE")) {
            (Some(t), Some(c)) => format!("{:.1} %", gain(&t, &c)),
            _ => "–".into(),
        };
        let refs = seed_gain(rows, d, "tcfm_ref", "cadence_ref");
        let ours = seed_gain(rows, d, "tcfm", "ddpm");
        let fmt = |g: Option<(f64, f64)>| g.map_or("not trained".into(), |(m, s)| format!("{m:+.1} ± {s:.1} %"));
        // Which single departure, added to T-CFM alone, puts it ahead of the published CADENCE.
        let carried: Vec<&str> = Departure::ALL
            .into_iter()
            .filter(|&x| {
                let a = Variant(Some(x)).model_name(Generative::Tcfm);
                match (ablation_mean(rows, d, &a, main_steps), ablation_mean(rows, d, "cadence_ref", main_steps)) {
                    (Some(a), Some(c)) => a < c,
                    _ => false,
                }
            })
            .map(Departure::name)
            .collect();
        let clear = |g: Option<(f64, f64)>| g.is_some_and(|(m, s)| m > 0.0 && m > 2.0 * s);
        let verdict = match refs {
            None => "not measured (no published models trained on this dataset)".to_string(),
            Some((m, _)) if clear(refs) && m >= claimed - 5.0 => "**holds**".into(),
            Some((m, _)) if clear(refs) => format!("holds in direction only ({m:.1} % against the claimed {claimed:.0} %)"),
            _ if !carried.is_empty() => format!(
                "**does not hold** with the published models; T-CFM gets ahead of the published CADENCE only with {} (ablation, N = {main_steps})",
                carried.join(" or ")
            ),
            _ => "**does not hold**".into(),
        };
        let _ = writeln!(
            md,
            "| {}: T-CFM {claimed:.0} % more accurate than CADENCE (mean over the five horizons of the per-horizon ADE reduction) | {from_table} | {} | {} | {verdict} |",
            d.name(),
            fmt(refs),
            fmt(ours)
        );
    }
    for &d in datasets {
        let said = |a: &str| -> Option<String> {
            not_clearly_ahead(rows, d, a, "particle_filter", "mean_of_k").map(|lost| {
                if lost.is_empty() {
                    "ahead at every horizon".into()
                } else {
                    format!("not clearly ahead at {} min", join(&lost))
                }
            })
        };
        let pf = paper(d, "Particle Filter").zip(paper(d, "T-CFM")).map_or("–", |(p, t)| {
            if t.iter().zip(&p).all(|(a, b)| a < b) {
                "ahead at every horizon"
            } else {
                "not at every horizon"
            }
        });
        let (r, o) = (said("tcfm_ref"), said("tcfm"));
        let holds = |s: &Option<String>| s.as_deref() == Some("ahead at every horizon");
        let verdict = match (&r, &o) {
            (Some(_), _) if holds(&r) && holds(&o) => "**holds**",
            (Some(_), _) if holds(&o) => "holds only with our departures",
            (None, _) if holds(&o) => "holds with our models (published models not trained here)",
            _ => "**does not hold**",
        };
        let _ = writeln!(
            md,
            "| {}: T-CFM beats the particle filter at every horizon (by more than two seed std) | {pf} | {} | {} | {verdict} |",
            d.name(),
            r.unwrap_or_else(|| "not trained".into()),
            o.unwrap_or_else(|| "–".into())
        );
    }
    md.push_str(
        "\nThe paper states 12 % for High; its own Table I gives the figure in the second column by the rule that gives its 17 % on Medium (without the 0-min \
         horizon it would be 12.4 % on High but 12.9 % on Medium). ± over evaluation seeds (ours: over their trainings too, see above; the published models: one training). A claim about CADENCE is judged on the \
         published models (`tcfm_ref` against `cadence_ref`, the main table's steps); \"holds\" needs T-CFM ahead by more than two seed std and within 5 points of the claimed gain.\n\n",
    );
    md
}

pub(super) fn join(hs: &[f64]) -> String {
    hs.iter().map(|h| format!("{h:.0}")).collect::<Vec<_>>().join(", ")
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    /// A main-table ADE row (mean of K = 30) of `model` at horizon `h`, for the report's tests too.
    pub(in crate::domains::tracking) fn ade_row(d: Dataset, model: &str, steps: i64, seed: u64, h: f64, v: f64) -> MetricRow {
        MetricRow {
            keys: MetricRow::keys_of(&[("dataset", d.name().into())]),
            model: model.into(),
            sampling_steps: steps,
            seed,
            aggregate: "mean_of_k".into(),
            k: 30,
            metric: "ade".into(),
            feature: "pos".into(),
            horizon_min: h,
            value: v,
        }
    }

    fn row(model: &str, seed: u64, h: f64, v: f64) -> MetricRow {
        ade_row(Dataset::Medium, model, 10, seed, h, v)
    }

    #[test]
    fn the_papers_table_gives_its_medium_claim_by_the_rule_used() {
        let g = gain(&paper(Dataset::Medium, "T-CFM").unwrap(), &paper(Dataset::Medium, "CADENCE").unwrap());
        assert!((g - 17.2).abs() < 0.1, "{g}");
    }

    #[test]
    fn verdicts_follow_the_rows() {
        let mut rows = Vec::new();
        for seed in 0..3 {
            let jitter = seed as f64 * 1e-4;
            for (_, h) in HORIZONS {
                let base = 0.1 + h / 1000.0;
                // The published T-CFM 20 % ahead of the published CADENCE; ours level with each other.
                rows.push(row("cadence_ref", seed, h, base + jitter));
                rows.push(row("tcfm_ref", seed, h, 0.8 * base));
                rows.push(row("ddpm", seed, h, base));
                rows.push(row("tcfm", seed, h, base + 2e-4 - jitter));
                // The particle filter beaten everywhere but at 120 min.
                rows.push(row("particle_filter", seed, h, if h == 120.0 { 0.0 } else { 2.0 * base }));
            }
        }
        let md = claims(&rows, &[Dataset::Medium], 10);
        let medium = md.lines().find(|l| l.contains("17 % more accurate")).unwrap();
        assert!(medium.contains("17.2 %") && medium.contains("+20.") && medium.contains("**holds**"), "{medium}");
        let pf = md.lines().find(|l| l.contains("particle filter")).unwrap();
        assert!(pf.contains("not clearly ahead at 120 min") && pf.contains("**does not hold**"), "{pf}");
        // Without the published CADENCE, the claim is not judged.
        let few: Vec<MetricRow> = rows.iter().filter(|r| r.model != "cadence_ref").cloned().collect();
        let md = claims(&few, &[Dataset::Medium], 10);
        assert!(md.lines().any(|l| l.contains("17 % more accurate") && l.contains("not measured")), "{md}");
        // The published T-CFM behind the published CADENCE: the claim does not hold.
        let behind: Vec<MetricRow> =
            rows.iter().cloned().map(|r| if r.model == "tcfm_ref" { MetricRow { value: r.value * 1.5, ..r } } else { r }).collect();
        let md = claims(&behind, &[Dataset::Medium], 10);
        assert!(md.lines().any(|l| l.contains("17 % more accurate") && l.ends_with("| **does not hold** |")), "{md}");
    }
}
