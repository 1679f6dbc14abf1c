//! The planning report: the paper's Table IV layout (normalised score at N = 1 and N = T per maze
//! and task, T-CFM beside the DDPM planner and the expert), the expert's score as the check on
//! simulator and controller, the sampling-steps study with time per plan, findings computed from
//! the numbers, pictures of plans and executed paths (and the paper's Fig. 5: plans after two
//! sampling steps), provenance.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Result;
use plotters::prelude::*;
use serde::Serialize;

use super::evaluate::{find, find_se, paired, replanning_name, EpisodeRow, MapEpisode, RETRIEVAL};
use super::maze::{Maze, MazeKind};
use super::{PlanningConfig, SimSummary, Task};
use crate::engine::html::{err, line_chart, side_legend, Mark, Palette, LEGEND_W};
use crate::engine::metrics::MetricRow;
use crate::engine::report::git_commit;
use crate::engine::stage::StageSummary;

#[derive(Serialize)]
struct Provenance<'a> {
    run_id: String,
    created_at: String,
    commit: Option<String>,
    simulated: &'a [SimSummary],
    config: &'a PlanningConfig,
}

fn cell(rows: &[MetricRow], maze: MazeKind, task: Task, model: &str, steps: i64, study: &str) -> String {
    find_se(rows, maze, task, model, steps, study, "score").map_or("–".into(), |(m, se)| format!("{m:.1} ± {se:.1}"))
}

/// `replan_every`: the closed loop's interval in control steps (0: it did not run).
pub fn findings(rows: &[MetricRow], eps: &[EpisodeRow], mazes: &[MazeKind], tasks: &[Task], replan_every: usize) -> String {
    let mut out = String::from("## Findings\n\n");
    for &k in mazes {
        let t = k.diffusion_steps() as i64;
        for &task in tasks {
            let get = |m: &str, n: i64| find(rows, k, task, m, n, "main", "score");
            let (Some(c1), Some(d1), Some(ct), Some(dt)) = (get("tcfm", 1), get("ddpm", 1), get("tcfm", t), get("ddpm", t)) else {
                continue;
            };
            let verdict = if c1 >= 100.0 {
                "**meets** the target of 100".to_string()
            } else {
                format!("falls **short** of the target of 100 by {:.1}", 100.0 - c1)
            };
            let _ = writeln!(
                out,
                "- {} {}: T-CFM with one sampling step scores {c1:.1} ({verdict}); the diffusion planner with one step {d1:.1} ({}); at N = {t}: T-CFM {ct:.1}, DDPM {dt:.1}.",
                k.name(),
                task.name(),
                if c1 > d1 { format!("T-CFM ahead by {:.1}", c1 - d1) } else { format!("DDPM ahead by {:.1}", d1 - c1) }
            );
            // Whether the one-step score is lost to episodes that never arrive or to late arrivals.
            let one: Vec<&EpisodeRow> =
                eps.iter().filter(|e| e.maze == k && e.task == task && e.model == "tcfm" && e.sampling_steps == 1).collect();
            let (arrived, missed): (Vec<&EpisodeRow>, Vec<&EpisodeRow>) = one.iter().partition(|e| e.steps_to_goal.is_some());
            match (mean_score(&arrived), mean_score(&missed)) {
                (Some(_), None) => {
                    let _ = writeln!(out, "  The ball reached the goal in all {} episodes with one-step T-CFM plans.", one.len());
                }
                (None, Some(m)) => {
                    let _ = writeln!(
                        out,
                        "  With one-step T-CFM plans the ball reached the goal in none of the {} episodes (mean score {m:.1}).",
                        one.len()
                    );
                }
                (Some(a), Some(m)) => {
                    let _ = writeln!(out, "  With one-step T-CFM plans the ball reached the goal in {} of {} episodes; those scored {a:.1} on average, the remaining {} scored {m:.1}.", arrived.len(), one.len(), missed.len());
                }
                (None, None) => {}
            }
            if let Some(r) = get(RETRIEVAL, 0) {
                let than = match paired(eps, k, task, (RETRIEVAL, 0), ("tcfm", 1)) {
                    Some((d, se)) if d > 2.0 * se => format!(
                        "{d:.1} ± {se:.1} more than one-step T-CFM on the same episodes, so its data supports more than the network learnt"
                    ),
                    Some((d, se)) if d < -2.0 * se => format!(
                        "{:.1} ± {se:.1} less than one-step T-CFM on the same episodes: the network does better than looking up",
                        -d
                    ),
                    Some((d, se)) => {
                        format!("level with one-step T-CFM ({d:+.1} ± {se:.1} on the same episodes, within two standard errors)")
                    }
                    None => format!("{:+.1} against one-step T-CFM", r - c1),
                };
                let _ = writeln!(
                    out,
                    "  Retrieval (no network: the plan is looked up among the expert's train windows) scores {r:.1}: {than}."
                );
            }
            if let Some(r) = find(rows, k, task, "tcfm", 1, "main", "score_vs_expert") {
                let _ = writeln!(out, "  One-step T-CFM scores {r:.1} % of the replanning expert on the same episodes (the goals: 95 % on every maze at the standard budget, 85 % on Large at the quick one).");
            }
            if let Some(line) = closed_loop_line(rows, eps, k, task, replan_every) {
                let _ = writeln!(out, "  {line}");
            }
            if let Some(p) = super::claims::paper(k, task) {
                let _ = writeln!(out, "  The paper's N = 1 figures for this maze and task: T-CFM {}, Diffuser {} (on D4RL's normaliser under MuJoCo; ours: {:+.1} and {:+.1} from them).", p[1].0, p[0].0, c1 - p[1].0, d1 - p[0].0);
            }
        }
    }
    out.push('\n');
    out
}

