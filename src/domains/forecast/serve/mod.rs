//! `pipeline serve`: live forecasts of every aircraft in view.
//!
//! One loop, data flowing one way: a source (the REST poller, or a replay of recorded snapshots)
//! → [`live::Tracks`] (the clean stage's rules online, the batch resampler) → a forecast cycle
//! every `every` data seconds (one batched call of the trained model, bands, plausibility,
//! conflicts) → published to the HTTP thread as GeoJSON and appended to the forecast store.
//! `pipeline verify` scores that store against what the aircraft did next.

pub mod bench;
pub mod conflict;
pub mod geojson;
pub mod http;
pub mod live;
pub mod store;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

use crate::domains::forecast::config::ForecastConfig;
use crate::domains::forecast::metrics::Envelope;
use crate::domains::forecast::models::tcfm::{ForecastCard, TcfmForecaster};
use crate::engine::models::Generative;
use crate::opensky::api::{ApiOptions, Poller};
use crate::opensky::record::StateRow;
use crate::opensky::store::Store;

/// Where the state vectors come from.
#[derive(Debug, Clone)]
pub enum SourceOptions {
    /// Recorded data (API snapshots, hourly dumps, or a raw store's hours) at `speed` × real
    /// time (0: as fast as it can be forecast).
    Replay { path: PathBuf, speed: f64 },
    /// The live REST API; snapshots are spooled into `store` (a raw store) before use, so a
    /// killed server loses none and resumes its tracks from them.
    Api { opts: ApiOptions, store: PathBuf },
}

#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// A trained forecast run (its workdir or train/ folder).
    pub model: PathBuf,
    pub generative: Generative,
    pub source: SourceOptions,
    pub listen: SocketAddr,
    pub k: usize,
    pub steps: Option<usize>,
    pub seed: u64,
    /// Data seconds between forecast cycles.
    pub every_s: i64,
    /// The forecast store (Hive-partitioned parquet), when kept.
    pub out: Option<PathBuf>,
    pub separation: conflict::Separation,
    /// Exit when a replay has no more snapshots (else keep serving its last cycle).
    pub once: bool,
    pub device: String,
    /// Network batch (windows per call).
    pub batch: usize,
}

/// A trained model as serve and verify load it: the network, its card, and the run's config
/// (window/metadata.json: the clean, resample and window rules its histories were cut by).
pub struct LoadedModel {
    pub forecaster: TcfmForecaster,
    pub cfg: ForecastConfig,
    pub future: usize,
    pub step_s: i64,
    pub envelope: Envelope,
    pub name: String,
    pub dir: PathBuf,
}

pub fn load_model(model: &Path, generative: Generative, steps: Option<usize>, device: &str, batch: usize) -> Result<LoadedModel> {
    let (train, window) = crate::domains::forecast::stages::train::trained_run(model)?;
    let meta: crate::domains::forecast::stages::window::WindowMetadata = crate::engine::util::read_json(&window.join("metadata.json"))
        .with_context(|| format!("reading {}", window.join("metadata.json").display()))?;
    let kind = crate::engine::util::parse_serde_name::<crate::engine::models::DeviceKind>("device", device)?;
    let dir = train.join(generative.name());
    let (card, mut unet) = crate::engine::models::card::load::<ForecastCard>(&dir, kind, batch.max(1))?;
    // A live cycle is mostly one network pass: each history encoded once for its K samples
    // (1,000 aircraft, one Euler step: the network 3.73 → 2.75 s, 2026-12-21, docs/log.md).
    unet.share_encoding = true;
    let steps = steps.unwrap_or(card.domain.sampling_steps);
    anyhow::ensure!((1..=256).contains(&steps), "--steps must be in 1..=256");
    let (future, step_s) = (card.horizon, card.domain.step_s);
    anyhow::ensure!(
        card.domain.history == meta.config.window.history && step_s == meta.config.resample.step_s,
        "{}: the model takes {} points {} s apart, its run's windows {} points {} s apart",
        dir.display(),
        card.domain.history,
        step_s,
        meta.config.window.history,
        meta.config.resample.step_s
    );
    let envelope = crate::domains::forecast::stages::evaluate::trained_envelope(&train, &window, step_s)?;
    Ok(LoadedModel {
        forecaster: TcfmForecaster::from_card(unet, card.domain, steps),
        cfg: meta.config,
        future,
        step_s,
        envelope,
        name: generative.name().to_string(),
        dir,
    })
}

