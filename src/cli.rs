//! The `pipeline` command line. Exit status: 0 done, 1 error, 2 done but some input files were
//! skipped (named on stderr).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};

use crate::opensky::api::{self, ApiOptions, Credentials, Poller};
use crate::opensky::source::collect_sources;
use crate::opensky::store::Store;
use crate::{domains, engine::domain::RunOptions};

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
    /// One report from the workdirs of a tracking or planning run split one dataset (maze) per
    /// workdir, as `scale/ray_pipeline.py` runs it; written to `<workdir>/report/`.
    Report {
        /// The run's own arguments (the domain, `--config`, `--workdir`, `--profile`, …).
        #[command(flatten)]
        run: RunArgs,
        /// The parts' workdirs, in the order their datasets are reported (tracking's in the paper's order:
        /// low, medium, high; a whole run's workdir is one part).
        #[arg(long, num_args = 1.., required = true)]
        parts: Vec<PathBuf>,
    },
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
        /// A pipeline's work folder (default: work/forecast when it exists); its store/ is the
        /// `store` table. A `--store` alone will do.
        #[arg(long)]
        workdir: Option<PathBuf>,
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
        /// Evaluation seeds (results are mean ± std over them; default: the config's).
        #[arg(long)]
        seeds: Option<u64>,
        /// Re-run every stage even when up to date.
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
        /// Sampled futures to draw (at least 1).
        #[arg(long, default_value_t = 10)]
        k: usize,
        /// Sampling steps (default: the model's evaluation setting).
        #[arg(long)]
        steps: Option<usize>,
        /// Seed of the sampler's noise (the same seed gives the same futures).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Compute device: flex (the CPU), or wgpu in a `--features wgpu` build.
        #[arg(long, default_value = "flex")]
        device: String,
        /// Output: json (named fields, one object) or csv (one row per sample and step).
        #[arg(long, value_enum, default_value_t = crate::domains::forecast::predict::Format::Json)]
        format: crate::domains::forecast::predict::Format,
    },
    /// Live forecasts: every aircraft in view with its fan of futures, on a map page, as GeoJSON,
    /// with conflict probabilities, health and Prometheus metrics.
    Serve(ServeArgs),
    /// Scores a `serve --out` forecast store against the positions later observed (the batch
    /// report's metrics: mean-of-K and best-of-K MAE, CRPS, band coverage by horizon).
    Verify {
        /// The forecast store `pipeline serve --out` wrote.
        #[arg(long)]
        forecasts: PathBuf,
        /// What the aircraft did: a raw store, or OpenSky files/folders (repeatable).
        #[arg(long, required = true, num_args = 1..)]
        store: Vec<PathBuf>,
        /// Also write the metric rows as parquet (the columns of an evaluation's metrics.parquet).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Score only the forecasts whose whole future was observed, at every horizon (the
        /// windows a batch evaluation of the same record holds).
        #[arg(long)]
        whole_future: bool,
    },
}

#[derive(Args, Debug)]
struct ServeArgs {
    /// A trained forecast run: its workdir (e.g. work/forecast) or train/ folder.
    #[arg(long)]
    model: PathBuf,
    /// Which of its models: tcfm or ddpm.
    #[arg(long, default_value = "tcfm")]
    generative: String,
    /// Replay recorded data: API snapshots (*.json), hourly dumps, or a raw store.
    #[arg(long, conflicts_with = "api", required_unless_present = "api")]
    replay: Option<PathBuf>,
    /// Data seconds replayed per second (0: as fast as the cycles allow).
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Poll the live REST API (credentials from OPENSKY_CLIENT_ID/_SECRET; anonymous without).
    #[arg(long)]
    api: bool,
    /// With --api: the raw store the snapshots are spooled and stored in (resumed from on restart).
    #[arg(long, required_if_eq("api", "true"))]
    store: Option<PathBuf>,
    #[command(flatten)]
    conn: ApiConnection,
    /// With --api: retries of a failed poll before it counts as a failure (the page goes stale).
    #[arg(long, default_value_t = 2)]
    max_retries: u32,
    /// Where the HTTP server listens.
    #[arg(long, default_value = "127.0.0.1:8080")]
    listen: std::net::SocketAddr,
    /// Sampled futures per aircraft.
    #[arg(long, default_value_t = 10)]
    k: usize,
    /// Sampling steps (default: the model's evaluation setting).
    #[arg(long)]
    steps: Option<usize>,
    /// Seed of the sampler's noise (each cycle mixes in its data time).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Seconds between forecast cycles (data time; with --api also the poll interval).
    #[arg(long, default_value_t = 10)]
    every: i64,
    /// Append every cycle's forecasts to this forecast store (Hive-partitioned parquet).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Horizontal separation minimum in nautical miles.
    #[arg(long, default_value_t = 5.0)]
    separation_nm: f64,
    /// Vertical separation minimum in feet.
    #[arg(long, default_value_t = 1000.0)]
    separation_ft: f64,
    /// Exit when the replay ends (after its last cycle), printing a summary.
    #[arg(long)]
    once: bool,
    /// Compute device: flex (the CPU), or wgpu in a `--features wgpu` build.
    #[arg(long, default_value = "flex")]
    device: String,
    /// Histories per network call.
    #[arg(long, default_value_t = 512)]
    batch: usize,
}