/// One Findings line on the closed loop of one maze and task: T-CFM's and DDPM's score relative
/// to the expert when their one-step plans are made again every `every` control steps, and the
/// change against the open loop, paired by episode.
fn closed_loop_line(rows: &[MetricRow], eps: &[EpisodeRow], k: MazeKind, task: Task, every: usize) -> Option<String> {
    let of = |m: &str| {
        let name = replanning_name(m);
        let vs = find(rows, k, task, &name, 1, "main", "score_vs_expert")?;
        let (d, se) = find_se(rows, k, task, &name, 1, "replanning", "score_change")?;
        Some(format!("{vs:.1} % of the expert ({d:+.1} ± {se:.1} on its open loop, paired)"))
    };
    let (c, d) = (of("tcfm")?, of("ddpm").unwrap_or_else(|| "–".into()));
    let retrieval = paired(eps, k, task, (RETRIEVAL, 0), (&replanning_name("tcfm"), 1)).map_or(String::new(), |(d, se)| {
        format!(" Retrieval (open loop) scores {d:+.1} ± {se:.1} against closed-loop T-CFM on the same episodes.")
    });
    Some(format!(
        "Planning again every {every} control steps from where the ball is (closed loop, one sampling step per plan; not the paper's protocol): T-CFM scores {c}, DDPM {d}.{retrieval}"
    ))
}

/// The closed loop beside the open loop, per maze and task: each of our planners at one
/// sampling step, planning once (the paper's protocol) and again every `every` control steps.
fn closed_loop_table(rows: &[MetricRow], mazes: &[MazeKind], tasks: &[Task], every: usize) -> String {
    if every == 0 {
        return String::new();
    }
    let mut out = format!(
        "## Closed loop: one-step plans made again every {every} control steps\n\n\
         The tables above follow the paper's protocol: one plan per episode, followed open loop. A planner that needs one network call per plan can plan again as the ball moves: \
         here, every {every} control steps ({:.1} s) each episode's plan is made anew from the reached observation to [goal, 0, 0] (the same pins, N = 1, sampling seed + the round), and the controller follows the newest plan from its first step. \
         Round 0 is the open-loop plan, so the change is the closed loop's alone (paired by episode, ± its standard error). The claims above are judged open loop only.\n\n\
         | maze | task | T-CFM open loop | T-CFM closed loop | change | % of expert | DDPM open loop | DDPM closed loop | change | % of expert | plans per episode | ms per plan (T-CFM, closed loop) |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n",
        every as f64 * 0.01
    );
    let tcfm_loop = replanning_name("tcfm");
    for &k in mazes {
        for &task in tasks {
            if find(rows, k, task, &tcfm_loop, 1, "main", "score").is_none() {
                continue;
            }
            let mut cells = Vec::new();
            for m in ["tcfm", "ddpm"] {
                let name = replanning_name(m);
                let change = find_se(rows, k, task, &name, 1, "replanning", "score_change")
                    .map_or("–".into(), |(d, se)| format!("{d:+.1} ± {se:.1}"));
                let rel =
                    find_se(rows, k, task, &name, 1, "main", "score_vs_expert").map_or("–".into(), |(r, se)| format!("{r:.1} ± {se:.1}"));
                cells.extend([cell(rows, k, task, m, 1, "main"), cell(rows, k, task, &name, 1, "main"), change, rel]);
            }
            let ms = find(rows, k, task, &tcfm_loop, 1, "main", "seconds_per_plan").map_or("–".into(), |s| format!("{:.1}", s * 1e3));
            let plans = k.episode_steps().div_ceil(every);
            let _ = writeln!(out, "| {} | {} | {} | {plans} | {ms} |", k.name(), task.name(), cells.join(" | "));
        }
    }
    out.push('\n');
    out
}