/// One step of a source.
pub enum Next {
    Snapshot(i64, Vec<StateRow>),
    /// A failed poll, or (`unreadable`) a snapshot or file that could not be read at all (counted
    /// and skipped; rows that cannot be read are counted by the source and skipped too).
    Failed {
        why: String,
        unreadable: bool,
    },
    End,
}

trait Source {
    fn next(&mut self) -> Next;
    /// Credits spent and left, where the source knows them.
    fn credits(&self) -> (u64, Option<i64>) {
        (0, None)
    }
    fn bad_rows(&self) -> u64;
}

/// Recorded data, a raw store's hours or OpenSky files, one source at a time: what a replay
/// plays and what verify reads the observed positions from.
pub struct Recorded {
    files: std::collections::VecDeque<PathBuf>,
    store: Option<(Store, std::collections::VecDeque<crate::opensky::store::Partition>)>,
    /// Rows of the files read so far that could not be read (skipped).
    pub bad_rows: u64,
}

impl Recorded {
    pub fn open(path: &Path) -> Result<Self> {
        let (files, store) = if Store::holds(path) {
            let s = Store::open_existing(path)?;
            let parts = s.partitions()?.into();
            (Default::default(), Some((s, parts)))
        } else {
            let sources = crate::opensky::source::collect_sources(&[path.to_path_buf()])?;
            for (f, why) in &sources.skipped {
                tracing::warn!("skipping {f}: {why}");
            }
            (sources.files.into(), None)
        };
        Ok(Self { files, store, bad_rows: 0 })
    }

    fn is_empty(&self) -> bool {
        self.files.is_empty() && self.store.as_ref().is_none_or(|(_, p)| p.is_empty())
    }

    /// The rows of the next file or hour by (time, icao24); `Some(Err)` names a file that
    /// cannot be read (it is passed: the next call goes on with the one after).
    pub fn next_rows(&mut self) -> Option<Result<Vec<StateRow>>> {
        let mut rows = Vec::new();
        if let Some((s, parts)) = &mut self.store {
            let p = parts.pop_front()?;
            if let Err(e) = s.read_partition(&p).map(|r| rows = r) {
                return Some(Err(e));
            }
        } else {
            let f = self.files.pop_front()?;
            match crate::opensky::source::read_source(&f, &mut |r| rows.push(r)).with_context(|| format!("reading {}", f.display())) {
                Ok(rejects) => self.bad_rows += rejects.len() as u64,
                Err(e) => return Some(Err(e)),
            }
        }
        rows.sort_by_key(|r| (r.time, r.icao24));
        Some(Ok(rows))
    }
}

/// Recorded data, paced by its own clock.
struct Replay {
    recorded: Recorded,
    /// Rows of the current file or hour, by time, consumed from the front.
    rows: std::collections::VecDeque<StateRow>,
    speed: f64,
    start: Option<(i64, Instant)>,
}

impl Replay {
    fn new(path: &Path, speed: f64) -> Result<Self> {
        let recorded = Recorded::open(path)?;
        anyhow::ensure!(!recorded.is_empty(), "{}: no OpenSky files to replay", path.display());
        Ok(Self { recorded, rows: Default::default(), speed, start: None })
    }
}