#[derive(Subcommand, Debug)]
enum IngestCmd {
    /// Historical dumps: files or folders of states_*.csv.tar, *.csv.gz, *.csv (and saved REST *.json).
    Dump {
        /// Files, folders or quoted patterns ('dir/states_*.csv.tar').
        #[arg(required = true)]
        paths: Vec<PathBuf>,
        /// The raw store to add to (created when missing).
        #[arg(long)]
        store: PathBuf,
    },
    /// Poll the live REST API `/api/states/all`.
    Api(ApiArgs),
    /// List the files `ingest dump` would read from these paths, one per line (folders walked,
    /// patterns expanded, sorted); those it would skip are named on stderr (exit status 2).
    List {
        #[arg(required = true)]
        paths: Vec<PathBuf>,
    },
    /// Add the sources of other raw stores (e.g. the shards a cluster's ingest tasks wrote) that
    /// this store lacks, keeping each (icao24, time) once.
    Merge {
        /// The stores to take sources from, in order (a key two of them hold is kept from the first).
        #[arg(required = true)]
        shards: Vec<PathBuf>,
        /// The raw store to add to (created when missing).
        #[arg(long)]
        store: PathBuf,
    },
}

/// How to reach the REST API: shared by `ingest api` and `serve --api`.
#[derive(Args, Debug)]
struct ApiConnection {
    /// Bounding box LAMIN,LOMIN,LAMAX,LOMAX in degrees.
    #[arg(long, value_parser = parse_bbox, allow_hyphen_values = true)]
    bbox: Option<[f64; 4]>,
    /// The REST API's base address.
    #[arg(long, default_value = api::DEFAULT_API_URL)]
    api_url: String,
    /// The OAuth2 token endpoint (client credentials from OPENSKY_CLIENT_ID/_SECRET).
    #[arg(long, default_value = api::DEFAULT_TOKEN_URL, env = "OPENSKY_TOKEN_URL")]
    token_url: String,
    /// Never spend more than this many API credits in this job.
    #[arg(long)]
    credits: Option<u64>,
    /// Per-request timeout in seconds.
    #[arg(long, default_value_t = 30.0)]
    timeout: f64,
    /// First retry delay in milliseconds (doubles per failure, capped at 120 s).
    #[arg(long, default_value_t = 1000)]
    backoff_ms: u64,
}

impl ApiConnection {
    /// The poller's options; credentials from the environment (anonymous, and said so, without).
    fn options(self, every: Duration, count: Option<u64>, max_retries: u32) -> ApiOptions {
        let credentials = Credentials::from_env();
        if credentials.is_none() {
            tracing::info!("OPENSKY_CLIENT_ID/OPENSKY_CLIENT_SECRET not set: polling anonymously");
        }
        ApiOptions {
            api_url: self.api_url,
            token_url: self.token_url,
            bbox: self.bbox,
            every,
            count,
            credits: self.credits,
            timeout: Duration::from_secs_f64(self.timeout.max(0.001)),
            backoff: Duration::from_millis(self.backoff_ms),
            max_retries,
            credentials,
            ..ApiOptions::default()
        }
    }
}

