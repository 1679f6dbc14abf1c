//! The online state of `pipeline serve`: per-aircraft tracks cleaned by the batch stage's own
//! [`Cleaner`] as snapshots arrive, put on the model's grid by the batch resampler, and one
//! forecast cycle over every aircraft with a full history (one batched network call).

use anyhow::Result;
use serde::Serialize;

use super::conflict::{conflicts, Conflict, Fan, Separation};
use crate::domains::forecast::config::ForecastConfig;
use crate::domains::forecast::metrics::{implausible_share, Envelope};
use crate::domains::forecast::models::tcfm::TcfmForecaster;
use crate::domains::forecast::models::Pos;
use crate::domains::forecast::predict::Step;
use crate::domains::forecast::stages::clean::{clean_altitudes, Cleaner};
use crate::domains::forecast::stages::points::Point;
use crate::domains::forecast::stages::resample::resample_flight;
use crate::engine::stage::StageSummary;
use crate::opensky::record::StateRow;

/// What a cycle needs besides the model.
#[derive(Debug, Clone)]
pub struct CycleOptions {
    pub k: usize,
    pub seed: u64,
    pub separation: Separation,
}

/// The tracks of every aircraft in view.
pub struct Tracks {
    cfg: &'static ForecastConfig,
    cleaner: Cleaner<'static>,
    /// Rows fed, and the clean rules' removals (the batch stage's counters).
    pub summary: StageSummary,
    /// The latest snapshot time fed.
    pub now: i64,
}

/// One aircraft whose last `history` grid points are complete: what the model forecasts from.
#[derive(Debug, Clone)]
pub struct Ready {
    pub icao24: u32,
    pub callsign: Option<String>,
    /// The grid time of the history's last point (the forecast's time zero).
    pub issue_time: i64,
    pub history: Vec<Pos>,
    /// The last cleaned position as reported (speed, track, vertical rate for the map).
    pub last: Point,
}

impl Tracks {
    pub fn new(cfg: &'static ForecastConfig) -> Self {
        Self { cfg, cleaner: Cleaner::new(&cfg.clean, &cfg.segment), summary: StageSummary::new("serve"), now: i64::MIN }
    }

    /// Feeds one snapshot's rows (one time, any aircraft order): the clean rules applied online,
    /// runs of aircraft silent for longer than `segment.max_gap_s` dropped, and every run trimmed
    /// to what a history needs (memory follows the aircraft in view).
    pub fn push(&mut self, time: i64, rows: &[StateRow]) {
        for r in rows {
            self.cleaner.push(r);
        }
        self.now = self.now.max(time);
        self.cleaner.close_idle(self.now);
        // Closed runs are the batch stage's output; online they are done with.
        drop(self.cleaner.take_output());
        let span = (self.cfg.window.history as i64 + 2) * self.cfg.resample.step_s;
        self.cleaner.trim_runs(self.now - span - self.cfg.window.max_position_gap_s);
    }

    pub fn aircraft(&self) -> usize {
        self.cleaner.aircraft()
    }

    /// Points held in all open runs (what memory grows with).
    pub fn points(&self) -> usize {
        self.cleaner.open_runs().map(|(_, r, _)| r.len()).sum()
    }

    /// The last cleaned point of every aircraft with one, by icao24.
    pub fn positions(&self) -> Vec<Point> {
        let mut v: Vec<Point> = self.cleaner.open_runs().filter_map(|(_, r, _)| r.last().cloned()).collect();
        v.sort_by_key(|p| p.icao24);
        v
    }

    /// Aircraft whose last `window.history` grid points hold no point interpolated across more
    /// than `window.max_position_gap_s` (the window stage's rule) and whose last position is at
    /// most that old: the histories a window of the batch pipeline would hold, by icao24.
    pub fn ready(&self) -> Vec<Ready> {
        let (step, hist, max_gap) = (self.cfg.resample.step_s, self.cfg.window.history, self.cfg.window.max_position_gap_s);
        // Each aircraft's clean-up and resampling on every core (a thousand of them in view).
        use rayon::prelude::*;
        let runs: Vec<(u32, &[Point])> = self.cleaner.open_runs().map(|(icao, run, _)| (icao, run)).collect();
        let mut out: Vec<Ready> = runs
            .into_par_iter()
            .filter_map(|(icao, run)| {
                let mut scratch = StageSummary::new("serve");
                let last = run.last()?;
                if self.now - last.time > max_gap {
                    return None;
                }
                let mut pts = run.to_vec();
                clean_altitudes(&self.cfg.clean, &mut pts, &mut scratch);
                let r = resample_flight("", &pts, step);
                let n = r.time.len();
                if n < hist || r.source_gap_s[n - hist..].iter().any(|g| *g > max_gap) {
                    return None;
                }
                let history = (n - hist..n).map(|i| [r.lon[i], r.lat[i], r.alt_m[i]]).collect();
                Some(Ready {
                    icao24: icao,
                    callsign: r.callsign.map(|c| c.trim().to_string()),
                    issue_time: r.time[n - 1],
                    history,
                    last: last.clone(),
                })
            })
            .collect();
        out.sort_by_key(|r| r.icao24);
        out
    }
}

