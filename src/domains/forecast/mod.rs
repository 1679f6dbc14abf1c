//! Aircraft trajectory forecasting on OpenSky data: ingest → clean → segment → resample → window
//! → train → evaluate → report.

pub mod config;
pub mod data;
pub mod metrics;
pub mod models;
pub mod predict;
pub mod serve;
pub mod stages;

use std::path::PathBuf;

use anyhow::{bail, Result};

use crate::engine::domain::{Domain, Outcome, RunOptions};
use crate::engine::pipeline::{Stage, StageCall, StageResult, StageRunner};
use crate::engine::stage::StageSummary;
use crate::opensky::source::collect_sources;
use crate::opensky::store::Store;
use config::ForecastConfig;
use stages::window::SPLITS;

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
        let own = cfg.models.profile;
        crate::engine::models::Profile::apply(p, &mut cfg.models, own, crate::domains::forecast::models::tcfm::ModelsConfig::profile)?;
    }
    if let Some(m) = &opts.models {
        // Models trained elsewhere: none of this store's flights were trained on, so all count.
        cfg.run.models = Some(m.clone());
        cfg.evaluate.split = crate::domains::forecast::config::EvalSplit::All;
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
        if let Some(src) = &cfg.run.models {
            // Fail before the ETL, and never into the models' own workdir.
            stages::train::check_adoptable(src, &cfg)?;
        }
        let ctx = Ctx { cfg, opts: opts.clone(), store: std::cell::OnceCell::new(), outcome: std::cell::Cell::new(Outcome::default()) };
        crate::engine::pipeline::run_domain(&stages(), &ctx, &ctx.cfg.run.workdir, opts)?;
        Ok(ctx.outcome.get())
    }
}

/// What every stage reads: the resolved config, the command line, the raw store once ingest
/// has opened it, and how the run ended so far (skipped input files).
struct Ctx {
    cfg: ForecastConfig,
    opts: RunOptions,
    store: std::cell::OnceCell<(Store, String)>,
    outcome: std::cell::Cell<Outcome>,
}

impl Ctx {
    /// The raw store and its fingerprint (ingest runs first, so it is there).
    fn store(&self) -> Result<&(Store, String)> {
        self.store.get().ok_or_else(|| anyhow::anyhow!("the ingest stage did not run"))
    }
}

/// Ingest: either the given store, or the inputs into <workdir>/store (idempotent by content
/// hash). Its fingerprint is the store's.
fn ingest_stage(c: &Ctx) -> Result<StageResult> {
    let (cfg, opts) = (&c.cfg, &c.opts);
    let store = match &cfg.run.store {
        Some(s) => Store::open_existing(s)?,
        None => {
            let store = Store::open(&cfg.run.workdir.join("store"))?;
            let sources = collect_sources(&cfg.run.input)?;
            if sources.files.is_empty() {
                bail!("no OpenSky files found under {:?}", cfg.run.input);
            }
            let _lock = store.lock()?;
            let mut s = store.ingest_files(&sources.files, opts.progress)?;
            s.add_skipped(sources.skipped);
            if !opts.quiet {
                println!("{}", s.line());
            }
            for (f, why) in &s.files_failed {
                eprintln!("warning: skipped {f}: {why}");
            }
            c.outcome.set(Outcome { skipped_inputs: c.outcome.get().skipped_inputs + s.files_failed.len() });
            store
        }
    };
    let fingerprint = store.fingerprint()?;
    let _ = c.store.set((store, fingerprint.clone()));
    Ok(StageResult { fingerprint, summary: StageSummary::new("ingest"), skipped: false })
}