#[derive(Args, Debug)]
struct ApiArgs {
    #[command(flatten)]
    conn: ApiConnection,
    /// The raw store to add to (created when missing).
    #[arg(long)]
    store: PathBuf,
    /// Restrict to these aircraft (repeatable).
    #[arg(long)]
    icao24: Vec<String>,
    /// Seconds between polls (OpenSky resolution: 10 s anonymous, 5 s authenticated).
    #[arg(long, default_value_t = 10.0)]
    every: f64,
    /// Number of snapshots; 0 polls until stopped.
    #[arg(long, default_value_t = 1)]
    count: u64,
    /// Ingest spooled snapshots into parquet every N snapshots.
    #[arg(long, default_value_t = 30)]
    flush_every: usize,
    /// Retries of a failed snapshot request before giving up (so at most N + 1 attempts).
    #[arg(long, default_value_t = 8)]
    max_retries: u32,
}

#[derive(Args, Debug)]
struct RunArgs {
    /// Pipeline name (see `pipeline list`).
    domain: String,
    /// A TOML config (default: pipelines/<domain>.toml when present, else the defaults); keys
    /// left out take their defaults.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Read this existing raw store instead of ingesting inputs.
    #[arg(long, conflicts_with = "input")]
    store: Option<PathBuf>,
    /// Files or folders to ingest into <workdir>/store first.
    #[arg(long, num_args = 1..)]
    input: Vec<PathBuf>,
    /// Where the stages' artefacts and the report go (default: work/<domain>).
    #[arg(long)]
    workdir: Option<PathBuf>,
    /// Stop after this stage.
    #[arg(long)]
    until: Option<String>,
    /// Take this stage's and the earlier stages' finished artefacts as they stand, even when an
    /// older binary made them (their config and upstream must not have changed): e.g.
    /// `--reuse train` re-runs evaluation and report with new code on models trained before.
    #[arg(long)]
    reuse: Option<String>,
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
        /// OpenSky files or folders to run through the ETL.
        #[arg(long, num_args = 1.., default_value = "../shared/data/opensky/paris")]
        input: Vec<PathBuf>,
        /// Replicate the input N times (shifted by whole weeks) to see how memory scales.
        #[arg(long, default_value_t = 1)]
        scale: usize,
        /// Timed runs (the figures are their minimum, median and maximum).
        #[arg(long, default_value_t = 3)]
        repeat: usize,
    },
    /// One training step and 1-/100-step sampling of T-CFM at the paper's size.
    Models {
        /// Compute device: flex (the CPU), or wgpu in a `--features wgpu` build.
        #[arg(long, default_value = "flex")]
        device: String,
        /// Timed repetitions of each measurement.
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
    /// `pipeline serve`: forecast cycle time with many aircraft in view (synthetic straight
    /// flights), memory with many tracked, and `/api/forecasts` latency under a paced load.
    Serve {
        /// A trained forecast run (workdir or train/ folder); its T-CFM model is timed.
        #[arg(long)]
        model: PathBuf,
        /// Aircraft in view, one timed cycle set each (comma-separated).
        #[arg(long, value_delimiter = ',', default_value = "100,1000")]
        aircraft: Vec<usize>,
        #[arg(long, default_value_t = 10)]
        k: usize,
        /// Sampling steps (default: the model's evaluation setting).
        #[arg(long)]
        steps: Option<usize>,
        /// Timed cycles per aircraft count.
        #[arg(long, default_value_t = 5)]
        repeat: usize,
        /// Aircraft tracked for the memory figure.
        #[arg(long, default_value_t = 10000)]
        tracked: usize,
        /// Seconds of the paced /api/forecasts load, and its requests per second.
        #[arg(long, default_value_t = 30.0)]
        load_seconds: f64,
        #[arg(long, default_value_t = 100.0)]
        rate: f64,
    },
    /// Prisoner Escape episodes simulated per second (one dataset's 300 train + 100 test episodes).
    Tracking {
        /// The terrain picture (forest density from its green channel).
        #[arg(long, default_value = "data/prisoner/forest.png")]
        terrain: PathBuf,
        /// Detection factor (3, 4 or 7 for Low, Medium, High).
        #[arg(long, default_value_t = 4.0)]
        detection_factor: f64,
        /// Episodes to simulate.
        #[arg(long, default_value_t = 400)]
        episodes: u64,
        /// Helicopters (`[simulate.trackers]`).
        #[arg(long, default_value_t = crate::domains::tracking::sim::Trackers::default().helicopters)]
        helicopters: usize,
        /// How the helicopters react to a detection.
        #[arg(long, value_enum, default_value_t = crate::domains::tracking::sim::Trackers::default().helicopter_chase)]
        helicopter_chase: crate::domains::tracking::sim::HelicopterChase,
        /// The rule of every tracker that intercepts.
        #[arg(long, value_enum, default_value_t = crate::domains::tracking::sim::Trackers::default().intercept)]
        intercept: crate::domains::tracking::sim::Intercept,
        /// Minutes between a detection and the trackers acting on it.
        #[arg(long, default_value_t = crate::domains::tracking::sim::Trackers::default().report_delay_min)]
        report_delay_min: usize,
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
        let _ = std::fs::write(p, crate::engine::util::peak_rss_bytes().unwrap_or(0).to_string());
    }
    code
}