fn sim_table(sims: &[SimSummary]) -> String {
    let mut out = String::from("## The expert data and the expert's score\n\nThe expert is D4RL's Q-iteration waypoint controller (gains 10 / −1) on our point-mass simulator. D4RL's ref_max is that controller's mean return in MuJoCo under its reference protocol (`maze2d_controller.py`: 100 episodes of one controller that, after the first episode, no longer replans), so run the same way on a correct simulator it scores near 100. The Table IV column \"expert\" replans for every episode and scores far higher.\n\n| maze | stream steps | paths (goal departures) | goals reached | expert score (D4RL's protocol, 100 episodes) | D4RL ref_min / ref_max |\n|---|---|---|---|---|---|\n");
    for s in sims {
        let (lo, hi) = s.maze.reference_returns();
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {:.1} ± {:.1} | {lo} / {hi} |",
            s.maze.name(),
            s.stream_steps,
            s.paths,
            s.goals_reached,
            s.expert_score,
            s.expert_score_se
        );
    }
    out.push('\n');
    out
}

fn table_four(rows: &[MetricRow], mazes: &[MazeKind], tasks: &[Task]) -> String {
    let mut out = String::from("## Table IV layout: normalised score (mean ± standard error over episodes)\n\n| maze | task | T-CFM N = 1 | DDPM N = 1 | T-CFM N = T | DDPM N = T | T | expert (same episodes) | retrieval | paper T-CFM N = 1 | paper diffusion N = 1 |\n|---|---|---|---|---|---|---|---|---|---|---|\n");
    for &k in mazes {
        let t = k.diffusion_steps() as i64;
        for &task in tasks {
            let paper =
                super::claims::paper(k, task).map_or(("–".into(), "–".into()), |p| (format!("{}", p[1].0), format!("{}", p[0].0)));
            let _ = writeln!(
                out,
                "| {} | {} | {} | {} | {} | {} | {t} | {} | {} | {} | {} |",
                k.name(),
                task.name(),
                cell(rows, k, task, "tcfm", 1, "main"),
                cell(rows, k, task, "ddpm", 1, "main"),
                cell(rows, k, task, "tcfm", t, "main"),
                cell(rows, k, task, "ddpm", t, "main"),
                cell(rows, k, task, "expert", 0, "main"),
                cell(rows, k, task, RETRIEVAL, 0, "main"),
                paper.0,
                paper.1
            );
        }
    }
    out.push_str("\nPlans inside walls: the share of the same episodes' plans whose path enters a wall square at some step, and the mean share of a plan's steps inside one (there the controller pushes against the wall):\n\n| maze | task | T-CFM N = 1 | DDPM N = 1 | T-CFM N = T | DDPM N = T | retrieval |\n|---|---|---|---|---|---|---|\n");
    for &k in mazes {
        let t = k.diffusion_steps() as i64;
        for &task in tasks {
            let share = |m: &str, n: i64| match (
                find(rows, k, task, m, n, "main", "through_wall_share"),
                find(rows, k, task, m, n, "main", "in_wall_step_share"),
            ) {
                (Some(a), Some(b)) => format!("{:.0} % of plans, {:.1} % of steps", 100.0 * a, 100.0 * b),
                _ => "–".into(),
            };
            let _ = writeln!(
                out,
                "| {} | {} | {} | {} | {} | {} | {} |",
                k.name(),
                task.name(),
                share("tcfm", 1),
                share("ddpm", 1),
                share("tcfm", t),
                share("ddpm", t),
                share(RETRIEVAL, 0)
            );
        }
    }
    out.push_str(
        "\nThe paper's whole Table IV is printed beside ours, with the published planners, under \"The paper's Table IV beside ours\".\n\n",
    );
    out
}

/// Each planner's score relative to the replanning expert's on the same episodes (100 = the
/// expert; the evaluation's `score_vs_expert` rows).
fn expert_relative_table(rows: &[MetricRow], mazes: &[MazeKind], tasks: &[Task]) -> String {
    let mut out = String::from(
        "## Scores relative to the expert (100 = the replanning expert on the same episodes)\n\n\
         Σ planner score / Σ expert score over the episodes both ran (paired by seed and episode), ± its standard error (delta method). \
         D4RL's normaliser is the expert under another protocol (no replanning after the first episode), so our scores of 150–216 on it cannot be read against the paper's; this ratio can.\n\n\
         | maze | task | T-CFM N = 1 | DDPM N = 1 | T-CFM N = T | DDPM N = T | retrieval | T-CFM N = 1, closed loop | DDPM N = 1, closed loop | episodes |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let (tcfm_loop, ddpm_loop) = (replanning_name("tcfm"), replanning_name("ddpm"));
    for &k in mazes {
        let t = k.diffusion_steps() as i64;
        for &task in tasks {
            let runs =
                [("tcfm", 1), ("ddpm", 1), ("tcfm", t), ("ddpm", t), (RETRIEVAL, 0), (tcfm_loop.as_str(), 1), (ddpm_loop.as_str(), 1)];
            let rel = runs.map(|(m, n)| find_se(rows, k, task, m, n, "main", "score_vs_expert"));
            if rel.iter().all(Option::is_none) {
                continue;
            }
            let cells = rel.map(|x| x.map_or("–".into(), |(r, se)| format!("{r:.1} ± {se:.1}")));
            // Pairs counted on T-CFM N = 1's episodes.
            let paired = rows
                .iter()
                .find(|r| {
                    r.key("maze") == k.name()
                        && r.key("task") == task.name()
                        && r.model == "tcfm"
                        && r.sampling_steps == 1
                        && r.metric == "score_vs_expert"
                })
                .and_then(|r| r.keys.get("episodes").and_then(|v| v.as_u64()))
                .unwrap_or(0);
            let _ = writeln!(out, "| {} | {} | {} | {paired} |", k.name(), task.name(), cells.join(" | "));
        }
    }
    out.push('\n');
    out
}

/// The mean score of some episodes (None for none).
fn mean_score(v: &[&EpisodeRow]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().map(|e| e.score).sum::<f64>() / v.len() as f64)
}