/// The aircraft stages in run order ([`STAGES`]), each fingerprinted by its upstream's
/// fingerprint and its own config section.
fn stages() -> Vec<Stage<'static, Ctx>> {
    vec![
        Stage::new("ingest", |c: &Ctx, _: &StageRunner, _: &StageCall| ingest_stage(c)),
        Stage::new("clean", |c: &Ctx, r: &StageRunner, s: &StageCall| {
            let (cfg, store) = (&c.cfg, &c.store()?.0);
            r.run(
                s.name,
                &[s.upstream, &ForecastConfig::section_json(&cfg.clean), &cfg.segment.max_gap_s.to_string()],
                &[r.dir(s.name).join("_parts.json")],
                |d| stages::clean::run(store, &cfg.clean, &cfg.segment, d, !c.opts.force, c.opts.progress),
            )
        }),
        Stage::new("segment", |c: &Ctx, r: &StageRunner, s: &StageCall| {
            let min_dur = c.cfg.min_flight_duration_s();
            r.run(
                s.name,
                &[s.upstream, &ForecastConfig::section_json(&c.cfg.segment), &min_dur.to_string()],
                &[r.dir(s.name).join("_parts.json")],
                |d| stages::segment::run(&r.dir("clean"), &c.cfg.segment, min_dur, d, !c.opts.force),
            )
        }),
        Stage::new("resample", |c: &Ctx, r: &StageRunner, s: &StageCall| {
            let dir = r.dir(s.name);
            r.run(
                s.name,
                &[s.upstream, &ForecastConfig::section_json(&c.cfg.resample)],
                &[dir.join("points.parquet"), dir.join("flights.parquet")],
                |d| stages::resample::run(&stages::segment::part_files(&r.dir("segment"), "points")?, &c.cfg.resample, d),
            )
        }),
        Stage::new("window", |c: &Ctx, r: &StageRunner, s: &StageCall| {
            let (cfg, rs_dir, dir) = (&c.cfg, r.dir("resample"), r.dir(s.name));
            let mut outs: Vec<PathBuf> = SPLITS.iter().map(|sp| dir.join(format!("{sp}.parquet"))).collect();
            outs.push(dir.join("metadata.json"));
            // A committed split file counts by its content, not its name.
            let split_sha = match &cfg.window.split_file {
                Some(p) => crate::engine::util::sha256_file(p).map_err(|e| anyhow::anyhow!("window.split_file {}: {e}", p.display()))?,
                None => String::new(),
            };
            let store_fp = &c.store()?.1;
            r.run(
                s.name,
                &[s.upstream, &ForecastConfig::section_json(&cfg.window), &ForecastConfig::section_json(&cfg.resample), &split_sha],
                &outs,
                |d| stages::window::run(&rs_dir, cfg, store_fp, d),
            )
        }),
        Stage::new("train", |c: &Ctx, r: &StageRunner, s: &StageCall| {
            let (win_dir, dir) = (r.dir("window"), r.dir(s.name));
            let trained = |d: &std::path::Path| {
                [
                    crate::engine::models::train::model_path(&d.join("tcfm")),
                    crate::engine::models::train::model_path(&d.join("ddpm")),
                    d.join("flightbert/model.bpk"),
                ]
            };
            let outs = trained(&dir);
            if let Some(src) = &c.cfg.run.models {
                // `pipeline evaluate`: the models of another run, fingerprinted by their content.
                let (train, window) = stages::train::trained_run(src)?;
                let store_fp = &c.store()?.1;
                if stages::train::metadata(&window).is_ok_and(|m| &m.store_fingerprint == store_fp) {
                    tracing::warn!(
                        "{}: this is the store those models were trained on, so every-window scores include their training flights",
                        src.display()
                    );
                }
                let mut hashes = Vec::new();
                for f in stages::train::trained_files(&train, &window) {
                    hashes.push(crate::engine::util::sha256_file(&f).map_err(|e| anyhow::anyhow!("{}: {e}", f.display()))?);
                }
                let config = ForecastConfig::section_json(&c.cfg.models.training_part());
                return r.run(s.name, &[s.upstream, "adopt", &hashes.join(","), &config], &outs, |d| stages::train::adopt(src, &c.cfg, d));
            }
            // Evaluation settings are not part of training: changing them retrains nothing.
            let mut inputs = vec![s.upstream.to_string(), ForecastConfig::section_json(&c.cfg.models.training_part())];
            // A fitted spread (or mean) is fitted on K samples per validation window.
            if c.cfg.models.spread != models::spread::Spread::None || c.cfg.models.mean_toward != models::spread::MeanToward::None {
                inputs.push(format!("spread_k={}", c.cfg.evaluate.k));
            }
            let inputs: Vec<&str> = inputs.iter().map(String::as_str).collect();
            // A lost replica trains again like a lost replica 0.
            let outs: Vec<PathBuf> =
                (0..c.cfg.models.replicas).flat_map(|i| trained(&crate::engine::models::card::replica_dir(&dir, i))).collect();
            r.run(s.name, &inputs, &outs, |d| stages::train::run(&win_dir, &c.cfg.models, c.cfg.evaluate.k, d, c.opts.progress))
        }),
        Stage::new("evaluate", |c: &Ctx, r: &StageRunner, s: &StageCall| {
            let (win_dir, train_dir, dir) = (r.dir("window"), r.dir("train"), r.dir(s.name));
            // How FlightBERT-style's bits are read is not part of its training where no
            // validation chose its weights (`FlightBertConfig::training_part`), so it is here.
            let decode = ForecastConfig::section_json(&c.cfg.models.flightbert.decode);
            r.run(
                s.name,
                &[s.upstream, &ForecastConfig::section_json(&c.cfg.evaluate), &decode],
                &[dir.join("metrics.parquet"), dir.join("metrics.json")],
                |d| stages::evaluate::run(&win_dir, &train_dir, &c.cfg, d),
            )
        }),
        Stage::new("report", |c: &Ctx, r: &StageRunner, s: &StageCall| {
            let (ev_dir, win_dir) = (r.dir("evaluate"), r.dir("window"));
            let store_fp = &c.store()?.1;
            // The steps each model was trained for (patience may stop it before `steps`).
            let trained = r.summary("train").map(|t| t.counts).unwrap_or_default();
            r.run(
                s.name,
                &[
                    s.upstream,
                    &c.cfg.run.reports_dir.as_deref().map(|d| d.to_string_lossy()).unwrap_or_default(),
                    &ForecastConfig::section_json(&c.cfg.report),
                ],
                &[r.dir(s.name).join("report.md")],
                |d| stages::report::run(&ev_dir, &win_dir, &c.cfg, &trained, store_fp, s.upstream, c.cfg.run.reports_dir.as_deref(), d),
            )
        }),
    ]
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_declared_stages_are_the_listed_ones() {
        assert_eq!(super::stages().iter().map(|s| s.name).collect::<Vec<_>>(), super::STAGES);
    }
}