fn run(cli: Cli) -> Result<ExitCode> {
    let progress = !cli.no_progress && !cli.quiet;
    match cli.command {
        Command::Ingest(IngestCmd::Dump { paths, store }) => ingest_dump(&paths, &store, progress),
        Command::Ingest(IngestCmd::Api(a)) => ingest_api(a, progress),
        Command::Ingest(IngestCmd::Merge { shards, store }) => ingest_merge(&shards, &store),
        Command::Ingest(IngestCmd::List { paths }) => {
            let sources = collect_sources(&paths)?;
            for f in &sources.files {
                println!("{}", f.display());
            }
            for (f, why) in &sources.skipped {
                eprintln!("warning: would skip {f}: {why}");
            }
            Ok(exit_code(sources.skipped.len()))
        }
        Command::Run(r) => run_domain(r, cli.quiet, progress),
        Command::Report { run, parts } => {
            let domain = domains::find(&run.domain)?;
            domain.union_report(&run_options(run, cli.quiet, progress), &parts)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench(b) => bench(b),
        Command::Predict { model, history, k, steps, seed, device, format } => {
            let out = crate::domains::forecast::predict::predict(&model, &history, k, steps, seed, &device)?;
            // A closed pipe (`| head`) ends the output quietly, as other tools do.
            match crate::domains::forecast::predict::write(&out, format, &mut std::io::stdout().lock()) {
                Err(e) if e.downcast_ref::<std::io::Error>().is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe) => {
                    Ok(ExitCode::SUCCESS)
                }
                r => r.map(|_| ExitCode::SUCCESS),
            }
        }
        Command::Serve(a) => serve(a, progress),
        Command::Verify { forecasts, store, out, whole_future } => verify(&forecasts, &store, out.as_deref(), whole_future),
        Command::Evaluate { model, store, input, workdir, config, seeds, force } => {
            let opts = RunOptions {
                config,
                store,
                input,
                workdir: Some(workdir),
                force,
                quiet: cli.quiet,
                progress,
                seeds,
                models: Some(model),
                ..RunOptions::default()
            };
            let outcome = crate::engine::domain::Domain::run(&domains::forecast::Forecast, &opts)?;
            Ok(exit_code(outcome.skipped_inputs))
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

/// 2: done, but some input files were skipped (each named on stderr), as the README says.
fn exit_code(skipped: usize) -> ExitCode {
    if skipped == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(2)
    }
}

fn ingest_dump(paths: &[PathBuf], store: &std::path::Path, progress: bool) -> Result<ExitCode> {
    let sources = collect_sources(paths)?;
    let store = Store::open(store)?;
    let _lock = store.lock()?;
    let mut s = store.ingest_files(&sources.files, progress)?;
    s.add_skipped(sources.skipped);
    println!("{}", s.line());
    for (f, why) in &s.files_failed {
        eprintln!("warning: skipped {f}: {why}");
    }
    Ok(exit_code(s.files_failed.len()))
}

fn ingest_merge(shards: &[PathBuf], store: &std::path::Path) -> Result<ExitCode> {
    let store = Store::open(store)?;
    let lock = store.lock()?;
    let mut total = crate::opensky::store::IngestSummary::default();
    for shard in shards {
        let from = Store::open_existing(shard)?;
        // A shard still being written would be merged half: its own writer's lock says so.
        let _shard_lock = from.lock()?;
        total.merge(store.merge_from(&from, &lock).with_context(|| format!("merging {}", shard.display()))?);
    }
    println!("{}", total.line().replacen("ingest:", "ingest merge:", 1));
    Ok(ExitCode::SUCCESS)
}

fn ingest_api(a: ApiArgs, progress: bool) -> Result<ExitCode> {
    let store = Store::open(&a.store)?;
    let _lock = store.lock()?;
    let opts = ApiOptions {
        icao24: a.icao24,
        flush_every: a.flush_every,
        show_progress: progress,
        ..a.conn.options(Duration::from_secs_f64(a.every.max(0.0)), (a.count > 0).then_some(a.count), a.max_retries)
    };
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

fn serve(a: ServeArgs, _progress: bool) -> Result<ExitCode> {
    use crate::domains::forecast::serve::{self, SourceOptions};
    let source = match (a.replay, a.api) {
        (Some(path), false) => {
            anyhow::ensure!(a.speed >= 0.0 && a.speed.is_finite(), "--speed must be a number >= 0 (0: as fast as possible)");
            SourceOptions::Replay { path, speed: a.speed }
        }
        _ => {
            let store = a.store.context("--api needs --store (the raw store its snapshots are kept in)")?;
            let opts = a.conn.options(Duration::from_secs(a.every.max(1) as u64), None, a.max_retries);
            SourceOptions::Api { opts, store }
        }
    };
    serve::run(serve::ServeOptions {
        model: a.model,
        generative: crate::engine::util::parse_serde_name("--generative", &a.generative)?,
        source,
        listen: a.listen,
        k: a.k,
        steps: a.steps,
        seed: a.seed,
        every_s: a.every,
        out: a.out,
        separation: serve::conflict::Separation { horizontal_nm: a.separation_nm, vertical_ft: a.separation_ft },
        once: a.once,
        device: a.device,
        batch: a.batch,
    })?;
    Ok(ExitCode::SUCCESS)
}

fn verify(forecasts: &std::path::Path, observed: &[PathBuf], out: Option<&std::path::Path>, whole_future: bool) -> Result<ExitCode> {
    use crate::domains::forecast::serve::store;
    let mut rows = store::read_observed(observed)?;
    let v = store::verify(forecasts, &mut rows, whole_future)?;
    // One write at the end: a closed pipe (`| head`) ends the output quietly.
    use std::fmt::Write as _;
    let mut o = String::new();
    let at: Vec<String> = v.scored.iter().map(|(m, n)| format!("{n} at {m} min")).collect();
    let _ = writeln!(
        o,
        "verify: {} forecasts of {}; scored (observed at every step up to the horizon): {}; the last is the whole future",
        v.forecasts,
        v.model,
        at.join(", ")
    );
    let get = |metric: &str, aggregate: &str, feature: &str, h: f64| {
        v.rows
            .iter()
            .find(|r| r.metric == metric && r.aggregate == aggregate && r.feature == feature && r.horizon_min == h)
            .map_or("-".to_string(), |r| format!("{:.4}", r.value))
    };
    let _ = writeln!(o, "| horizon | feature | MAE mean of K | MAE best of K | CRPS | 50 % band | 80 % band | 95 % band |");
    let _ = writeln!(o, "|---|---|---|---|---|---|---|---|");
    let ade = v.rows.iter().find(|r| r.metric == "ade_km" && r.aggregate == "mean_of_k");
    let mut hs: Vec<f64> = v.rows.iter().filter(|r| r.metric == "crps").map(|r| r.horizon_min).collect();
    hs.dedup();
    for h in hs {
        for f in ["lon", "lat", "alt_ft"] {
            let _ = writeln!(
                o,
                "| {h} min | {f} | {} | {} | {} | {} | {} | {} |",
                get("mae", "mean_of_k", f, h),
                get("mae", "best_of_k", f, h),
                get("crps", "ensemble", f, h),
                get("coverage_50", "ensemble", f, h),
                get("coverage_80", "ensemble", f, h),
                get("coverage_95", "ensemble", f, h)
            );
        }
    }
    if let Some(r) = ade {
        let _ = writeln!(o, "ADE over the whole future ({} min): {:.2} km (mean of K)", r.horizon_min, r.value);
    }
    if let Some(out) = out {
        let batch = crate::engine::metrics::metrics_to_batch(&v.rows, &[], &crate::domains::forecast::metrics::unit)?;
        crate::engine::parquet::write_parquet_atomic(out, &batch)?;
        let _ = writeln!(o, "metric rows: {}", out.display());
    }
    match std::io::Write::write_all(&mut std::io::stdout().lock(), o.as_bytes()) {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(ExitCode::SUCCESS),
        r => r.map(|_| ExitCode::SUCCESS).map_err(Into::into),
    }
}

fn run_domain(r: RunArgs, quiet: bool, progress: bool) -> Result<ExitCode> {
    let domain = domains::find(&r.domain)?;
    Ok(exit_code(domain.run(&run_options(r, quiet, progress))?.skipped_inputs))
}

fn run_options(r: RunArgs, quiet: bool, progress: bool) -> RunOptions {
    RunOptions {
        config: r.config,
        store: r.store,
        input: r.input,
        workdir: r.workdir,
        until: r.until,
        reuse: r.reuse,
        force: r.force,
        quiet,
        progress,
        profile: r.profile,
        seeds: r.seeds,
        dataset: r.dataset.or(r.maze),
        multi_task: r.multi_task,
        models: None,
    }
}

fn bench(b: BenchCmd) -> Result<ExitCode> {
    match b {
        BenchCmd::Etl { input, scale, repeat } => crate::bench::etl(&input, scale, repeat)?,
        BenchCmd::Serve { model, aircraft, k, steps, repeat, tracked, load_seconds, rate } => {
            crate::domains::forecast::serve::bench::run(&crate::domains::forecast::serve::bench::BenchOptions {
                model: &model,
                aircraft: &aircraft,
                k,
                steps,
                repeat,
                tracked,
                load_s: load_seconds,
                rate,
            })?
        }
        BenchCmd::Tracking { terrain, detection_factor, episodes, helicopters, helicopter_chase, intercept, report_delay_min } => {
            let trackers = crate::domains::tracking::sim::Trackers { helicopters, helicopter_chase, intercept, report_delay_min };
            crate::domains::tracking::bench(&terrain, detection_factor, episodes, trackers)?
        }
        BenchCmd::Models { device, repeat, dim, fused_training_only, torch_ref } => {
            let ours = crate::bench::models(&device, repeat, dim, fused_training_only)?;
            if !fused_training_only {
                crate::bench::beside_torch(&ours, &torch_ref, dim, repeat);
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(feature = "query")]
fn query(sql: Option<String>, workdir: Option<PathBuf>, store: Option<PathBuf>, out: Option<PathBuf>, tables: bool) -> Result<ExitCode> {
    // The default workdir only where it exists: a store alone must do.
    let workdir = workdir.or_else(|| Some(PathBuf::from("work/forecast")).filter(|w| w.is_dir() || store.is_none()));
    let store = store.or_else(|| workdir.as_ref().map(|w| w.join("store")).filter(|s| s.is_dir()));
    // The stage order of the pipeline whose stages are the workdir's folders.
    let dirs: Vec<String> = workdir
        .as_ref()
        .and_then(|w| std::fs::read_dir(w).ok())
        .map(|rd| rd.flatten().filter(|e| e.path().is_dir()).map(|e| e.file_name().to_string_lossy().into_owned()).collect())
        .unwrap_or_default();
    let order = domains::registry()
        .into_iter()
        .map(|d| d.stages())
        .find(|st| dirs.iter().all(|d| d == "store" || st.contains(&d.as_str())))
        .unwrap_or(&[]);
    let ts = crate::query::tables(workdir.as_deref(), store.as_deref(), order)?;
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
fn query(_: Option<String>, _: Option<PathBuf>, _: Option<PathBuf>, _: Option<PathBuf>, _: bool) -> Result<ExitCode> {
    anyhow::bail!("this pipeline was built without polars: `cargo build --release --features query` adds `pipeline query` (it costs about half an hour of clean build on 2 cores, so it is opt-in)")
}