/// The distance bands of [`distance_table`]: moves through the maze from the start's cell to the goal's.
const BANDS: [(i64, i64); 5] = [(0, 3), (4, 7), (8, 11), (12, 15), (16, i64::MAX)];

/// Score by how far the goal lies from the start through the maze (one-step plans and the
/// expert, the main study's episodes): where a shortfall comes from.
fn distance_table(eps: &[EpisodeRow], mazes: &[MazeKind], tasks: &[Task]) -> String {
    let mut out = String::from(
        "## Score by the start's distance from the goal\n\nThe main study's episodes by how many moves the expert's grid path takes from the start's cell to the goal's cell: their mean score, and when the ball reached the goal's disc after following a one-step T-CFM plan. \
         A plan of H steps covers at most 0.05 H cells (the speed limit of 5 cells per second).\n\n\
         | maze | task | moves | episodes | expert | T-CFM N = 1 | DDPM N = 1 | T-CFM N = 1: steps to the goal (median of arrivals; arrived) | T-CFM N = 1, closed loop |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for &k in mazes {
        for &task in tasks {
            for (lo, hi) in BANDS {
                let band = |model: &str, n: i64| -> Vec<&EpisodeRow> {
                    eps.iter()
                        .filter(|e| {
                            e.maze == k && e.task == task && e.model == model && e.sampling_steps == n && (lo..=hi).contains(&e.maze_moves)
                        })
                        .collect()
                };
                let expert = band("expert", 0);
                if expert.is_empty() {
                    continue;
                }
                let mean = |v: &[&EpisodeRow]| mean_score(v).map_or("–".to_string(), |m| format!("{m:.1}"));
                let tcfm = band("tcfm", 1);
                let mut arrivals: Vec<i64> = tcfm.iter().filter_map(|e| e.steps_to_goal).collect();
                arrivals.sort_unstable();
                let arrived = if arrivals.is_empty() {
                    format!("– (0 of {})", tcfm.len())
                } else {
                    format!("{} ({} of {})", arrivals[arrivals.len() / 2], arrivals.len(), tcfm.len())
                };
                let moves = if hi == i64::MAX { format!("{lo}+") } else { format!("{lo}–{hi}") };
                let _ = writeln!(
                    out,
                    "| {} | {} | {moves} | {} | {} | {} | {} | {arrived} | {} |",
                    k.name(),
                    task.name(),
                    expert.len(),
                    mean(&expert),
                    mean(&tcfm),
                    mean(&band("ddpm", 1)),
                    mean(&band(&replanning_name("tcfm"), 1))
                );
            }
        }
    }
    out.push('\n');
    out
}

/// The planners of the sampling-steps study: ours, then the published ones (ablation mazes).
const STUDIED: [&str; 4] = ["tcfm", "ddpm", "tcfm_ref", "diffuser_ref"];

fn steps_table(rows: &[MetricRow], mazes: &[MazeKind]) -> String {
    let mut out = String::from("## Score against sampling steps (single goal, the first study episodes)\n\n| maze | model | N | score | ms per plan |\n|---|---|---|---|---|\n");
    for &k in mazes {
        for m in STUDIED {
            let mut ns: Vec<i64> = rows
                .iter()
                .filter(|r| r.key("maze") == k.name() && r.model == m && r.key("study") == "steps_study")
                .map(|r| r.sampling_steps)
                .collect();
            ns.dedup();
            for n in ns {
                let ms = find(rows, k, Task::Single, m, n, "steps_study", "seconds_per_plan")
                    .map_or("–".into(), |s| format!("{:.1}", s * 1e3));
                let _ = writeln!(out, "| {} | {m} | {n} | {} | {ms} |", k.name(), cell(rows, k, Task::Single, m, n, "steps_study"));
            }
        }
    }
    out.push('\n');
    out
}

