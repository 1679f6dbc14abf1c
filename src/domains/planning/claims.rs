//! The report's reading of the paper: its Table IV beside ours, the ablation table (our
//! departures from the published planners, one at a time) and "The paper's claims, checked",
//! each claim with our measurement on the published planners and a verdict computed from the
//! metric rows (scores) and the episode rows (differences paired by episode).

use std::fmt::Write as _;

use super::ablation::{self, Departure};
use super::evaluate::{find, find_se, paired, EpisodeRow};
use super::maze::MazeKind;
use super::Task;
use crate::engine::metrics::MetricRow;
use crate::engine::models::Generative;

/// The paper's Table IV (D4RL-normalised score, mean ± standard error): Diffuser N = 1, T-CFM
/// N = 1, Diffuser N = 256, T-CFM N = 256 (`../shared/reference/paper-tables.md`).
pub const PAPER_TABLE_IV: [(MazeKind, Task, [(f64, f64); 4]); 6] = [
    (MazeKind::Umaze, Task::Single, [(50.7, 6.7), (106.7, 2.7), (112.5, 11.2), (122.1, 1.4)]),
    (MazeKind::Medium, Task::Single, [(21.7, 13.5), (112.2, 1.5), (123.3, 1.6), (123.8, 3.5)]),
    (MazeKind::Large, Task::Single, [(30.3, 6.9), (111.0, 13.5), (112.6, 16.3), (104.3, 3.4)]),
    (MazeKind::Umaze, Task::Multi, [(69.8, 16.0), (129.8, 3.0), (127.3, 3.3), (129.5, 0.9)]),
    (MazeKind::Medium, Task::Multi, [(58.4, 5.3), (116.5, 2.8), (124.2, 1.2), (126.5, 4.1)]),
    (MazeKind::Large, Task::Multi, [(35.8, 4.2), (121.7, 5.0), (138.7, 5.9), (127.3, 8.6)]),
];

/// A one-step score below this share of the same planner's N = T score is a collapse (the
/// paper's Diffuser keeps 18–55 % of it, its T-CFM 87–106 %).
const COLLAPSE_SHARE: f64 = 0.75;

/// When both published planners' best scores (N = 1 or N = T) stay under this share of the
/// replanning expert's, in percent, neither has learnt to plan at the run's budget and no claim
/// is judged (planners that never plan cannot collapse or match each other).
const LEARNT_SHARE: f64 = 50.0;

pub fn paper(k: MazeKind, task: Task) -> Option<[(f64, f64); 4]> {
    PAPER_TABLE_IV.iter().find(|(m, t, _)| *m == k && *t == task).map(|(_, _, v)| *v)
}

/// A main-study score: (mean, standard error).
fn score(rows: &[MetricRow], k: MazeKind, task: Task, model: &str, n: i64) -> Option<(f64, f64)> {
    find_se(rows, k, task, model, n, "main", "score")
}

/// "score ± se (r % of the expert)", or "–".
fn cell(rows: &[MetricRow], k: MazeKind, task: Task, model: &str, n: i64) -> String {
    match score(rows, k, task, model, n) {
        Some((m, se)) => match find(rows, k, task, model, n, "main", "score_vs_expert") {
            Some(r) => format!("{m:.1} ± {se:.1} ({r:.0} %)"),
            None => format!("{m:.1} ± {se:.1}"),
        },
        None => "–".into(),
    }
}

fn signed((d, se): (f64, f64)) -> String {
    if d.abs() > 2.0 * se {
        format!("**{d:+.1}** ± {se:.1}")
    } else {
        format!("{d:+.1} ± {se:.1}")
    }
}

/// The mazes and tasks whose published planners were evaluated.
fn judged(rows: &[MetricRow], mazes: &[MazeKind], tasks: &[Task]) -> Vec<(MazeKind, Task)> {
    let mut v = Vec::new();
    for &k in mazes {
        for &task in tasks {
            if score(rows, k, task, "tcfm_ref", 1).is_some() && score(rows, k, task, "diffuser_ref", 1).is_some() {
                v.push((k, task));
            }
        }
    }
    v
}

