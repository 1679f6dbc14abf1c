//! The `pipeline` command line. Exit status: 0 done, 1 error, 2 done but some input files were
//! skipped (named on stderr).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};

use crate::domains::{self, RunOptions};
use crate::ingest::api::{self, ApiOptions, Credentials, Poller};
use crate::ingest::source::collect_sources;
use crate::store::Store;

#[derive(Parser, Debug)]
#[command(name = "pipeline", version, about = "OpenSky ADS-B → T-CFM trajectory forecasting pipeline")]
pub struct Cli {
    /// Print only errors and the final summaries.
    #[arg(short, long, global = true)]
    quiet: bool,
    /// Hide progress bars (they are hidden anyway when stderr is not a terminal).
    #[arg(long, global = true)]
    no_progress: bool,
    /// Write this process's peak resident memory (bytes) to FILE on exit (used by `bench`).
    #[arg(long, global = true, hide = true)]
    peak_mem_file: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Ingest OpenSky data into a raw store.
    #[command(subcommand)]
    Ingest(IngestCmd),
    /// Run a pipeline's stages in order (skipping those whose inputs and config did not change).
    Run(RunArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(BenchCmd),
    /// List pipelines and their stages.
    List,
    /// SQL (polars) over a workdir's parquet artefacts and the raw store; `--tables` lists them.
    Query {
        /// The SQL, e.g. "select model, avg(value) from metrics group by model".
        #[arg(required_unless_present = "tables")]
        sql: Option<String>,
        /// A pipeline's work folder (default: the forecast job's); its store/ is the `store` table.
        #[arg(long, default_value = "work/forecast")]
        workdir: PathBuf,
        /// A raw store to query as `store` (default: <workdir>/store when there is one).
        #[arg(long)]
        store: Option<PathBuf>,
        /// Write the result to FILE (.csv or .parquet) instead of printing it.
        #[arg(long)]
        out: Option<PathBuf>,
        /// List the tables and the files behind them, then stop.
        #[arg(long)]
        tables: bool,
    },
    /// Score a trained forecast run's models on another store's windows (all of them), e.g.
    /// models trained on one month judged on the next; the ETL runs on that store first.
    Evaluate {
        /// The trained run: a forecast workdir (or its train/ folder), e.g. work/forecast.
        #[arg(long)]
        model: PathBuf,
        /// The raw store whose windows are scored.
        #[arg(long, conflicts_with = "input", required_unless_present = "input")]
        store: Option<PathBuf>,
        /// Or files/folders of OpenSky data, ingested into <workdir>/store first.
        #[arg(long, num_args = 1..)]
        input: Vec<PathBuf>,
        /// Where this evaluation's stages and report go (not the models' workdir).
        #[arg(long, default_value = "work/forecast-evaluate")]
        workdir: PathBuf,
        /// The config the models were trained with (default: pipelines/forecast.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        seeds: Option<u64>,
        #[arg(long)]
        force: bool,
    },
    /// Forecast from a history with a trained model (JSON on stdout).
    Predict {
        /// A trained model folder, e.g. work/forecast/train/tcfm.
        #[arg(long)]
        model: PathBuf,
        /// CSV with columns lon,lat,alt_m (oldest first, one row per grid step) or JSON
        /// {"history": [[lon, lat, alt_m], ...]}.
        #[arg(long)]
        history: PathBuf,
        #[arg(long, default_value_t = 10)]
        k: usize,
        /// Sampling steps (default: the model's evaluation setting).
        #[arg(long)]
        steps: Option<usize>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value = "flex")]
        device: String,
    },
}

#[derive(Subcommand, Debug)]
enum IngestCmd {
    /// Historical dumps: files or folders of states_*.csv.tar, *.csv.gz, *.csv (and saved REST *.json).
    Dump {
        #[arg(required = true)]
        paths: Vec<PathBuf>,
        #[arg(long)]
        store: PathBuf,
    },
    /// Poll the live REST API `/api/states/all`.
    Api(ApiArgs),
}