/// The maze (walls as D4RL places them: 0.2 off the integer points), start, goal, and for each
/// (model, N) drawn its plan (dots) and the executed path (line). x right = column, y down = row.
fn maze_svg(e: &MapEpisode, which: &[(&str, usize)], title: &str) -> Result<String> {
    let maze = Maze::new(e.maze);
    let mut svg = String::new();
    {
        let side = 380u32;
        let (w, h) = (maze.cols as f64, maze.rows as f64);
        let scale = side as f64 / w.max(h);
        let root = SVGBackend::with_string(&mut svg, ((w * scale) as u32 + 10 + LEGEND_W, (h * scale) as u32 + 34)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (plot, side) = root.split_horizontally((w * scale) as u32 + 10);
        let mut chart = ChartBuilder::on(&plot)
            .caption(title, ("sans-serif", 12))
            .margin(5)
            .build_cartesian_2d(-0.7..(w - 0.7), (h - 0.7)..-0.7)
            .map_err(err)?;
        let walls: Vec<_> = (0..maze.rows as i64)
            .flat_map(|i| (0..maze.cols as i64).map(move |j| (i, j)))
            .filter(|&(i, j)| maze.is_wall(i, j))
            .map(|(i, j)| {
                Rectangle::new([(j as f64 - 0.7, i as f64 - 0.7), (j as f64 + 0.3, i as f64 + 0.3)], RGBColor(90, 90, 90).filled())
            })
            .collect();
        chart.draw_series(walls).map_err(err)?;
        let palette = Palette::new(&["tcfm", "ddpm", RETRIEVAL]);
        for (model, n) in which {
            let Some((_, _, plan, path)) = e.plans.iter().find(|p| p.0 == *model && p.1 == *n) else { continue };
            let col = palette.of(model);
            chart.draw_series(plan.iter().step_by(2).map(|p| Circle::new((p[1], p[0]), 1, col.filled()))).map_err(err)?;
            chart.draw_series(LineSeries::new(path.iter().map(|p| (p[1], p[0])), col.mix(0.7).stroke_width(2))).map_err(err)?;
        }
        chart.draw_series(std::iter::once(Circle::new((e.start[1], e.start[0]), 5, BLACK.filled()))).map_err(err)?;
        chart.draw_series(std::iter::once(TriangleMarker::new((e.goal[1], e.goal[0]), 7, RED.filled()))).map_err(err)?;
        let mut entries: Vec<(String, Mark)> = which
            .iter()
            .filter(|(m, n)| e.plans.iter().any(|p| p.0 == *m && p.1 == *n))
            .map(|(m, n)| (if *n == 0 { m.to_string() } else { format!("{m} N={n}") }, Mark::Line(palette.of(m))))
            .collect();
        entries.extend([("start".to_string(), Mark::Dot(BLACK)), ("goal".to_string(), Mark::Triangle(RED))]);
        side_legend(&side, &entries, 11)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// The report's charts per maze: score against sampling steps, and the map episodes' plans.
fn charts(mazes: &[MazeKind], rows: &[MetricRow], maps: &[MapEpisode]) -> Result<String> {
    let mut body = String::new();
    for &k in mazes.iter() {
        let _ = write!(body, "<h2>{}</h2>\n<div class=\"maps\">", k.name());
        let study: Vec<(String, Vec<(f64, f64)>)> = STUDIED
            .iter()
            .map(|model| {
                let pts = rows
                    .iter()
                    .filter(|r| r.key("maze") == k.name() && r.model == *model && r.key("study") == "steps_study" && r.metric == "score")
                    .map(|r| (r.sampling_steps as f64, r.value))
                    .collect();
                (model.to_string(), pts)
            })
            .filter(|(_, pts): &(String, Vec<(f64, f64)>)| !pts.is_empty())
            .collect();
        body.push_str(&line_chart(
            &format!("{}: score vs sampling steps", k.name()),
            "sampling steps (log)",
            "normalised score",
            &study,
            true,
            &Palette::new(&STUDIED),
        )?);
        for (i, e) in maps.iter().filter(|e| e.maze == k).enumerate() {
            body.push_str(&maze_svg(
                e,
                &[("tcfm", 1), ("ddpm", 1), (RETRIEVAL, 0)],
                &format!("{} episode {i}: one sampling step (and retrieval)", k.name()),
            )?);
            body.push_str(&maze_svg(
                e,
                &[("tcfm", 2), ("ddpm", 2)],
                &format!("{} episode {i}: plans after two sampling steps (Fig. 5)", k.name()),
            )?);
        }
        body.push_str("</div>\n");
    }
    Ok(body)
}

pub fn run(cfg: &PlanningConfig, ev: &Path, sim_dir: &Path, fingerprint: &str, out: &Path) -> Result<StageSummary> {
    let t0 = std::time::Instant::now();
    let mut s = StageSummary::new("report");
    let rows: Vec<MetricRow> = crate::engine::util::read_json(&ev.join("metrics.json"))?;
    let maps: Vec<MapEpisode> = crate::engine::util::read_json(&ev.join("maps.json"))?;
    let eps: Vec<EpisodeRow> = crate::engine::util::read_json(&ev.join("episodes.json"))?;
    let sims: Vec<SimSummary> = cfg
        .run
        .mazes
        .iter()
        .map(|m| crate::engine::util::read_json(&sim_dir.join(m.name()).join("summary.json")))
        .collect::<Result<_>>()?;
    s.rows_in = rows.len() as u64;
    let run_id = crate::engine::report::run_id(fingerprint);
    let (mazes, tasks) = (&cfg.run.mazes, &cfg.run.tasks);
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# Planning report `{run_id}`: Maze2D {} (simulated)\n",
        mazes.iter().map(|m| m.name()).collect::<Vec<_>>().join(", ")
    );
    let m = &cfg.models;
    let _ = writeln!(
        md,
        "Data: per maze one continuous stream of D4RL's expert (seed {}) on our point-mass simulator, segmented as Diffuser does (a path ends when the ball leaves the fixed goal's 0.5 disc); \
         up to {} training windows of H = 128 / 256 / 384 steps of [action | observation] per maze ({}), normalised per dimension to [−1, 1]; the last {} % of the paths are the validation split. \
         Evaluation: {} fresh episodes per maze and task (reset seeds from {}; none of them is in the data), one plan per episode with the start observation and [goal, 0, 0] pinned at its first and last step \
         (inpainting at every sampling step), followed open loop for 300 / 600 / 800 steps with action = (plan position − position) + (plan velocity − velocity); \
         score = 100 × (return − ref_min) / (ref_max − ref_min), mean ± standard error over the episodes.\n",
        cfg.data.seed,
        cfg.data.train_windows,
        cfg.data.windows.describe(),
        (cfg.data.val_share * 100.0).round(),
        cfg.evaluate.episodes,
        cfg.evaluate.seed,
    );
    let steps: Vec<String> = mazes.iter().map(|&k| format!("{} {}", k.name(), m.train_of(k).steps)).collect();
    let _ = writeln!(
        md,
        "Models: T-CFM and the Diffuser-style DDPM (x0 prediction, clipped; T = 64 / 256 / 256, strided DDIM below T) on the same unconditional U-Net ({:?} profile: dim {}, training steps {} of batch {}, lr {} {:?}); \
         each plan step's channels: {}; pinned at the ends: {}; T-CFM's network predicting {} ({}); {}. Diffuser trains 2 × 10⁶ steps of batch 64 at dim 32: our budget on 2 cores is a small fraction of that, and it shows where the scores fall short.\n",
        m.profile,
        m.unet.dim,
        steps.join(", "),
        m.train.batch_size * m.train.accumulate,
        m.train.lr,
        m.train.lr_schedule,
        m.context.describe(),
        m.pins.describe(),
        crate::engine::models::cfm::CfmPrediction::describe(m.cfm_prediction),
        if m.cfm_prediction == crate::engine::models::cfm::CfmPrediction::Velocity { "the reference" } else { "x1; the reference predicts the velocity, see ARCHITECTURE.md" },
        if m.one_step_share > 0.0 {
            format!("{:.0} % of the training draws at the time a one-step plan starts from (T-CFM t = 0, DDPM t = T − 1; the reference draws times uniformly, ARCHITECTURE.md)", 100.0 * m.one_step_share)
        } else {
            "training times drawn uniformly, as the reference".to_string()
        },
    );
    if cfg.evaluate.retrieval_k > 0 {
        let k = cfg.evaluate.retrieval_k;
        let _ = writeln!(
            md,
            "Baseline without a network (\"retrieval\"): each plan is {} of the train windows (cut as for training: {}; every one, not only the training subset, the validation paths excluded) whose first and last plan positions lie nearest the pinned start and goal (the larger of the two distances), pinned and followed as the planners' plans are. It shows what the expert's data already holds for these pins, with nothing learnt.\n",
            if k == 1 { "the one".to_string() } else { format!("the mean of the {k}") },
            cfg.data.windows.describe()
        );
    }
    let main = super::ablation::Settings::of(cfg);
    md.push_str(&findings(&rows, &eps, mazes, tasks, cfg.evaluate.replan_every));
    md.push_str(&super::claims::claims(&rows, &eps, mazes, tasks, main));
    md.push_str(&sim_table(&sims));
    md.push_str(&table_four(&rows, mazes, tasks));
    md.push_str(&super::claims::paper_table(&rows, mazes, tasks));
    md.push_str(&super::claims::ablation_table(&rows, mazes, tasks, main));
    md.push_str(&closed_loop_table(&rows, mazes, tasks, cfg.evaluate.replan_every));
    md.push_str(&expert_relative_table(&rows, mazes, tasks));
    md.push_str(&distance_table(&eps, mazes, tasks));
    md.push_str(&steps_table(&rows, mazes));
    let commit = git_commit();
    let _ = writeln!(md, "## Provenance\n\n- commit: `{}`\n- config: `provenance.json` (whole), profile {:?}\n- seeds: stream {}, training {}, evaluation episodes and sampling {}\n", commit.as_deref().unwrap_or("unknown"), m.profile, cfg.data.seed, m.train.seed, cfg.evaluate.seed);
    let body = charts(mazes, &rows, &maps)?;
    let prov = Provenance { run_id: run_id.clone(), created_at: crate::engine::util::now_iso(), commit, simulated: &sims, config: cfg };
    crate::engine::report::write_report(out, ev, "Planning report", &md, &body, None, &prov, cfg.run.reports_dir.as_deref(), &run_id)?;
    s.rows_out = rows.len() as u64;
    s.seconds = t0.elapsed().as_secs_f64();
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(maze: MazeKind, model: &str, n: i64, metric: &str, v: f64) -> MetricRow {
        super::super::evaluate::plan_row(maze, Task::Single, model, n as usize, 0, 100, "main", metric, v)
    }

    #[test]
    fn the_distance_table_averages_each_band_and_counts_arrivals() {
        let ep = |model: &str, n: i64, moves: i64, score: f64, arrived: Option<i64>| EpisodeRow {
            maze: MazeKind::Large,
            task: Task::Single,
            model: model.into(),
            sampling_steps: n,
            seed: 0,
            // One episode per start distance: the expert and the planners ran the same ones.
            episode: moves as u64,
            start_x: 1.0,
            start_y: 1.0,
            goal_x: 7.0,
            goal_y: 9.0,
            maze_moves: moves,
            score,
            steps_to_goal: arrived,
            plan_steps_in_wall: None,
        };
        let eps = vec![
            ep("expert", 0, 2, 200.0, Some(50)),
            ep("expert", 0, 9, 150.0, Some(300)),
            ep("expert", 0, 10, 130.0, Some(350)),
            ep("tcfm", 1, 2, 100.0, Some(400)),
            ep("tcfm", 1, 9, 80.0, Some(420)),
            ep("tcfm", 1, 10, -2.5, None),
            ep("tcfm", 256, 9, 1000.0, Some(1)),
            ep("ddpm", 1, 9, 60.0, Some(500)),
            // Closed loop: the expert's scores on all three (100 %), 100.8 above its open loop.
            ep("tcfm+replanning", 1, 2, 200.0, Some(60)),
            ep("tcfm+replanning", 1, 9, 150.0, Some(310)),
            ep("tcfm+replanning", 1, 10, 130.0, Some(360)),
        ];
        // Relative to the expert, paired by episode: T-CFM N = 1 scores 177.5 of the expert's 480
        // (36.98 %); the N = 256 row has one pair; DDPM's one episode pairs with 150.
        let mut rel = Vec::new();
        let planners = [("tcfm", crate::engine::models::Generative::Tcfm, 256), ("ddpm", crate::engine::models::Generative::Ddpm, 256)];
        super::super::evaluate::paired_rows(MazeKind::Large, Task::Single, 0, &planners, &eps, &mut rel);
        let r = expert_relative_table(&rel, &[MazeKind::Large], &[Task::Single]);
        assert!(
            r.contains("| large | single | 37.0 ± ") && r.contains("(100 = the replanning expert on the same episodes)\n\nΣ planner score"),
            "{r}"
        );
        assert!(r.contains("| 40.0 ± 0.0 | 666.7 ± 0.0 | – | – | 100.0 ± 0.0 | – | 3 |"), "{r}");
        let change = |m: &str| find(&rel, MazeKind::Large, Task::Single, "tcfm+replanning", 1, "replanning", m).unwrap();
        assert!((change("score_change") - (100.0 + 70.0 + 132.5) / 3.0).abs() < 1e-9);
        let loop_line = closed_loop_line(&rel, &eps, MazeKind::Large, Task::Single, 50).unwrap();
        assert!(
            loop_line.contains("every 50 control steps") && loop_line.contains("T-CFM scores 100.0 % of the expert (+100.8 ± "),
            "{loop_line}"
        );
        let (ratio, se, n) = super::super::evaluate::relative_to(
            &[((0, 0), 1.0), ((0, 1), 3.0), ((0, 2), 5.0)].into_iter().collect(),
            &[((0, 0), 2.0), ((0, 1), 2.0), ((0, 3), 9.0)].into_iter().collect(),
        )
        .unwrap();
        // Pairs (1, 2) and (3, 2): r = 4/4; d = (−1, 1), sd √2, SE = √2 / (√2 · 2) = 0.5.
        assert_eq!((n, ratio), (2, 1.0));
        assert!((se - 0.5).abs() < 1e-12, "{se}");
        assert!(
            super::super::evaluate::relative_to(&[((1, 1), 1.0)].into_iter().collect(), &[((2, 2), 1.0)].into_iter().collect()).is_none()
        );
        let t = distance_table(&eps, &[MazeKind::Large], &[Task::Single]);
        assert!(t.contains("| large | single | 0–3 | 1 | 200.0 | 100.0 | – | 400 (1 of 1) | 200.0 |"), "{t}");
        // N = 256 rows stay out of the one-step columns; a plan that never arrives is counted.
        assert!(t.contains("| large | single | 8–11 | 2 | 140.0 | 38.8 | 60.0 | 420 (1 of 2) | 140.0 |"), "{t}");
        assert!(!t.contains("| 4–7 |") && !t.contains("| 16+ |"), "empty bands are left out: {t}");
    }

    #[test]
    fn findings_say_whether_one_step_reaches_100_and_by_how_much_it_misses() {
        let mut rows = Vec::new();
        for (k, c1) in [(MazeKind::Umaze, 104.0), (MazeKind::Medium, 71.5)] {
            let t = k.diffusion_steps() as i64;
            for (m, n, v) in [("tcfm", 1, c1), ("ddpm", 1, 20.0), ("tcfm", t, 110.0), ("ddpm", t, 112.0)] {
                rows.push(row(k, m, n, "score", v));
                rows.push(row(k, m, n, "score_se", 2.0));
            }
        }
        let ep = |maze: MazeKind, score: f64, arrived: Option<i64>| EpisodeRow {
            maze,
            task: Task::Single,
            model: "tcfm".into(),
            sampling_steps: 1,
            seed: 0,
            episode: 0,
            start_x: 1.0,
            start_y: 1.0,
            goal_x: 1.0,
            goal_y: 2.0,
            maze_moves: 1,
            score,
            steps_to_goal: arrived,
            plan_steps_in_wall: Some(0),
        };
        let eps = vec![
            ep(MazeKind::Umaze, 110.0, Some(90)),
            ep(MazeKind::Medium, 120.0, Some(240)),
            ep(MazeKind::Medium, 100.0, Some(250)),
            ep(MazeKind::Medium, -5.0, None),
        ];
        let never = findings(&rows, &[ep(MazeKind::Medium, -5.0, None)], &[MazeKind::Medium], &[Task::Single], 0);
        assert!(
            never.contains("reached the goal in none of the 1 episodes (mean score -5.0)."),
            "no arrivals are not a mean of 0: {never}"
        );
        let f = findings(&rows, &eps, &[MazeKind::Umaze, MazeKind::Medium], &[Task::Single], 0);
        // Retrieval against one-step T-CFM is judged episode by episode.
        let mut with_r = rows.clone();
        with_r.push(row(MazeKind::Medium, RETRIEVAL, 0, "score", 80.0));
        let on = |scores: [f64; 3]| {
            let mut e = eps.clone();
            for (i, sc) in scores.into_iter().enumerate() {
                e.push(EpisodeRow {
                    model: RETRIEVAL.into(),
                    sampling_steps: 0,
                    score: sc,
                    episode: i as u64,
                    ..ep(MazeKind::Medium, 0.0, None)
                });
            }
            for (i, x) in e.iter_mut().filter(|x| x.maze == MazeKind::Medium && x.model == "tcfm").enumerate() {
                x.episode = i as u64;
            }
            findings(&with_r, &e, &[MazeKind::Medium], &[Task::Single], 0)
        };
        let ahead = on([130.0, 111.0, 6.0]);
        assert!(ahead.contains("scores 80.0: 10.7 ± 0.3 more than one-step T-CFM on the same episodes"), "{ahead}");
        let level = on([110.0, 115.0, -5.0]);
        assert!(level.contains("level with one-step T-CFM (+1.7 ± "), "{level}");
        let behind = on([100.0, 90.0, -15.0]);
        assert!(behind.contains("less than one-step T-CFM on the same episodes: the network does better"), "{behind}");
        assert!(f.contains("reached the goal in all 1 episodes"), "{f}");
        assert!(f.contains("reached the goal in 2 of 3 episodes; those scored 110.0 on average, the remaining 1 scored -5.0."), "{f}");
        assert!(f.contains("umaze single: T-CFM with one sampling step scores 104.0 (**meets**"), "{f}");
        assert!(
            f.contains("medium single: T-CFM with one sampling step scores 71.5 (falls **short** of the target of 100 by 28.5)"),
            "{f}"
        );
        assert!(
            f.contains("T-CFM 106.7, Diffuser 50.7 (on D4RL's normaliser under MuJoCo; ours: -2.7 and -30.7 from them)"),
            "the paper's U-Maze pair: {f}"
        );
        assert!(f.contains("T-CFM 112.2, Diffuser 21.7"), "the paper's Medium pair: {f}");
        let t = table_four(&rows, &[MazeKind::Umaze], &[Task::Single]);
        assert!(t.contains("| umaze | single | 104.0 ± 2.0 | 20.0 ± 2.0 | 110.0 ± 2.0 | 112.0 ± 2.0 | 64 |"), "{t}");
    }
}