/// The paper's Table IV beside ours: per maze and task the paper's Diffuser and T-CFM, the
/// published planners as we trained them, and ours.
pub fn paper_table(rows: &[MetricRow], mazes: &[MazeKind], tasks: &[Task]) -> String {
    let mut md = String::from(
        "## The paper's Table IV beside ours (normalised score, mean ± standard error; in brackets: % of the replanning expert on the same episodes)\n\n\
         | maze | task | source | diffusion N = 1 | T-CFM N = 1 | diffusion N = T | T-CFM N = T |\n|---|---|---|---|---|---|---|\n",
    );
    for &k in mazes {
        let t = k.diffusion_steps() as i64;
        for &task in tasks {
            if let Some(p) = paper(k, task) {
                let c = p.map(|(m, se)| format!("{m:.1} ± {se:.1}"));
                let _ = writeln!(md, "| {} | {} | paper: Diffuser, T-CFM (N = 256) | {} |", k.name(), task.name(), c.join(" | "));
            }
            for (what, d, c) in [("ours: published planners", "diffuser_ref", "tcfm_ref"), ("ours: with our departures", "ddpm", "tcfm")] {
                if score(rows, k, task, c, 1).is_none() {
                    continue;
                }
                let cells = [(d, 1), (c, 1), (d, t), (c, t)].map(|(m, n)| cell(rows, k, task, m, n));
                let _ = writeln!(md, "| {} | {} | {what} (N = T = {t}) | {} |", k.name(), task.name(), cells.join(" | "));
            }
        }
    }
    md.push_str(
        "\nWhat differs: the paper's scores are MuJoCo's Maze2D with D4RL's datasets, Diffuser trained 2 × 10⁶ steps at dim 32 (three seeds); ours are our \
         point-mass simulator with D4RL's expert regenerated (the expert check above), one training per planner at this profile's budget and network, ± over \
         episodes only. D4RL's normaliser is the expert under its reference protocol (no replanning after the first episode), which our replanning expert beats \
         by 50–116 points, so read our scores against the paper's through the bracketed share of the expert, not the raw number. The paper's N = 256 is T for \
         Medium and Large; Diffuser's U-Maze has T = 64. `diffuser_ref` and `tcfm_ref` are the published planners (Diffuser's settings: its six channels, \
         path windows, A5's pins, uniform training times, x0 prediction; T-CFM the same with velocity prediction); `ddpm` and `tcfm` carry our departures (the ablation below).\n\n",
    );
    md
}

/// The rows of one family's ablation: (model name, what it is).
fn family_rows(m: Generative, main: ablation::Settings) -> Vec<(String, String)> {
    let mut v: Vec<(String, String)> = ablation::Variant::all(main)
        .into_iter()
        .filter(|v| v.models().contains(&m))
        .map(|v| (v.model_name(m), v.departure.map_or("the published planner".to_string(), |d| format!("+ {}", d.name()))))
        .collect();
    let all: Vec<&str> = main.departures().into_iter().filter(|d| d.applies_to(m)).map(Departure::name).collect();
    v.push((m.name().to_string(), format!("ours: + {}", all.join(", "))));
    v
}

/// Per ablation maze and family: the published planner, each departure alone, ours; per task at
/// N = 1 and N = T the score and its change against the published planner, paired by episode.
pub fn ablation_table(rows: &[MetricRow], mazes: &[MazeKind], tasks: &[Task], main: ablation::Settings) -> String {
    let ks: Vec<MazeKind> = mazes.iter().copied().filter(|&k| tasks.iter().any(|&t| score(rows, k, t, "tcfm_ref", 1).is_some())).collect();
    if ks.is_empty() {
        return String::new();
    }
    let mut md = String::from(
        "## Ablation: the published planners, our departures one at a time\n\n\
         Each row is trained on the same stream with the same network and budget, and planned on the main table's episodes. A cell: the score, and in brackets \
         its change against the published planner of its family at the same N, paired by episode, ± its standard error; **bold** when more than two standard \
         errors from 0. `data_prediction` is T-CFM's alone: Diffuser already predicts x0. Departures our models do not make (a setting left at Diffuser's) have no row.\n\n",
    );
    for k in ks {
        let t = k.diffusion_steps() as i64;
        let cols: Vec<(Task, i64)> = tasks.iter().flat_map(|&task| [(task, 1), (task, t)]).collect();
        let _ = write!(md, "| {} | variant |", k.name());
        for (task, n) in &cols {
            let _ = write!(md, " {} N = {n} |", task.name());
        }
        let _ = writeln!(md, "\n|---|---|{}", "---|".repeat(cols.len()));
        for m in Generative::ALL {
            for (name, what) in family_rows(m, main) {
                // A variant this run did not train (`ablation.variants = "published"`) has no row.
                if cols.iter().all(|&(task, n)| score(rows, k, task, &name, n).is_none()) {
                    continue;
                }
                let _ = write!(md, "| `{name}` | {what} |");
                for &(task, n) in &cols {
                    let c = match score(rows, k, task, &name, n) {
                        None => "–".to_string(),
                        Some((s, _)) => match find_se(rows, k, task, &name, n, "ablation", "score_change") {
                            Some(change) => format!("{s:.1} ({})", signed(change)),
                            None => format!("{s:.1}"),
                        },
                    };
                    let _ = write!(md, " {c} |");
                }
                md.push('\n');
            }
        }
        md.push('\n');
    }
    md
}