#[derive(Args, Debug)]
struct ApiArgs {
    #[arg(long)]
    store: PathBuf,
    /// Bounding box LAMIN,LOMIN,LAMAX,LOMAX in degrees.
    #[arg(long, value_parser = parse_bbox, allow_hyphen_values = true)]
    bbox: Option<[f64; 4]>,
    /// Restrict to these aircraft (repeatable).
    #[arg(long)]
    icao24: Vec<String>,
    /// Seconds between polls (OpenSky resolution: 10 s anonymous, 5 s authenticated).
    #[arg(long, default_value_t = 10.0)]
    every: f64,
    /// Number of snapshots; 0 polls until stopped.
    #[arg(long, default_value_t = 1)]
    count: u64,
    #[arg(long, default_value = api::DEFAULT_API_URL)]
    api_url: String,
    #[arg(long, default_value = api::DEFAULT_TOKEN_URL, env = "OPENSKY_TOKEN_URL")]
    token_url: String,
    /// Never spend more than this many API credits in this job.
    #[arg(long)]
    credits: Option<u64>,
    /// Ingest spooled snapshots into parquet every N snapshots.
    #[arg(long, default_value_t = 30)]
    flush_every: usize,
    /// Per-request timeout in seconds.
    #[arg(long, default_value_t = 30.0)]
    timeout: f64,
    /// First retry delay in milliseconds (doubles per failure, capped at 120 s).
    #[arg(long, default_value_t = 1000)]
    backoff_ms: u64,
    /// Retries of a failed snapshot request before giving up (so at most N + 1 attempts).
    #[arg(long, default_value_t = 8)]
    max_retries: u32,
}

#[derive(Args, Debug)]
struct RunArgs {
    /// Pipeline name (see `pipeline list`).
    domain: String,
    #[arg(long)]
    config: Option<PathBuf>,
    /// Read this existing raw store instead of ingesting inputs.
    #[arg(long, conflicts_with = "input")]
    store: Option<PathBuf>,
    /// Files or folders to ingest into <workdir>/store first.
    #[arg(long, num_args = 1..)]
    input: Vec<PathBuf>,
    #[arg(long)]
    workdir: Option<PathBuf>,
    /// Stop after this stage.
    #[arg(long)]
    until: Option<String>,
    /// Re-run every stage even when up to date.
    #[arg(long)]
    force: bool,
    /// Model sizes and steps: "quick" (default; minutes on 2 cores), "standard" (quick's networks
    /// trained until validation stops improving: about an hour for forecast) or "paper" (the reference's).
    #[arg(long)]
    profile: Option<String>,
    /// Evaluation seeds (results are mean ± std over them).
    #[arg(long)]
    seeds: Option<u64>,
    /// Tracking: which dataset(s), low, medium, high or all (default: the config's, all three).
    #[arg(long)]
    dataset: Option<String>,
    /// Planning: which maze(s), umaze, medium, large or all (default: the config's, all three).
    #[arg(long, conflicts_with = "dataset")]
    maze: Option<String>,
    /// Planning: evaluate Multi2D only (a random goal per episode) instead of the config's tasks.
    #[arg(long)]
    multi_task: bool,
}

