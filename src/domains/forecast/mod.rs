//! Aircraft trajectory forecasting on OpenSky data: ingest → clean → segment → resample → window.

use std::path::PathBuf;

use anyhow::{bail, Result};

use super::{Domain, Outcome, RunOptions};
use crate::config::ForecastConfig;
use crate::ingest::source::collect_sources;
use crate::pipeline::StageRunner;
use crate::stages::{self, window::SPLITS};
use crate::store::Store;

pub struct Forecast;

pub const STAGES: &[&str] = &["ingest", "clean", "segment", "resample", "window", "train", "evaluate", "report"];

/// Config from `--config`, else `pipelines/forecast.toml` when present, else the defaults;
/// then the command line's `--store`, `--input` and `--workdir` win.
pub fn resolve_config(opts: &RunOptions) -> Result<ForecastConfig> {
    let default_path = PathBuf::from("pipelines/forecast.toml");
    let mut cfg = match &opts.config {
        Some(p) => ForecastConfig::load(p)?,
        None if default_path.is_file() => ForecastConfig::load(&default_path)?,
        None => ForecastConfig::default(),
    };
    if let Some(s) = &opts.store {
        cfg.run.store = Some(s.clone());
    }
    if !opts.input.is_empty() {
        cfg.run.input = opts.input.clone();
        cfg.run.store = None;
    }
    if let Some(w) = &opts.workdir {
        cfg.run.workdir = w.clone();
    }
    if let Some(p) = &opts.profile {
        anyhow::ensure!(matches!(p.as_str(), "quick" | "paper"), "unknown profile {p:?} (quick or paper)");
        cfg.models = crate::models::tcfm::ModelsConfig::profile(p);
    }
    if let Some(n) = opts.seeds {
        cfg.evaluate.seeds = n;
    }
    cfg.validate()?;
    Ok(cfg)
}

impl Domain for Forecast {
    fn name(&self) -> &'static str {
        "forecast"
    }
    fn about(&self) -> &'static str {
        "aircraft trajectory forecasting on OpenSky ADS-B state vectors"
    }
    fn stages(&self) -> &'static [&'static str] {
        STAGES
    }

    fn run(&self, opts: &RunOptions) -> Result<Outcome> {
        let cfg = resolve_config(opts)?;
        let until = match &opts.until {
            None => STAGES.len() - 1,
            Some(u) => match STAGES.iter().position(|s| s == u) {
                Some(i) => i,
                None => bail!("unknown stage {u:?} for --until; stages: {}", STAGES.join(", ")),
            },
        };
        run_etl(&cfg, until, opts)
    }
}

/// Runs the ETL stages up to index `until` of [`STAGES`].
pub fn run_etl(cfg: &ForecastConfig, until: usize, opts: &RunOptions) -> Result<Outcome> {
    let mut outcome = Outcome::default();
    run_etl_into(cfg, until, opts, &mut outcome)?;
    Ok(outcome)
}

fn run_etl_into(cfg: &ForecastConfig, until: usize, opts: &RunOptions, outcome: &mut Outcome) -> Result<()> {
    let workdir = cfg.run.workdir.clone();
    std::fs::create_dir_all(&workdir)?;
    let runner = StageRunner { workdir: workdir.clone(), force: opts.force, quiet: opts.quiet };

    // ingest: either the given store, or the inputs into <workdir>/store (idempotent by content hash).
    let store = match &cfg.run.store {
        Some(s) => Store::open_existing(s)?,
        None => {
            let store = Store::open(&workdir.join("store"))?;
            let files = collect_sources(&cfg.run.input)?;
            if files.is_empty() {
                bail!("no OpenSky files found under {:?}", cfg.run.input);
            }
            let _lock = store.lock()?;
            let s = store.ingest_files(&files, opts.progress)?;
            if !opts.quiet {
                println!("{}", s.line());
            }
            for (f, why) in &s.files_failed {
                eprintln!("warning: skipped {f}: {why}");
            }
            outcome.skipped_inputs += s.files_failed.len();
            store
        }
    };
    if until == 0 {
        return Ok(());
    }
    let store_fp = store.fingerprint()?;

    let clean_out = runner.dir("clean").join("states.parquet");
    let clean = runner.run("clean", &[&store_fp, &ForecastConfig::section_json(&cfg.clean), &cfg.segment.max_gap_s.to_string()], &[clean_out.clone()], |_| {
        stages::clean::run(&store, &cfg.clean, &cfg.segment, &clean_out, opts.progress)
    })?;
    if until == 1 {
        return Ok(());
    }
    let seg_out = runner.dir("segment").join("points.parquet");
    let min_dur = cfg.min_flight_duration_s();
    let segment = runner.run("segment", &[&clean.fingerprint, &ForecastConfig::section_json(&cfg.segment), &min_dur.to_string()], &[seg_out.clone()], |_| {
        stages::segment::run(&clean_out, &cfg.segment, min_dur, &seg_out)
    })?;
    if until == 2 {
        return Ok(());
    }
    let rs_dir = runner.dir("resample");
    let resample = runner.run(
        "resample",
        &[&segment.fingerprint, &ForecastConfig::section_json(&cfg.resample)],
        &[rs_dir.join("points.parquet"), rs_dir.join("flights.parquet")],
        |d| stages::resample::run(&seg_out, &cfg.resample, d),
    )?;
    if until == 3 {
        return Ok(());
    }
    let win_dir = runner.dir("window");
    let mut outs: Vec<PathBuf> = SPLITS.iter().map(|s| win_dir.join(format!("{s}.parquet"))).collect();
    outs.push(win_dir.join("metadata.json"));
    // A committed split file counts by its content, not its name.
    let split_sha = match &cfg.window.split_file {
        Some(p) => crate::util::sha256_file(p).map_err(|e| anyhow::anyhow!("window.split_file {}: {e}", p.display()))?,
        None => String::new(),
    };
    let window = runner.run("window", &[&resample.fingerprint, &ForecastConfig::section_json(&cfg.window), &ForecastConfig::section_json(&cfg.resample), &split_sha], &outs, |d| {
        stages::window::run(&rs_dir, cfg, &store_fp, d)
    })?;
    if until == 4 {
        return Ok(());
    }
    let train_dir = runner.dir("train");
    let train = runner.run("train", &[&window.fingerprint, &ForecastConfig::section_json(&cfg.models.training_part())], &[crate::models::train::model_path(&train_dir.join("tcfm")), crate::models::train::model_path(&train_dir.join("ddpm")), train_dir.join("flightbert/model.bpk")], |d| {
        stages::train::run(&win_dir, &cfg.models, d, opts.progress)
    })?;
    if until == 5 {
        return Ok(());
    }
    let ev_dir = runner.dir("evaluate");
    let evaluate = runner.run(
        "evaluate",
        &[&train.fingerprint, &ForecastConfig::section_json(&cfg.evaluate)],
        &[ev_dir.join("metrics.parquet"), ev_dir.join("metrics.json")],
        |d| stages::evaluate::run(&win_dir, &train_dir, cfg, d),
    )?;
    if until == 6 {
        return Ok(());
    }
    let rep_dir = runner.dir("report");
    let fp = evaluate.fingerprint.clone();
    runner.run("report", &[&evaluate.fingerprint, &cfg.run.reports_dir.to_string_lossy()], &[rep_dir.join("report.md")], |d| {
        stages::report::run(&ev_dir, &win_dir, cfg, &store_fp, &fp, &cfg.run.reports_dir, d)
    })?;
    Ok(())
}