/// One aircraft's forecast.
#[derive(Debug, Clone, Serialize)]
pub struct AircraftForecast {
    #[serde(skip)]
    pub ready: Ready,
    /// samples[s][j]: sample s at `issue_time + (j + 1) * step_s`.
    pub samples: Vec<Vec<Pos>>,
    /// Per future step: the samples' mean and central 50/80/95 % bands.
    pub steps: Vec<Step>,
    /// Share of the sampled grid steps outside the training flights' envelope (speed, climb, turn).
    pub implausible_share: f64,
    /// Drawn in this cycle (else kept from the last: its history has no new grid point).
    #[serde(skip)]
    pub fresh: bool,
}

impl AircraftForecast {
    /// More than 5 % of its sampled steps outside the envelope: drawn and listed, but flagged.
    pub fn plausible(&self) -> bool {
        self.implausible_share <= 0.05
    }
}

/// One forecast cycle.
pub struct Cycle {
    /// The data time of the cycle (the last snapshot's).
    pub time: i64,
    pub seconds: f64,
    /// Of it, the network's batched sampling.
    pub net_seconds: f64,
    pub aircraft_tracked: usize,
    pub positions: Vec<Point>,
    /// Every ready aircraft's forecast, by icao24 (see [`AircraftForecast::fresh`]).
    pub forecasts: Vec<AircraftForecast>,
    /// Pairs (indices into `forecasts`) with a chance of losing separation, most likely first.
    pub conflicts: Vec<Conflict>,
    pub seed: u64,
}

/// The seed of a cycle: the configured one and the cycle's data time, so a replay draws the same
/// futures every time and two cycles never share their noise.
pub fn cycle_seed(seed: u64, time: i64) -> u64 {
    seed ^ (time as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

/// Forecasts every ready aircraft whose history gained a grid point since `previous` (one
/// batched call; the others keep their forecast: the same history would only redraw the noise),
/// and the conflicts between all their fans.
pub fn cycle(
    tracks: &Tracks,
    model: &TcfmForecaster,
    future: usize,
    step_s: i64,
    env: &Envelope,
    o: &CycleOptions,
    previous: &[AircraftForecast],
) -> Result<Cycle> {
    let t0 = std::time::Instant::now();
    let before: std::collections::HashMap<(u32, i64), &AircraftForecast> =
        previous.iter().map(|f| ((f.ready.icao24, f.ready.issue_time), f)).collect();
    let (kept, new): (Vec<Ready>, Vec<Ready>) = tracks.ready().into_iter().partition(|r| before.contains_key(&(r.icao24, r.issue_time)));
    let histories: Vec<Vec<Pos>> = new.iter().map(|r| r.history.clone()).collect();
    let seed = cycle_seed(o.seed, tracks.now);
    let t_net = std::time::Instant::now();
    let fans = if histories.is_empty() { vec![] } else { model.forecast_many(&histories, future, o.k, seed)? };
    let net_seconds = t_net.elapsed().as_secs_f64();
    // Per aircraft (bands, the envelope's geodesic steps) on every core.
    use rayon::prelude::*;
    let mut forecasts: Vec<AircraftForecast> = new
        .into_par_iter()
        .zip(fans)
        .map(|(ready, samples)| {
            let last = *ready.history.last().expect("a full history");
            let implausible_share = implausible_share(std::slice::from_ref(&samples), &[last], env, step_s as f64);
            let steps = crate::domains::forecast::predict::steps_of(&samples, step_s);
            AircraftForecast { ready, samples, steps, implausible_share, fresh: true }
        })
        .collect();
    forecasts.extend(kept.into_iter().map(|ready| {
        let f = before[&(ready.icao24, ready.issue_time)];
        AircraftForecast { ready, fresh: false, ..f.clone() }
    }));
    forecasts.sort_by_key(|f| f.ready.icao24);
    let fan_refs: Vec<Fan> = forecasts
        .iter()
        .map(|f| Fan { issue_time: f.ready.issue_time, last: *f.ready.history.last().unwrap(), samples: &f.samples })
        .collect();
    let conflicts = conflicts(&fan_refs, step_s, o.separation, tracks.now);
    Ok(Cycle {
        time: tracks.now,
        seconds: t0.elapsed().as_secs_f64(),
        net_seconds,
        aircraft_tracked: tracks.aircraft(),
        positions: tracks.positions(),
        forecasts,
        conflicts,
        seed,
    })
}