#[derive(Subcommand, Debug)]
enum BenchCmd {
    /// ingest → window on a data set; prints wall time, rows/s and peak memory.
    Etl {
        #[arg(long, num_args = 1.., default_value = "../shared/data/opensky/paris")]
        input: Vec<PathBuf>,
        /// Replicate the input N times (shifted by whole weeks) to see how memory scales.
        #[arg(long, default_value_t = 1)]
        scale: usize,
        #[arg(long, default_value_t = 3)]
        repeat: usize,
    },
    /// One training step and 1-/100-step sampling of T-CFM at the paper's size.
    Models {
        #[arg(long, default_value = "flex")]
        device: String,
        #[arg(long, default_value_t = 5)]
        repeat: usize,
        /// U-Net width (32: the paper's size; the quick profile uses 16).
        #[arg(long, default_value_t = 32)]
        dim: usize,
        /// Only the fused training step (for profiling it).
        #[arg(long)]
        fused_training_only: bool,
        /// The PyTorch reference (`bench_torch_ref.py`), run beside ours when a python with torch
        /// is found ($TCFM_TORCH_PYTHON, ~/.cache/torchenv/bin/python, python3).
        #[arg(long, default_value = "../shared/tools/bench_torch_ref.py")]
        torch_ref: PathBuf,
    },
    /// Prisoner Escape episodes simulated per second (one dataset's 300 train + 100 test episodes).
    Tracking {
        #[arg(long, default_value = "data/prisoner/forest.png")]
        terrain: PathBuf,
        /// Detection factor (3, 4 or 7 for Low, Medium, High).
        #[arg(long, default_value_t = 4.0)]
        detection_factor: f64,
        #[arg(long, default_value_t = 400)]
        episodes: u64,
    },
}

fn parse_bbox(s: &str) -> Result<[f64; 4], String> {
    let v: Vec<f64> = s.split(',').map(|p| p.trim().parse::<f64>()).collect::<Result<_, _>>().map_err(|e| format!("bbox: {e}"))?;
    if v.len() != 4 {
        return Err("bbox needs four numbers LAMIN,LOMIN,LAMAX,LOMAX".into());
    }
    if v[0] >= v[2] || v[1] >= v[3] {
        return Err("bbox: LAMIN must be < LAMAX and LOMIN < LOMAX".into());
    }
    Ok([v[0], v[1], v[2], v[3]])
}

pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let filter = if cli.quiet { "warn" } else { "info" };
    let _ = tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_env("PIPELINE_LOG").unwrap_or_else(|_| filter.into()))
        .with_writer(std::io::stderr)
        // Colour codes only for a person at a terminal: cron mail and log files get plain text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false)
        .without_time()
        .try_init();
    let peak_file = cli.peak_mem_file.clone();
    let code = match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    };
    if let Some(p) = peak_file {
        let _ = std::fs::write(p, crate::util::peak_rss_bytes().unwrap_or(0).to_string());
    }
    code
}