/// The departure that moves `family`'s one-step score most (its change at N = 1 against the
/// published planner, averaged over `tasks`): (name, mean change), if any was measured.
fn largest_one_step_gain(
    rows: &[MetricRow],
    k: MazeKind,
    tasks: &[Task],
    family: Generative,
    main: ablation::Settings,
) -> Option<(String, f64)> {
    ablation::Variant::all(main)
        .into_iter()
        .filter(|v| v.departure.is_some() && v.models().contains(&family))
        .filter_map(|v| {
            let name = v.model_name(family);
            let d: Vec<f64> = tasks.iter().filter_map(|&t| find(rows, k, t, &name, 1, "ablation", "score_change")).collect();
            (!d.is_empty()).then(|| (v.departure.map_or("", Departure::name).to_string(), d.iter().sum::<f64>() / d.len() as f64))
        })
        .max_by(|a, b| a.1.total_cmp(&b.1))
}

/// "The paper's claims, checked": each claim per maze and task, the paper's figures, ours with
/// the published planners and with our departures, and the verdict (on the published planners).
pub fn claims(rows: &[MetricRow], eps: &[EpisodeRow], mazes: &[MazeKind], tasks: &[Task], main: ablation::Settings) -> String {
    let cases = judged(rows, mazes, tasks);
    let mut md = String::from(
        "## The paper's claims, checked\n\n| claim | maze, task | the paper's Table IV | ours: published planners | ours: with our departures | verdict |\n|---|---|---|---|---|---|\n",
    );
    if cases.is_empty() {
        md.push_str("| every claim | – | – | not measured: no published planner was trained in this run (`[ablation] mazes`) | – | not judged |\n\n");
        return md;
    }
    let fmt = |v: Option<(f64, f64)>| v.map_or("–".to_string(), signed);
    for &(k, task) in &cases {
        let t = k.diffusion_steps() as i64;
        let p = paper(k, task);
        let s = |m: &str, n: i64| score(rows, k, task, m, n).map_or(0.0, |x| x.0);
        // The published planners' best shares of the expert; both under LEARNT_SHARE: nothing is judged.
        let best = |m: &str| [1, t].iter().filter_map(|&n| find(rows, k, task, m, n, "main", "score_vs_expert")).reduce(f64::max);
        let unlearnt: Vec<String> = ["diffuser_ref", "tcfm_ref"]
            .into_iter()
            .filter_map(|m| best(m).filter(|&b| b < LEARNT_SHARE).map(|b| format!("{m} {b:.0} %")))
            .collect();
        let not_judged = (unlearnt.len() == 2).then(|| {
            format!(
                "**not judged at this budget**: the published planners have not learnt to plan (best score, % of the expert: {}; under {LEARNT_SHARE:.0} %)",
                unlearnt.join(", ")
            )
        });
        // Each verdict below gives way to that one.
        let judged = |v: String| not_judged.clone().unwrap_or(v);
        // 1. Diffuser collapses at N = 1 and T-CFM does not.
        // A share of a score at or below 0 says nothing: there the paired drop alone decides.
        let collapsed = |m: &str| {
            let d = paired(eps, k, task, (m, 1), (m, t));
            d.is_some_and(|(d, se)| d < -2.0 * se) && (s(m, t) <= 0.0 || s(m, 1) < COLLAPSE_SHARE * s(m, t))
        };
        let (dc, cc) = (collapsed("diffuser_ref"), collapsed("tcfm_ref"));
        let share =
            |m: &str| if s(m, t) > 0.0 { format!("{:.0} %", 100.0 * s(m, 1) / s(m, t)) } else { "– (N = T scores 0 or less)".into() };
        let verdict = judged(match (dc, cc) {
            (true, false) => "**holds**".to_string(),
            (true, true) => "**does not hold**: both published planners collapse".into(),
            (false, true) => "**does not hold**: T-CFM collapses, diffusion does not".into(),
            (false, false) => {
                let why = largest_one_step_gain(rows, k, &[task], Generative::Ddpm, main)
                    .map_or(String::new(), |(d, g)| format!("; of our departures, {d} lifts Diffuser's one-step score most ({g:+.1})"));
                format!("**does not hold**: the published Diffuser keeps its one-step score at this budget{why}")
            }
        });
        let paper_cell = p.map_or("–".into(), |p| {
            format!("Diffuser N = 1 {:.0} % of N = 256, T-CFM {:.0} %", 100.0 * p[0].0 / p[2].0, 100.0 * p[1].0 / p[3].0)
        });
        let _ = writeln!(
            md,
            "| Diffuser collapses at N = 1 and T-CFM does not (N = 1 below {:.0} % of N = T, by more than two standard errors) | {} {} | {paper_cell} | Diffuser N = 1 {} of N = T ({}), T-CFM {} ({}) | DDPM {} ({}), T-CFM {} ({}) | {verdict} |",
            100.0 * COLLAPSE_SHARE,
            k.name(),
            task.name(),
            share("diffuser_ref"),
            fmt(paired(eps, k, task, ("diffuser_ref", 1), ("diffuser_ref", t))),
            share("tcfm_ref"),
            fmt(paired(eps, k, task, ("tcfm_ref", 1), ("tcfm_ref", t))),
            share("ddpm"),
            fmt(paired(eps, k, task, ("ddpm", 1), ("ddpm", t))),
            share("tcfm"),
            fmt(paired(eps, k, task, ("tcfm", 1), ("tcfm", t))),
        );
        // 2. T-CFM at N = 1 matches Diffuser at N = T.
        let refs = paired(eps, k, task, ("tcfm_ref", 1), ("diffuser_ref", t));
        let verdict = judged(match refs {
            Some((d, se)) if d >= -2.0 * se => "**holds**".to_string(),
            Some((d, _)) => format!("**does not hold**: {:.1} behind", -d),
            None => "not measured".into(),
        });
        let _ = writeln!(
            md,
            "| T-CFM at N = 1 matches Diffuser at N = T (not behind by more than two standard errors) | {} {} | {} | T-CFM N = 1 − Diffuser N = T: {} | {} | {verdict} |",
            k.name(),
            task.name(),
            p.map_or("–".into(), |p| format!("{:+.1}", p[1].0 - p[2].0)),
            fmt(refs),
            fmt(paired(eps, k, task, ("tcfm", 1), ("ddpm", t))),
        );
        // 3. On Large, Diffuser at N = 256 beats T-CFM.
        if k == MazeKind::Large {
            let refs = paired(eps, k, task, ("diffuser_ref", t), ("tcfm_ref", t));
            let verdict = judged(match refs {
                Some((d, se)) if d > 2.0 * se => "**holds**".to_string(),
                Some((d, _)) if d > 0.0 => "holds in direction only (within two standard errors)".into(),
                Some(_) => "**does not hold**".into(),
                None => "not measured".into(),
            });
            let _ = writeln!(
                md,
                "| On Large, Diffuser at N = 256 beats T-CFM | {} {} | {} | Diffuser − T-CFM at N = T: {} | {} | {verdict} |",
                k.name(),
                task.name(),
                p.map_or("–".into(), |p| format!("{:+.1}", p[2].0 - p[3].0)),
                fmt(refs),
                fmt(paired(eps, k, task, ("ddpm", t), ("tcfm", t))),
            );
        }
    }
    md.push_str(
        "\nDifferences are paired by episode (the same resets and goals), ± their standard error over the episodes; **bold** when more than two standard errors \
         from 0. A verdict is about the published planners (`diffuser_ref`, `tcfm_ref`), trained on our stream at this profile's budget and network (one \
         training each, the paper's 2 × 10⁶ steps at dim 32 out of reach on 2 cores); the column beside it is the same measurement with our departures.\n\n",
    );
    md
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domains::planning::evaluate::plan_row;

    fn ep(model: &str, n: i64, episode: u64, score: f64) -> EpisodeRow {
        EpisodeRow {
            maze: MazeKind::Large,
            task: Task::Single,
            model: model.into(),
            sampling_steps: n,
            seed: 0,
            episode,
            start_x: 1.0,
            start_y: 1.0,
            goal_x: 7.0,
            goal_y: 9.0,
            maze_moves: 5,
            score,
            steps_to_goal: None,
            plan_steps_in_wall: None,
        }
    }

    /// Episode and metric rows of planners scoring `base + jitter` per episode.
    fn world(scores: &[(&str, i64, f64)]) -> (Vec<MetricRow>, Vec<EpisodeRow>) {
        let (mut rows, mut eps) = (Vec::new(), Vec::new());
        for &(m, n, base) in scores {
            let v: Vec<f64> = (0..40).map(|e| base + ((e * 7) % 11) as f64).collect();
            eps.extend(v.iter().enumerate().map(|(e, &s)| ep(m, n, e as u64, s)));
            let (mean, se) = crate::domains::planning::mean_se(&v);
            for (metric, value) in [("score", mean), ("score_se", se)] {
                rows.push(plan_row(MazeKind::Large, Task::Single, m, n as usize, 0, 40, "main", metric, value));
            }
        }
        (rows, eps)
    }

    #[test]
    fn the_papers_table_gives_its_averages() {
        let single: f64 = PAPER_TABLE_IV.iter().filter(|r| r.1 == Task::Single).map(|r| r.2[0].0).sum::<f64>() / 3.0;
        assert!((single - 34.2).abs() < 0.05, "{single}");
        let multi: f64 = PAPER_TABLE_IV.iter().filter(|r| r.1 == Task::Multi).map(|r| r.2[1].0).sum::<f64>() / 3.0;
        assert!((multi - 122.7).abs() < 0.05, "{multi}");
    }

    #[test]
    fn verdicts_follow_the_rows() {
        let main = ablation::Settings::of(&crate::domains::planning::PlanningConfig::default());
        let line = |md: &str, claim: &str| md.lines().find(|l| l.starts_with(&format!("| {claim}"))).unwrap().to_string();
        // As the paper has it: Diffuser collapses at N = 1, T-CFM does not and matches it at N = T;
        // on Large Diffuser ahead at N = T.
        let (rows, eps) = world(&[
            ("diffuser_ref", 1, 30.0),
            ("diffuser_ref", 256, 110.0),
            ("tcfm_ref", 1, 111.0),
            ("tcfm_ref", 256, 100.0),
            ("tcfm", 1, 150.0),
            ("ddpm", 1, 150.0),
            ("tcfm", 256, 150.0),
            ("ddpm", 256, 150.0),
        ]);
        let md = claims(&rows, &eps, &[MazeKind::Large], &[Task::Single], main);
        assert!(line(&md, "Diffuser collapses").ends_with("| **holds** |"), "{md}");
        assert!(line(&md, "T-CFM at N = 1 matches").ends_with("| **holds** |"), "{md}");
        assert!(line(&md, "On Large").ends_with("| **holds** |"), "{md}");
        assert!(line(&md, "Diffuser collapses").contains("Diffuser N = 1 30 % of N = T"), "{md}");
        // A Diffuser that keeps its one-step score: the first claim does not hold; T-CFM behind it.
        let (rows, eps) =
            world(&[("diffuser_ref", 1, 100.0), ("diffuser_ref", 256, 110.0), ("tcfm_ref", 1, 95.0), ("tcfm_ref", 256, 110.0)]);
        let md = claims(&rows, &eps, &[MazeKind::Large], &[Task::Single], main);
        assert!(line(&md, "Diffuser collapses").contains("**does not hold**: the published Diffuser keeps"), "{md}");
        assert!(line(&md, "T-CFM at N = 1 matches").contains("**does not hold**: 15.0 behind"), "{md}");
        assert!(line(&md, "On Large").ends_with("| **does not hold** |"), "{md}");
        // Published planners far below the expert have not learnt: no claim is judged.
        let (mut rows, eps) =
            world(&[("diffuser_ref", 1, 30.0), ("diffuser_ref", 256, 25.0), ("tcfm_ref", 1, 31.0), ("tcfm_ref", 256, 28.0)]);
        for (m, n, v) in [("diffuser_ref", 1, 16.0), ("diffuser_ref", 256, 13.0), ("tcfm_ref", 1, 45.0), ("tcfm_ref", 256, 15.0)] {
            rows.push(plan_row(MazeKind::Large, Task::Single, m, n, 0, 40, "main", "score_vs_expert", v));
        }
        let md = claims(&rows, &eps, &[MazeKind::Large], &[Task::Single], main);
        for claim in ["Diffuser collapses", "T-CFM at N = 1 matches", "On Large"] {
            assert!(line(&md, claim).contains("**not judged at this budget**: the published planners have not learnt to plan (best score, % of the expert: diffuser_ref 16 %, tcfm_ref 45 %; under 50 %)"), "{md}");
        }
        // One of them planning is enough to judge.
        rows.retain(|r| !(r.model == "tcfm_ref" && r.metric == "score_vs_expert" && r.sampling_steps == 1));
        rows.push(plan_row(MazeKind::Large, Task::Single, "tcfm_ref", 1, 0, 40, "main", "score_vs_expert", 60.0));
        let md = claims(&rows, &eps, &[MazeKind::Large], &[Task::Single], main);
        assert!(!md.contains("not judged"), "{md}");
        // Without published planners nothing is judged.
        let md = claims(&[], &[], &[MazeKind::Large], &[Task::Single], main);
        assert!(md.contains("not judged"), "{md}");
    }
}