impl Source for Replay {
    fn next(&mut self) -> Next {
        while self.rows.is_empty() {
            match self.recorded.next_rows() {
                Some(Ok(rows)) => self.rows = rows.into(),
                None => return Next::End,
                Some(Err(e)) => return Next::Failed { why: format!("{e:#}"), unreadable: true },
            }
        }
        let t = self.rows[0].time;
        let n = self.rows.iter().take_while(|r| r.time == t).count();
        let snap: Vec<StateRow> = self.rows.drain(..n).collect();
        let (t0, w0) = *self.start.get_or_insert((t, Instant::now()));
        if self.speed > 0.0 {
            let due = w0 + Duration::from_secs_f64(((t - t0).max(0) as f64) / self.speed);
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
        Next::Snapshot(t, snap)
    }
    fn bad_rows(&self) -> u64 {
        self.recorded.bad_rows
    }
}

/// The REST API through the ingest poller (its OAuth2, credit budget, 429 and retry rules).
struct Api {
    poller: Poller<'static>,
    every: Duration,
    due: Instant,
    bad_rows: u64,
}

impl Source for Api {
    fn next(&mut self) -> Next {
        if let Some(wait) = self.due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        self.due = Instant::now().max(self.due) + self.every;
        let body = match self.poller.next_snapshot() {
            Ok(Some(b)) => b,
            Ok(None) => return Next::Snapshot(0, vec![]),
            Err(e) => return Next::Failed { why: format!("{e:#}"), unreadable: false },
        };
        let (mut rows, mut rejects) = (Vec::new(), Vec::new());
        match crate::opensky::source::read_api_json(&body, "api", &mut |r| rows.push(r), &mut rejects) {
            Ok(()) => {
                self.bad_rows += rejects.len() as u64;
                let t = rows.first().map_or(0, |r| r.time);
                Next::Snapshot(t, rows)
            }
            Err(e) => Next::Failed { why: format!("a snapshot that cannot be read: {e:#}"), unreadable: true },
        }
    }
    fn credits(&self) -> (u64, Option<i64>) {
        (self.poller.summary.credits_spent, self.poller.summary.last_rate_limit_remaining)
    }
    fn bad_rows(&self) -> u64 {
        self.bad_rows
    }
}

/// The rows a restarted server resumes its tracks from: the raw store's rows of the last
/// `span_s` before its newest row, by time.
fn resume_rows(store: &Store, span_s: i64) -> Result<Vec<StateRow>> {
    let parts = store.partitions()?;
    let mut rows = Vec::new();
    for p in parts.iter().rev().take(2) {
        rows.extend(store.read_partition(p)?);
    }
    let newest = rows.iter().map(|r| r.time).max().unwrap_or(0);
    rows.retain(|r| r.time >= newest - span_s);
    rows.sort_by_key(|r| (r.time, r.icao24));
    Ok(rows)
}

pub fn run(o: ServeOptions) -> Result<()> {
    anyhow::ensure!(o.k >= 1, "--k must be at least 1 (the number of sampled futures)");
    anyhow::ensure!(o.every_s >= 1, "--every must be at least 1 second");
    let m = load_model(&o.model, o.generative, o.steps, &o.device, o.batch)?;
    // The config lives as long as the server: the cleaner borrows it for good.
    let cfg: &'static ForecastConfig = Box::leak(Box::new(m.cfg.clone()));
    let mut tracks = live::Tracks::new(cfg);
    let mut source: Box<dyn Source> = match &o.source {
        SourceOptions::Replay { path, speed } => Box::new(Replay::new(path, *speed)?),
        SourceOptions::Api { opts, store } => {
            let store: &'static Store = Box::leak(Box::new(Store::open(store)?));
            // Snapshots a killed server fetched but did not store go in first, then the tracks
            // resume from the store's last minutes.
            // Held for the server's life: one writer per store, as for `ingest api`.
            Box::leak(Box::new(store.lock()?));
            let mut poller = Poller::new(store, opts.clone())?;
            poller.ingest_spool()?;
            let span = (cfg.window.history as i64 + 2) * cfg.resample.step_s + cfg.segment.max_gap_s;
            let rows = resume_rows(store, span)?;
            for snap in rows.chunk_by(|a, b| a.time == b.time) {
                tracks.push(snap[0].time, snap);
            }
            if !rows.is_empty() {
                tracing::info!("resumed {} aircraft from {} stored rows", tracks.aircraft(), rows.len());
            }
            Box::new(Api { poller, every: opts.every, due: Instant::now(), bad_rows: 0 })
        }
    };
    // A snapshot older than this makes the service degraded (the page long-polls, so there is
    // no refresh period to tell it).
    let stale_after = match &o.source {
        SourceOptions::Replay { speed, .. } if *speed > 0.0 => (60.0 / speed).max(10.0),
        SourceOptions::Replay { .. } => 3600.0,
        SourceOptions::Api { opts, .. } => (3.0 * opts.every.as_secs_f64()).max(30.0),
    };
    let meta = serde_json::json!({
        "model": m.name,
        "model_dir": m.dir,
        "k": o.k,
        "seed": o.seed,
        "sampling_steps": m.forecaster.steps,
        "step_s": m.step_s,
        "future": m.future,
        "history": cfg.window.history,
        "every_s": o.every_s,
        "separation": o.separation,
        "commit": crate::engine::report::git_commit(),
    });
    let shared = http::Shared::new(Duration::from_secs_f64(stale_after), include_str!("page.html").to_string());
    let mut fstore = match &o.out {
        Some(dir) => {
            let s = store::ForecastStore::open(dir, &meta, cfg)?;
            // A restarted server shows its last published cycle (stale until a new one).
            if let Some((full, light)) = s.latest()? {
                shared.publish(full, light);
            }
            Some(s)
        }
        None => None,
    };
    let addr = http::start(o.listen, shared.clone())?;
    println!("serving on http://{addr}/ ({} of {}, K = {}, a cycle every {} s of data)", m.name, o.model.display(), o.k, o.every_s);
    let copts = live::CycleOptions { k: o.k, seed: o.seed, separation: o.separation };
    let mut last_cycle: Option<i64> = None;
    let mut previous: Vec<live::AircraftForecast> = Vec::new();
    loop {
        match source.next() {
            Next::Snapshot(t, rows) => {
                if !rows.is_empty() {
                    tracks.push(t, &rows);
                }
                let mut c = shared.counters.lock().unwrap();
                c.snapshots_total += 1;
                c.last_snapshot_time = Some(tracks.now);
                c.last_snapshot_at = Some(Instant::now());
                c.last_error = None;
                c.bad_rows_total = source.bad_rows();
                (c.credits_spent, c.credits_left) = source.credits();
                c.aircraft_tracked = tracks.aircraft();
                c.track_points = tracks.points();
            }
            Next::Failed { why, unreadable } => {
                tracing::warn!("source: {why}");
                let mut c = shared.counters.lock().unwrap();
                if unreadable {
                    c.bad_snapshots_total += 1;
                } else {
                    c.source_errors_total += 1;
                    c.last_error = Some(why);
                }
                (c.credits_spent, c.credits_left) = source.credits();
                continue;
            }
            Next::End => {
                shared.counters.lock().unwrap().source_done = true;
                if last_cycle != Some(tracks.now) && tracks.now > i64::MIN {
                    publish_cycle(&tracks, &m, &copts, &meta, &shared, fstore.as_mut(), &previous)?;
                }
                if o.once {
                    println!("replay done: {}", summary_line(&shared));
                    return Ok(());
                }
                // Keep serving the last cycle.
                loop {
                    std::thread::sleep(Duration::from_secs(3600));
                }
            }
        }
        if tracks.now > i64::MIN && last_cycle.is_none_or(|l| tracks.now - l >= o.every_s) {
            last_cycle = Some(tracks.now);
            previous = publish_cycle(&tracks, &m, &copts, &meta, &shared, fstore.as_mut(), &previous)?;
        }
    }
}

fn summary_line(shared: &http::Shared) -> String {
    let c = shared.counters.lock().unwrap();
    format!(
        "{} snapshots ({} unreadable, {} bad rows, {} source errors), {} cycles, {} forecasts, mean cycle {:.3} s",
        c.snapshots_total,
        c.bad_snapshots_total,
        c.bad_rows_total,
        c.source_errors_total,
        c.cycles,
        c.forecasts_total,
        c.cycle_seconds_sum / c.cycles.max(1) as f64
    )
}

/// Runs one cycle, publishes it and appends its new forecasts to the forecast store; returns
/// its forecasts (the next cycle keeps those whose history did not move). A failed store write
/// is counted and logged, never the end of the service.
fn publish_cycle(
    tracks: &live::Tracks,
    m: &LoadedModel,
    o: &live::CycleOptions,
    meta: &serde_json::Value,
    shared: &http::Shared,
    fstore: Option<&mut store::ForecastStore>,
    previous: &[live::AircraftForecast],
) -> Result<Vec<live::AircraftForecast>> {
    let cy = live::cycle(tracks, &m.forecaster, m.future, m.step_s, &m.envelope, o, previous)?;
    let (full, light) = geojson::feature_collections(&cy, meta);
    let stored = fstore.map(|s| s.append(&cy, m.step_s, &full, &light));
    shared.publish(full, light);
    let mut c = shared.counters.lock().unwrap();
    c.cycles += 1;
    c.cycle_seconds_sum += cy.seconds;
    c.last_cycle_seconds = cy.seconds;
    c.last_cycle_time = Some(cy.time);
    c.aircraft_forecast = cy.forecasts.len();
    c.forecasts_total += cy.forecasts.iter().filter(|f| f.fresh).count() as u64;
    c.conflicts = cy.conflicts.len();
    if let Some(Err(e)) = stored {
        c.store_errors_total += 1;
        tracing::warn!("writing the forecast store: {e:#}");
    }
    Ok(cy.forecasts)
}