fn run(cli: Cli) -> Result<ExitCode> {
    let progress = !cli.no_progress && !cli.quiet;
    match cli.command {
        Command::Ingest(IngestCmd::Dump { paths, store }) => {
            let files = collect_sources(&paths)?;
            let store = Store::open(&store)?;
            let _lock = store.lock()?;
            let s = store.ingest_files(&files, progress)?;
            println!("{}", s.line());
            for (f, why) in &s.files_failed {
                eprintln!("warning: skipped {f}: {why}");
            }
            Ok(if s.files_failed.is_empty() { ExitCode::SUCCESS } else { ExitCode::from(2) })
        }
        Command::Ingest(IngestCmd::Api(a)) => {
            let store = Store::open(&a.store)?;
            let _lock = store.lock()?;
            let opts = ApiOptions {
                api_url: a.api_url,
                token_url: a.token_url,
                bbox: a.bbox,
                icao24: a.icao24,
                every: Duration::from_secs_f64(a.every.max(0.0)),
                count: (a.count > 0).then_some(a.count),
                credits: a.credits,
                flush_every: a.flush_every,
                timeout: Duration::from_secs_f64(a.timeout.max(0.001)),
                backoff: Duration::from_millis(a.backoff_ms),
                max_backoff: Duration::from_secs(120),
                max_retries: a.max_retries,
                credentials: Credentials::from_env(),
                show_progress: progress,
            };
            if opts.credentials.is_none() {
                tracing::info!("OPENSKY_CLIENT_ID/OPENSKY_CLIENT_SECRET not set: polling anonymously");
            }
            let mut poller = Poller::new(&store, opts)?;
            let result = poller.run();
            if result.is_err() {
                // What was stored and the credits spent, also when the poller gave up.
                println!("{}", poller.summary.line());
            }
            let s = result.context("polling the OpenSky REST API")?;
            println!("{}", s.line());
            Ok(ExitCode::SUCCESS)
        }
        Command::Run(r) => {
            let domain = domains::find(&r.domain)?;
            let opts = RunOptions {
                config: r.config,
                store: r.store,
                input: r.input,
                workdir: r.workdir,
                until: r.until,
                force: r.force,
                quiet: cli.quiet,
                progress,
                profile: r.profile,
                seeds: r.seeds,
                dataset: r.dataset.or(r.maze),
                multi_task: r.multi_task,
                models: None,
            };
            let outcome = domain.run(&opts)?;
            // 2: done, but some input files were skipped (each named on stderr), as the README says.
            Ok(if outcome.skipped_inputs == 0 { ExitCode::SUCCESS } else { ExitCode::from(2) })
        }
        Command::Bench(BenchCmd::Etl { input, scale, repeat }) => {
            crate::bench::etl(&input, scale, repeat)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench(BenchCmd::Tracking { terrain, detection_factor, episodes }) => {
            crate::domains::tracking::bench(&terrain, detection_factor, episodes)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench(BenchCmd::Models { device, repeat, dim, fused_training_only, torch_ref }) => {
            let ours = crate::bench::models(&device, repeat, dim, fused_training_only)?;
            if !fused_training_only {
                crate::bench::beside_torch(&ours, &torch_ref, dim, repeat);
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Predict { model, history, k, steps, seed, device } => {
            let out = crate::predict::predict(&model, &history, k, steps, seed, &device)?;
            println!("{}", serde_json::to_string_pretty(&out)?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Evaluate { model, store, input, workdir, config, seeds, force } => {
            let opts = RunOptions { config, store, input, workdir: Some(workdir), force, quiet: cli.quiet, progress, seeds, models: Some(model), ..RunOptions::default() };
            let outcome = domains::Domain::run(&domains::forecast::Forecast, &opts)?;
            Ok(if outcome.skipped_inputs == 0 { ExitCode::SUCCESS } else { ExitCode::from(2) })
        }
        Command::Query { sql, workdir, store, out, tables } => query(sql, workdir, store, out, tables),
        Command::List => {
            for d in domains::registry() {
                println!("{:<10} {} (stages: {})", d.name(), d.about(), d.stages().join(" → "));
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

#[cfg(feature = "query")]
fn query(sql: Option<String>, workdir: PathBuf, store: Option<PathBuf>, out: Option<PathBuf>, tables: bool) -> Result<ExitCode> {
    let store = store.or_else(|| Some(workdir.join("store")).filter(|s| s.is_dir()));
    // The stage order of the pipeline whose stages are the workdir's folders.
    let dirs: Vec<String> = std::fs::read_dir(&workdir).map(|rd| rd.flatten().filter(|e| e.path().is_dir()).map(|e| e.file_name().to_string_lossy().into_owned()).collect()).unwrap_or_default();
    let order = domains::registry().into_iter().map(|d| d.stages()).find(|st| dirs.iter().all(|d| d == "store" || st.contains(&d.as_str()))).unwrap_or(&[]);
    let ts = crate::query::tables(&workdir, store.as_deref(), order)?;
    if tables {
        for t in &ts {
            println!("{:<24} {}", t.name, t.source.describe());
        }
        return Ok(ExitCode::SUCCESS);
    }
    let mut df = crate::query::run(&ts, sql.as_deref().unwrap_or_default())?;
    match out {
        Some(path) => {
            crate::query::write(&mut df, &path)?;
            println!("query: {} rows × {} columns → {}", df.height(), df.width(), path.display());
        }
        None => println!("{df}"),
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(not(feature = "query"))]
fn query(_: Option<String>, _: PathBuf, _: Option<PathBuf>, _: Option<PathBuf>, _: bool) -> Result<ExitCode> {
    anyhow::bail!("this pipeline was built without polars: `cargo build --release --features query` adds `pipeline query` (it costs about half an hour of clean build on 2 cores, so it is opt-in)")
}
