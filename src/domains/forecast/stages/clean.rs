//! Clean: raw store → `clean/states/epoch_hour=H/{part,open}.parquet` (one folder per store hour).
//!
//! Streams the store hour by hour in time order and keeps, per aircraft, only the current
//! continuous run (no silence longer than `segment.max_gap_s`), so memory follows the number of
//! aircraft in the air, not the length of the record. Each rule's removals are counted.
//! Output: runs of points, each run contiguous and time-ordered. Each point carries the longest
//! contact gap since the previous kept point, so that segment splits flights where the aircraft
//! fell silent (as traffic does on raw rows), not where cleaning removed stale positions.

use std::collections::HashMap;
use std::path::Path;

use anyhow::Result;
use geo::{Distance, Haversine, Point as GeoPoint};
use serde::{Deserialize, Serialize};

use super::points::{points_schema, points_to_batch, Point};
use crate::domains::forecast::config::{AltitudeFilter, AltitudeSource, CleanConfig, HampelConfig, SegmentConfig, VertrateCheckConfig};
use crate::engine::parquet::StreamingParquet;
use crate::engine::stage::StageSummary;
use crate::opensky::record::StateRow;
use crate::opensky::store::Store;

use crate::domains::forecast::metrics::FT_PER_M;
/// Position quantisation and latency slack added to the implied-speed test, in metres.
const JUMP_SLACK_M: f64 = 250.0;

#[derive(Default, Clone, Serialize, Deserialize)]
struct Aircraft {
    run: Vec<Point>,
    /// Time of the last row that was not stale (the aircraft was heard).
    last_contact: Option<i64>,
    /// Longest contact gap since the last kept point.
    gap_since_kept: i64,
    /// Position time (lastposupdate, else time) of each point of the run.
    pos_times: Vec<f64>,
    prev_lastposupdate: f64,
    consecutive_jumps: usize,
}

/// The rule a row breaks, if any, before the jump rule (in this order: a stale contact, no
/// position, a repeated position, on the ground, no altitude, an impossible value). `alt` is the
/// configured altitude source's value.
pub fn drop_rule(cfg: &CleanConfig, r: &StateRow, alt: f64, stale: bool, repeated: bool) -> Option<&'static str> {
    if stale {
        Some("stale_contact")
    } else if r.lat.is_nan() || r.lon.is_nan() {
        Some("no_position")
    } else if cfg.drop_repeated_positions && repeated {
        Some("repeated_position")
    } else if cfg.remove_onground && r.onground == Some(true) {
        Some("onground")
    } else if alt.is_nan() {
        Some("no_altitude")
    } else if !(-90.0..=90.0).contains(&r.lat)
        || !(-180.0..=180.0).contains(&r.lon)
        || alt < cfg.min_alt_m
        || alt > cfg.max_alt_m
        || r.velocity > cfg.max_speed_ms
        || r.velocity < 0.0
        || r.vertrate.abs() > cfg.max_vertrate_ms
    {
        Some("impossible_value")
    } else {
        None
    }
}

pub struct Cleaner<'a> {
    cfg: &'a CleanConfig,
    max_gap_s: i64,
    aircraft: HashMap<u32, Aircraft>,
    out: Vec<Point>,
    pub summary: StageSummary,
}

impl<'a> Cleaner<'a> {
    pub fn new(cfg: &'a CleanConfig, seg: &SegmentConfig) -> Self {
        Self { cfg, max_gap_s: seg.max_gap_s, aircraft: HashMap::new(), out: Vec::new(), summary: StageSummary::new("clean") }
    }

    /// Feeds one row; rows of one aircraft must arrive in time order.
    pub fn push(&mut self, r: &StateRow) {
        self.summary.rows_in += 1;
        let cfg = self.cfg;
        let ac = self.aircraft.entry(r.icao24).or_insert_with(|| Aircraft { prev_lastposupdate: f64::NAN, ..Default::default() });
        let repeated = !r.lastposupdate.is_nan() && r.lastposupdate == ac.prev_lastposupdate;
        if !r.lastposupdate.is_nan() {
            ac.prev_lastposupdate = r.lastposupdate;
        }
        let stale = !r.lastcontact.is_nan() && (r.time as f64 - r.lastcontact) > cfg.max_contact_age_s;
        if !stale {
            let gap = ac.last_contact.map_or(i64::MAX, |t| r.time - t);
            if gap > self.max_gap_s && !ac.run.is_empty() {
                // The aircraft fell silent: the current run (flight) is over.
                let run = std::mem::take(&mut ac.run);
                ac.pos_times.clear();
                ac.consecutive_jumps = 0;
                emit_run(cfg, run, &mut self.out, &mut self.summary);
            }
            ac.gap_since_kept = ac.gap_since_kept.max(gap);
            ac.last_contact = Some(r.time);
        }
        let alt = match cfg.altitude_source {
            AltitudeSource::Geo => r.geoaltitude,
            AltitudeSource::Baro => r.baroaltitude,
        };
        let rule = drop_rule(cfg, r, alt, stale, repeated);
        if let Some(rule) = rule {
            self.summary.add(rule, 1);
            return;
        }
        let pos_time = if r.lastposupdate.is_nan() { r.time as f64 } else { r.lastposupdate };
        let consistent = |p: &Point, pt: f64| {
            let dt = (pos_time - pt).abs().max(1.0);
            Haversine.distance(GeoPoint::new(p.lon, p.lat), GeoPoint::new(r.lon, r.lat)) <= cfg.max_implied_speed_ms * dt + JUMP_SLACK_M
        };
        if !self.accept_jump(r.icao24, &consistent) {
            return;
        }
        let ac = self.aircraft.get_mut(&r.icao24).expect("entered above");
        ac.consecutive_jumps = 0;
        ac.pos_times.push(pos_time);
        ac.run.push(Point {
            icao24: r.icao24,
            callsign: r.callsign,
            time: r.time,
            lat: r.lat,
            lon: r.lon,
            alt_m: alt,
            velocity: r.velocity,
            heading: r.heading,
            vertrate: r.vertrate,
            onground: r.onground,
            contact_gap_s: ac.gap_since_kept,
        });
        ac.gap_since_kept = 0;
    }

    /// The jump rule against the run's last kept positions: drops the anchor when it was the
    /// glitch, drops the new position while it disagrees (`jump_reset_after` times at most), then
    /// believes it and cuts the flight. Whether the new position is kept.
    fn accept_jump(&mut self, icao24: u32, consistent: &dyn Fn(&Point, f64) -> bool) -> bool {
        let cfg = self.cfg;
        let ac = self.aircraft.get_mut(&icao24).expect("entered by push");
        let n = ac.run.len();
        if n > 0 && !consistent(&ac.run[n - 1], ac.pos_times[n - 1]) {
            if n >= 2 && consistent(&ac.run[n - 2], ac.pos_times[n - 2]) {
                // The anchor itself was the glitch (accepted after a long position freeze): drop it.
                ac.run.pop();
                ac.pos_times.pop();
                self.summary.add("position_jump", 1);
            } else {
                ac.consecutive_jumps += 1;
                if ac.consecutive_jumps < cfg.jump_reset_after.max(1) {
                    self.summary.add("position_jump", 1);
                    return false;
                }
                // The new positions keep disagreeing with the anchor: believe them, and make
                // segment cut the flight here (a discontinuity counts as an endless gap).
                self.summary.add_changed("discontinuity_cut", 1);
                let run = std::mem::take(&mut ac.run);
                ac.pos_times.clear();
                emit_run(cfg, run, &mut self.out, &mut self.summary);
                ac.gap_since_kept = i64::MAX;
            }
        }
        true
    }

    /// Closes runs of aircraft not seen for longer than the gap before `now`.
    pub fn close_idle(&mut self, now: i64) {
        let gap = self.max_gap_s;
        let cfg = self.cfg;
        let mut idle: Vec<u32> =
            self.aircraft.iter().filter(|(_, a)| a.last_contact.is_none_or(|t| now - t > gap)).map(|(k, _)| *k).collect();
        idle.sort_unstable();
        for k in idle {
            if let Some(a) = self.aircraft.remove(&k) {
                emit_run(cfg, a.run, &mut self.out, &mut self.summary);
            }
        }
    }

    pub fn finish_all(&mut self) {
        self.close_idle(i64::MAX);
    }

    /// Points of closed runs so far (each run contiguous).
    pub fn take_output(&mut self) -> Vec<Point> {
        std::mem::take(&mut self.out)
    }

    /// Every aircraft's open run (the points kept so far of its current flight, the jump rule
    /// applied; the altitude rules need the run's points, see [`clean_altitudes`]) and the time
    /// it was last heard: what `pipeline serve` forecasts from.
    pub fn open_runs(&self) -> impl Iterator<Item = (u32, &[Point], Option<i64>)> {
        self.aircraft.iter().map(|(k, a)| (*k, a.run.as_slice(), a.last_contact))
    }

    /// Aircraft with state (an open run or a recent contact).
    pub fn aircraft(&self) -> usize {
        self.aircraft.len()
    }

    /// Forgets the points of open runs before `before`, keeping each run's last two (the jump
    /// rule's anchors): online, memory follows the aircraft in view, not their flights' lengths.
    pub fn trim_runs(&mut self, before: i64) {
        for a in self.aircraft.values_mut() {
            let n = a.run.partition_point(|p| p.time < before).min(a.run.len().saturating_sub(2));
            if n > 0 {
                a.run.drain(..n);
                a.pos_times.drain(..n);
            }
        }
    }
}

/// The altitude rules over one run (flagged altitudes replaced by interpolation in time, each
/// replacement counted): what a closed run gets in the batch stage and an open one in `serve`.
pub fn clean_altitudes(cfg: &CleanConfig, run: &mut [Point], summary: &mut StageSummary) {
    if run.is_empty() || (cfg.altitude_filter == AltitudeFilter::None && !cfg.vertrate_check.enabled) {
        return;
    }
    let alt_ft: Vec<f64> = run.iter().map(|p| p.alt_m * FT_PER_M).collect();
    let (t, vr): (Vec<i64>, Vec<f64>) = run.iter().map(|p| (p.time, p.vertrate)).unzip();
    let (bad, n_spikes) = run_altitude_flags(cfg, &t, &alt_ft, &vr);
    let n = bad.iter().filter(|o| **o).count();
    if n > 0 && n < run.len() {
        // Like traffic, the altitude value is replaced, not the row dropped: the position is
        // good. We interpolate in time between the nearest good altitudes (traffic: bfill/ffill).
        if n_spikes > 0 {
            summary.add_changed("altitude_replaced", n_spikes as u64);
        }
        if n > n_spikes {
            summary.add_changed("altitude_vertrate_replaced", (n - n_spikes) as u64);
        }
        fill_altitudes(run, &bad);
    }
}

fn emit_run(cfg: &CleanConfig, mut run: Vec<Point>, out: &mut Vec<Point>, summary: &mut StageSummary) {
    clean_altitudes(cfg, &mut run, summary);
    summary.rows_out += run.len() as u64;
    out.extend(run);
}

/// What an altitude test does on real runs: the share of points it flags as they are, and the
/// share of injected faults it catches (see [`altitude_study`]).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct AltitudeStudy {
    pub points: u64,
    pub flagged: u64,
    pub injected: u64,
    pub caught: u64,
}

impl AltitudeStudy {
    pub fn flag_rate(&self) -> f64 {
        self.flagged as f64 / self.points.max(1) as f64
    }
    pub fn recall(&self) -> f64 {
        self.caught as f64 / self.injected.max(1) as f64
    }
}

/// One run as the altitude tests see it: times (s), altitudes (ft), reported vertical rate (m/s).
#[derive(Debug, Clone, Default)]
pub struct AltitudeRun {
    pub t: Vec<i64>,
    pub alt_ft: Vec<f64>,
    pub vr_ms: Vec<f64>,
}

/// The faults [`altitude_study`] injects into real runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AltitudeFault {
    /// Every 40–80 points, a single point (half of them) or a burst of 2–3, offset by
    /// ±1,000–5,000 ft (one draw per burst).
    Spikes,
    /// Every 300–600 s, a jump of ±1,000–5,000 ft that returns to the track linearly over
    /// 60–240 s while the reported rate stays as it was (the ramps of traffic's `ga` sample).
    /// Points still off by 1,000 ft or more are the ones counted.
    Ramps,
}

/// Runs the configured altitude tests ([`run_altitude_flags`]) on each run as it is, then again
/// with `fault`s injected (seeded). Runs shorter than 60 points get none.
pub fn altitude_study(cfg: &CleanConfig, runs: &[AltitudeRun], fault: AltitudeFault, seed: u64) -> AltitudeStudy {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut s = AltitudeStudy::default();
    let sign = |rng: &mut rand_chacha::ChaCha8Rng| if rng.random_bool(0.5) { 1.0 } else { -1.0 };
    for run in runs {
        let flags = |y: &[f64]| run_altitude_flags(cfg, &run.t, y, &run.vr_ms).0;
        s.points += run.alt_ft.len() as u64;
        s.flagged += flags(&run.alt_ft).iter().filter(|f| **f).count() as u64;
        let n = run.alt_ft.len();
        if n < 60 {
            continue;
        }
        let mut y = run.alt_ft.clone();
        let mut counted = vec![false; n];
        let mut i = rng.random_range(20..60);
        while i + 20 < n {
            let off = rng.random_range(1000.0..5000.0) * sign(&mut rng);
            match fault {
                AltitudeFault::Spikes => {
                    let len = if rng.random_bool(0.5) { 1 } else { rng.random_range(2..=3) };
                    for j in i..i + len {
                        y[j] += off;
                        counted[j] = true;
                    }
                    i += rng.random_range(40..80);
                }
                AltitudeFault::Ramps => {
                    let dur = rng.random_range(60.0..240.0);
                    let mut j = i;
                    while j < n && ((run.t[j] - run.t[i]) as f64) < dur {
                        let d = off * (1.0 - (run.t[j] - run.t[i]) as f64 / dur);
                        y[j] += d;
                        counted[j] = d.abs() >= 1000.0;
                        j += 1;
                    }
                    let gap = rng.random_range(300..600);
                    while j < n && run.t[j] - run.t[i] < gap {
                        j += 1;
                    }
                    i = j;
                }
            }
        }
        let f = flags(&y);
        s.injected += counted.iter().filter(|b| **b).count() as u64;
        s.caught += counted.iter().zip(&f).filter(|(a, b)| **a && **b).count() as u64;
    }
    s
}

/// Replaces the flagged altitudes by linear interpolation in time between the nearest
/// unflagged neighbours (or the nearest one at the ends of the run).
fn fill_altitudes(run: &mut [Point], bad: &[bool]) {
    let good: Vec<usize> = (0..run.len()).filter(|i| !bad[*i]).collect();
    if good.is_empty() {
        return;
    }
    let mut g = 0; // good[g] is the last good index <= i (or the first one)
    for i in 0..run.len() {
        while g + 1 < good.len() && good[g + 1] <= i {
            g += 1;
        }
        if !bad[i] {
            continue;
        }
        let (a, b) = if good[g] > i { (good[g], good[g]) } else { (good[g], good.get(g + 1).copied().unwrap_or(good[g])) };
        let (ta, tb) = (run[a].time, run[b].time);
        let w = if tb > ta { (run[i].time - ta) as f64 / (tb - ta) as f64 } else { 0.0 };
        run[i].alt_m = run[a].alt_m + (run[b].alt_m - run[a].alt_m) * w;
    }
}

/// The configured altitude test over one run's altitudes in feet (all false for `none`).
pub fn altitude_flags(cfg: &CleanConfig, alt_ft: &[f64]) -> Vec<bool> {
    match cfg.altitude_filter {
        AltitudeFilter::Hampel => hampel_outliers(alt_ft, &cfg.hampel),
        AltitudeFilter::Traffic => altitude_outliers(alt_ft, &cfg.altitude_filter_kernels),
        AltitudeFilter::None => vec![false; alt_ft.len()],
    }
}

/// The altitude flags of one run as the clean stage sets them: the spike test, then the
/// vertical-rate check (times in seconds, altitudes in feet, reported vertical rate in m/s),
/// and how many of them the spike test set.
pub fn run_altitude_flags(cfg: &CleanConfig, t: &[i64], alt_ft: &[f64], vr: &[f64]) -> (Vec<bool>, usize) {
    let mut bad = altitude_flags(cfg, alt_ft);
    let spikes = bad.iter().filter(|b| **b).count();
    if cfg.vertrate_check.enabled {
        for (b, v) in bad.iter_mut().zip(vertrate_outliers(t, alt_ft, vr, &cfg.vertrate_check)) {
            *b |= v;
        }
    }
    (bad, spikes)
}

/// A held rate below this is level flight (rounded to 64 ft/min, a cruise reports ±0.33 or
/// ±0.65 m/s for many minutes), not a rate that stopped updating, m/s.
const STALE_MIN_RATE_MS: f64 = 2.0;

/// Altitudes that move faster than the reported vertical rate allows. With C the running
/// integral of the reported rate (trapezoids), the residual r = alt − C of a real flight drifts
/// slowly. Walking the run in time order, a point is accepted when r lies within
/// `slack_ft + step_ms · (last step) + drift_ms · (time since the last accepted point)` of a
/// running level (an exponential mean of accepted residuals, time constant `tau_s`); other
/// points are flagged. Flagged points that agree with the first of them (their residuals, or
/// their altitudes: a frozen altitude under a stale rate after landing) within the slack and
/// the step term for `believe_after_s` are believed, and the level restarts there. Points after
/// a step longer than `max_step_s` (the rate is instantaneous), or whose rate (or the previous
/// point's) is missing or stale (a climb or descent rate unchanged for `stale_after_s`), are not
/// judged: they are accepted and the level restarts on them. A run where under half the rows
/// carry a rate is not judged at all.
pub fn vertrate_outliers(t: &[i64], alt_ft: &[f64], vr_ms: &[f64], cfg: &VertrateCheckConfig) -> Vec<bool> {
    let n = t.len();
    let mut flags = vec![false; n];
    if n < 2 || vr_ms.iter().filter(|v| v.is_finite()).count() * 2 < n {
        return flags;
    }
    let mut known: Vec<bool> = vr_ms.iter().map(|v| v.is_finite()).collect();
    let mut changed_at = t[0];
    for i in 1..n {
        if vr_ms[i] != vr_ms[i - 1] {
            changed_at = t[i];
        }
        if vr_ms[i].abs() >= STALE_MIN_RATE_MS && (t[i] - changed_at) as f64 > cfg.stale_after_s {
            known[i] = false;
        }
    }
    let vr: Vec<f64> = vr_ms.iter().map(|v| if v.is_finite() { v * FT_PER_M } else { 0.0 }).collect();
    let mut c = vec![0.0; n];
    for i in 1..n {
        c[i] = c[i - 1] + 0.5 * (vr[i - 1] + vr[i]) * (t[i] - t[i - 1]) as f64;
    }
    let r: Vec<f64> = alt_ft.iter().zip(&c).map(|(a, c)| a - c).collect();
    let (step, drift) = (cfg.step_ms * FT_PER_M, cfg.drift_ms * FT_PER_M);
    let (mut level, mut acc) = (r[0], 0usize);
    let mut chain: Option<usize> = None;
    for i in 1..n {
        let since = (t[i] - t[acc]) as f64;
        let near = cfg.slack_ft + step * (t[i] - t[i - 1]) as f64;
        if !(known[i] && known[i - 1]) || (t[i] - t[i - 1]) as f64 > cfg.max_step_s {
            (level, acc, chain) = (r[i], i, None);
            continue;
        }
        if (r[i] - level).abs() <= near + drift * since {
            level += (r[i] - level) * (1.0 - (-since / cfg.tau_s).exp());
            (acc, chain) = (i, None);
            continue;
        }
        flags[i] = true;
        match chain {
            Some(k) if (r[i] - r[k]).abs() <= near || (alt_ft[i] - alt_ft[k]).abs() <= near => {
                if (t[i] - t[k]) as f64 >= cfg.believe_after_s {
                    flags[k..=i].iter_mut().for_each(|f| *f = false);
                    (level, acc, chain) = (r[i], i, None);
                }
            }
            _ => chain = Some(i),
        }
    }
    flags
}

/// A Hampel-type test on the running median's residual: with m = medfilt(y, w) and r = y − m, a
/// point is a spike when |r| > max(n_sigma · σ̂, floor_ft), σ̂ = 1.4826/√2 · median(|Δy|) over its
/// window (the MAD scale of white noise, taken on the steps). The median filter removes any
/// monotonic climb or descent exactly (the median of a monotonic window is its centre), so r is
/// noise, spikes, and the bottom of a V (a touch-and-go: r ≈ w/3 steps there); a scale from the
/// steps grows with the climb rate and so keeps V's, where the MAD of r (classic Hampel) grows with
/// the V itself and hides the spikes in it (measured on ga: 97 % recall against 99.8 %). A burst of
/// up to w/2 points moves neither the median nor the scale (it adds only two large steps).
/// Series shorter than the window are judged as a whole.
pub fn hampel_outliers(y: &[f64], cfg: &HampelConfig) -> Vec<bool> {
    let n = y.len();
    let w = cfg.window.min(if n % 2 == 1 { n } else { n.saturating_sub(1) });
    if w < 3 {
        return vec![false; n];
    }
    let m = median_filter(y, w);
    let r: Vec<f64> = y.iter().zip(&m).map(|(a, b)| (a - b).abs()).collect();
    let dy: Vec<f64> = y.windows(2).map(|p| (p[1] - p[0]).abs()).collect();
    let h = w / 2;
    let mut scratch = Vec::with_capacity(w);
    (0..n)
        .map(|i| {
            if r[i] <= cfg.floor_ft {
                return false; // the common case: no need for the scale
            }
            // The window slides inside the run at its ends, so every point is judged on w − 1 steps.
            let lo = i.saturating_sub(h).min(n - w);
            scratch.clear();
            scratch.extend_from_slice(&dy[lo..lo + w - 1]);
            r[i] > cfg.n_sigma * std::f64::consts::FRAC_1_SQRT_2 * 1.4826 * median_of(&mut scratch)
        })
        .collect()
}

/// traffic's `FilterAboveSigmaMedian` test, literally: with m = medfilt(y, k), e² = (y − m)²,
/// a point is an outlier when e² > sqrt(medfilt(e², k)). (traffic compares a squared error with a
/// root; we keep that, in feet, so that results match.) Kernels longer than the series are
/// skipped; each kernel of the cascade runs on the series and their outliers are united.
/// Unlike scipy's zero padding (which flags the end of every descent), the series is extended
/// by odd reflection, see [`pad_odd`].
pub fn altitude_outliers(y: &[f64], kernels: &[usize]) -> Vec<bool> {
    let mut out = vec![false; y.len()];
    let mut scratch = Vec::new();
    for &k in kernels {
        if k < 3 || k > y.len() {
            continue;
        }
        let m = median_filter(y, k);
        let e2: Vec<f64> = y.iter().zip(&m).map(|(a, b)| (a - b) * (a - b)).collect();
        let h = k / 2;
        for i in 0..y.len() {
            // e² = 0 is never above a root of a non-negative median, so the second median is
            // needed only where the point deviates at all (few points): select, don't slide.
            if e2[i] == 0.0 {
                continue;
            }
            let (lo, hi) = (i.saturating_sub(h), (i + h + 1).min(y.len()));
            scratch.clear();
            scratch.extend_from_slice(&e2[lo..hi]);
            if e2[i] > median_of(&mut scratch).sqrt() {
                out[i] = true;
            }
        }
    }
    out
}

/// Median of a non-empty slice (reorders it).
fn median_of(v: &mut [f64]) -> f64 {
    let n = v.len();
    let (_, hi, _) = v.select_nth_unstable_by(n / 2, f64::total_cmp);
    let hi = *hi;
    if n % 2 == 1 {
        hi
    } else {
        let lo = v[..n / 2].iter().copied().fold(f64::NEG_INFINITY, f64::max);
        0.5 * (lo + hi)
    }
}

/// Odd reflection about the end points (y[−j] = 2·y[0] − y[j]): a straight climb or descent
/// continues straight, so the ends of a run are not judged against a bent window.
pub fn pad_odd(y: &[f64], h: usize) -> Vec<f64> {
    let n = y.len();
    let mut p = Vec::with_capacity(n + 2 * h);
    if n == 0 {
        return p;
    }
    for j in (1..=h).rev() {
        p.push(2.0 * y[0] - y[j.min(n - 1)]);
    }
    p.extend_from_slice(y);
    for j in 1..=h {
        p.push(2.0 * y[n - 1] - y[(n - 1).saturating_sub(j)]);
    }
    p
}

/// Centred running median of odd width `k` over the odd-reflected series; O(n·k) on a sorted window.
pub fn median_filter(y: &[f64], k: usize) -> Vec<f64> {
    let h = k / 2;
    let n = y.len();
    let p = pad_odd(y, h);
    let mut out = Vec::with_capacity(n);
    if n == 0 {
        return out;
    }
    // Values are finite (NaN altitudes never reach the filter), so plain `<` orders them.
    let mut win: Vec<f64> = p[..2 * h + 1].to_vec();
    win.sort_by(f64::total_cmp);
    out.push(win[h]);
    for i in 1..n {
        let old = p[i - 1];
        let pos = win.partition_point(|x| *x < old);
        win.remove(pos);
        let new = p[i + 2 * h];
        let pos = win.partition_point(|x| *x < new);
        win.insert(pos, new);
        out.push(win[h]);
    }
    out
}

/// The state the next hour resumes from: every aircraft's open run after the hour whose chained
/// identity is `chain`.
#[derive(Serialize, Deserialize)]
struct Carry {
    chain: String,
    aircraft: Vec<(u32, Aircraft)>,
}

const CARRY: &str = "_carry.bin";

fn read_carry(path: &Path) -> Option<Carry> {
    let bytes = std::fs::read(path).ok()?;
    bincode::serde::decode_from_slice(&bytes, bincode::config::standard()).ok().map(|(c, _)| c)
}

/// Runs the clean stage over a store, hour by hour, into `<dir>/states/epoch_hour=H/part.parquet`
/// (the runs that ended while hour H was read) and the last hour's `open.parquet` (runs still
/// open when the store ends). Hour H's identity chains the identities of every hour up to it (a
/// run carries state across hours), so after one more hour is ingested the hours before it are
/// reused and cleaning resumes from the state the previous run left after its last hour
/// (`_carry.bin`); a changed earlier hour recomputes from the start. The output equals a run
/// from scratch: each hour's part is what the whole-store pass writes for that hour.
///
/// Aircraft are independent, so they are sharded by icao24 over the cores (a shard keeps its
/// aircraft for the whole run, so results do not depend on the shard count); a reader thread
/// decodes the next hour meanwhile. Row order is shard by shard within each hour, so the shard
/// count is part of the setup. `reuse` false (`--force`) recomputes every hour.
pub fn run(store: &Store, cfg: &CleanConfig, seg: &SegmentConfig, dir: &Path, reuse: bool, show_progress: bool) -> Result<StageSummary> {
    use crate::engine::parts::{self, Ledger, PartRecord};
    use crate::engine::util::fingerprint;
    use rayon::prelude::*;
    let t0 = std::time::Instant::now();
    let parts = store.partitions()?;
    let shards = rayon::current_num_threads().clamp(1, 8);
    let cfg_json = serde_json::to_string(cfg)?;
    let setup = fingerprint([crate::engine::pipeline::code_identity(), cfg_json, seg.max_gap_s.to_string(), shards.to_string()]);
    let root = dir.join("states");
    let ledger = if reuse { Ledger::load(dir, &setup) } else { Ledger::default() };
    let mut chains = Vec::with_capacity(parts.len());
    for p in &parts {
        let prev = chains.last().cloned().unwrap_or_default();
        chains.push(fingerprint([prev, p.hour.to_string(), store.hour_identity(p)?]));
    }
    let part_file = |hour: i64| parts::part_dir(&root, hour).join(parts::CLOSED);
    let mut records: Vec<PartRecord> =
        parts.iter().zip(&chains).map_while(|(p, c)| ledger.reusable(p.hour, c, &part_file(p.hour)).cloned()).collect();
    let carry = match records.len() {
        0 => None,
        n => read_carry(&dir.join(CARRY)).filter(|c| c.chain == chains[n - 1]),
    };
    if carry.is_none() {
        // Only the state after the last hour is kept: an earlier change recomputes all.
        records.clear();
    }
    let reused = records.len();
    let mut cleaners: Vec<Cleaner> = (0..shards).map(|_| Cleaner::new(cfg, seg)).collect();
    for (k, a) in carry.map(|c| c.aircraft).unwrap_or_default() {
        cleaners[k as usize % shards].aircraft.insert(k, a);
    }
    let todo = &parts[reused..];
    let pb = show_progress.then(|| crate::engine::util::progress(todo.len() as u64, "clean"));
    std::thread::scope(|scope| -> Result<()> {
        let (tx, rx) = std::sync::mpsc::sync_channel::<Result<(i64, Vec<StateRow>)>>(1);
        scope.spawn(move || {
            for p in todo {
                let r = store.read_partition(p).map(|rows| (p.hour, rows));
                let failed = r.is_err();
                if tx.send(r).is_err() || failed {
                    return;
                }
            }
        });
        for msg in rx {
            let (hour, rows) = msg?;
            let done: Vec<(arrow_array::RecordBatch, StageSummary)> = cleaners
                .par_iter_mut()
                .enumerate()
                .map(|(k, c)| {
                    for r in rows.iter().filter(|r| r.icao24 as usize % shards == k) {
                        c.push(r);
                    }
                    c.close_idle((hour + 1) * 3600);
                    (points_to_batch(&c.take_output(), None), std::mem::replace(&mut c.summary, StageSummary::new("clean")))
                })
                .collect();
            let mut writer = StreamingParquet::create(&part_file(hour), points_schema(false))?;
            let mut summary = StageSummary::new("clean");
            for (b, s) in &done {
                writer.write(b)?;
                summary.merge(s);
            }
            writer.finish()?;
            records.push(PartRecord { key: hour, input: chains[records.len()].clone(), summary });
            if let Some(pb) = &pb {
                pb.inc(1);
            }
        }
        Ok(())
    })?;
    let keys: Vec<i64> = parts.iter().map(|p| p.hour).collect();
    let mut tail = StageSummary::new("clean");
    if let (Some(last), Some(chain)) = (keys.last(), chains.last()) {
        let mut aircraft: Vec<(u32, Aircraft)> = Vec::new();
        for c in &cleaners {
            aircraft.extend(c.aircraft.iter().map(|(k, a)| (*k, a.clone())));
        }
        aircraft.sort_unstable_by_key(|(k, _)| *k);
        let bytes = bincode::serde::encode_to_vec(Carry { chain: chain.clone(), aircraft }, bincode::config::standard())?;
        crate::engine::util::write_bytes_atomic(&dir.join(CARRY), &bytes)?;
        let mut writer = StreamingParquet::create(&parts::part_dir(&root, *last).join(parts::OPEN), points_schema(false))?;
        for c in &mut cleaners {
            c.finish_all();
            writer.write(&points_to_batch(&c.take_output(), None))?;
            tail.merge(&c.summary);
        }
        writer.finish()?;
    }
    parts::remove_stale_open(&root, &keys)?;
    parts::remove_other_parts(&root, &keys)?;
    let mut summary = StageSummary::new("clean");
    for r in &records {
        summary.merge(&r.summary);
    }
    summary.merge(&tail);
    Ledger { setup, parts: records }.save(dir)?;
    if let Some(pb) = pb {
        pb.finish_and_clear();
    }
    summary.parts = Some((reused as u64, keys.len() as u64));
    summary.seconds = t0.elapsed().as_secs_f64();
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::opensky::record::{parse_icao, ShortStr};

    /// Real consecutive rows of 39b415 (savan, 2022-03-16 09:03), one per second.
    fn real_rows() -> Vec<StateRow> {
        let raw = [
            (1647421385, 43.21407, 6.774968, 3535.68, 1647421383.84),
            (1647421386, 43.213852, 6.77652, 3535.68, 1647421385.372),
            (1647421387, 43.213715, 6.777734, 3550.92, 1647421386.62),
            (1647421388, 43.213558, 6.778891, 3558.54, 1647421387.552),
        ];
        let mut rows = Vec::new();
        for k in 0..10 {
            // Continue the four-second pattern along the track (still climbing) so kernels have room.
            for (t, lat, lon, alt, lpu) in raw {
                let dt = (k * 4) as i64;
                let mut r = StateRow::new(t + dt, parse_icao("39b415").unwrap());
                r.lat = lat - 0.0006 * k as f64;
                r.lon = lon + 0.0047 * k as f64;
                r.baroaltitude = alt + 30.48 * k as f64;
                r.lastposupdate = lpu + dt as f64;
                r.lastcontact = (t + dt) as f64;
                r.velocity = 84.369;
                r.callsign = ShortStr::new("SAVAN17");
                rows.push(r);
            }
        }
        rows
    }

    fn clean(rows: &[StateRow], cfg: &CleanConfig) -> (Vec<Point>, StageSummary) {
        let seg = SegmentConfig::default();
        let mut c = Cleaner::new(cfg, &seg);
        for r in rows {
            c.push(r);
        }
        c.finish_all();
        (c.take_output(), c.summary.clone())
    }

    fn no_filter() -> CleanConfig {
        let vertrate_check = VertrateCheckConfig { enabled: false, ..Default::default() };
        CleanConfig { altitude_filter: AltitudeFilter::None, vertrate_check, ..CleanConfig::default() }
    }

    #[test]
    fn real_rows_pass_untouched() {
        let rows = real_rows();
        let (out, s) = clean(&rows, &CleanConfig::default());
        assert_eq!(out.len(), rows.len(), "{:?}", s.counts);
        assert_eq!(s.rows_out, rows.len() as u64);
    }

    #[test]
    fn stale_contact_is_dropped() {
        let mut rows = real_rows();
        rows[7].lastcontact = rows[7].time as f64 - 16.0;
        rows[8].lastcontact = rows[8].time as f64 - 15.0; // exactly at the limit: kept
        let (out, s) = clean(&rows, &no_filter());
        assert_eq!(s.counts.get("stale_contact"), Some(&1));
        assert_eq!(out.len(), rows.len() - 1);
        assert!(out.iter().all(|p| p.time != rows[7].time));
    }

    #[test]
    fn unchanged_lastposupdate_carries_no_new_position() {
        let mut rows = real_rows();
        rows[5].lastposupdate = rows[4].lastposupdate;
        rows[5].lat = rows[4].lat;
        rows[5].lon = rows[4].lon;
        let (out, s) = clean(&rows, &no_filter());
        assert_eq!(s.counts.get("repeated_position"), Some(&1));
        assert!(out.iter().all(|p| p.time != rows[5].time));
        let (out2, s2) = clean(&rows, &CleanConfig { drop_repeated_positions: false, ..no_filter() });
        assert_eq!(out2.len(), rows.len());
        assert!(!s2.counts.contains_key("repeated_position"));
    }

    #[test]
    fn missing_position_altitude_and_impossible_values() {
        let mut rows = real_rows();
        rows[2].lat = f64::NAN;
        rows[3].baroaltitude = f64::NAN;
        rows[4].baroaltitude = 25_000.0;
        rows[6].velocity = 900.0;
        rows[9].onground = Some(true);
        let (out, s) = clean(&rows, &no_filter());
        assert_eq!(s.counts.get("no_position"), Some(&1));
        assert_eq!(s.counts.get("no_altitude"), Some(&1));
        assert_eq!(s.counts.get("impossible_value"), Some(&2));
        assert_eq!(out.len(), rows.len() - 4, "on-ground rows stay by default");
        let (_, s2) = clean(&rows, &CleanConfig { remove_onground: true, ..no_filter() });
        assert_eq!(s2.counts.get("onground"), Some(&1));
    }

    #[test]
    fn spoofed_position_is_a_jump() {
        let mut rows = real_rows();
        rows[20].lat += 1.0; // 111 km away for one second
        let (out, s) = clean(&rows, &no_filter());
        assert_eq!(s.counts.get("position_jump"), Some(&1));
        assert_eq!(out.len(), rows.len() - 1);
        assert!(out.iter().all(|p| p.time != rows[20].time));
    }

    #[test]
    fn altitude_spike_is_replaced_by_the_median_filter() {
        let mut rows = real_rows();
        let truth = rows[17].baroaltitude;
        rows[17].baroaltitude += 900.0; // a 3,000 ft glitch, physically possible on its own
        let (out, s) = clean(&rows, &CleanConfig::default());
        assert!(
            s.changed.get("altitude_replaced").copied().unwrap_or(0) >= 1 && !s.counts.contains_key("altitude_replaced"),
            "{:?}",
            s.changed
        );
        assert_eq!(out.len(), rows.len(), "the row (and its good position) stays");
        let fixed = out.iter().find(|p| p.time == rows[17].time).unwrap().alt_m;
        assert!((fixed - truth).abs() < 20.0, "interpolated from its neighbours: {fixed} vs {truth}");
        let (out2, _) = clean(&rows, &no_filter());
        assert_eq!(out2.iter().find(|p| p.time == rows[17].time).unwrap().alt_m, truth + 900.0);
    }

    #[test]
    fn silence_longer_than_the_gap_starts_a_new_run() {
        let mut rows = real_rows();
        for r in rows.iter_mut().skip(20) {
            r.time += 700;
            r.lastcontact += 700.0;
            r.lastposupdate += 700.0;
        }
        let (out, _) = clean(&rows, &no_filter());
        let gaps: Vec<i64> = out.iter().map(|p| p.contact_gap_s).collect();
        assert!(gaps[20] > 600 && gaps[20] <= 701, "{gaps:?}");
        assert!(gaps[21..].iter().all(|g| *g <= 4));
    }

    /// The runs the clean stage would hand the altitude tests, for one shared recording set:
    /// every other rule applied, the altitude tests off.
    fn real_runs(set: &str) -> Vec<AltitudeRun> {
        // The state files only, as the pipelines' configs name them (n202ga also holds its segment list).
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/opensky").join(set).join("states_*");
        let files = crate::opensky::source::collect_sources(&[dir.clone()]).unwrap().files;
        assert!(!files.is_empty(), "no recordings in {}", dir.display());
        let mut rows = Vec::new();
        for f in &files {
            crate::opensky::source::read_source(f, &mut |r| rows.push(r)).unwrap();
        }
        rows.sort_by_key(|r| r.time);
        let (points, _) = clean(&rows, &no_filter());
        let mut runs: Vec<AltitudeRun> = Vec::new();
        for (k, p) in points.iter().enumerate() {
            if k == 0 || p.contact_gap_s > SegmentConfig::default().max_gap_s || p.icao24 != points[k - 1].icao24 {
                runs.push(AltitudeRun::default());
            }
            let r = runs.last_mut().unwrap();
            r.t.push(p.time);
            r.alt_ft.push(p.alt_m * FT_PER_M);
            r.vr_ms.push(p.vertrate);
        }
        runs
    }

    /// Issue 10's bar for the default rule, measured on real flights: under 1 % of the points of
    /// clean traffic flagged, at least 99 % of injected 1,000+ ft spikes caught. Runs whose own
    /// altitudes are broken (more than 1 % of their steps jump 1,000 ft or more: ga's
    /// transponders that alternate between two levels) are measured apart: a spike hidden among
    /// real ones cannot be told from them. traffic's literal rule is printed beside it (run with
    /// --nocapture for the table in ARCHITECTURE.md).
    #[test]
    fn hampel_rule_keeps_real_altitudes_and_catches_injected_spikes() {
        // The spike test alone (the vertical-rate check has its own test below).
        let off = VertrateCheckConfig { enabled: false, ..Default::default() };
        let hampel = CleanConfig { vertrate_check: off.clone(), ..CleanConfig::default() };
        let traffic = CleanConfig { altitude_filter: AltitudeFilter::Traffic, vertrate_check: off, ..CleanConfig::default() };
        let pct = |x: f64| 100.0 * x;
        for set in ["paris", "savan", "ga", "noisy"] {
            let runs = real_runs(set);
            let (ok, broken): (Vec<_>, Vec<_>) = runs.into_iter().partition(|r| {
                let jumps = r.alt_ft.windows(2).filter(|p| (p[1] - p[0]).abs() >= 1000.0).count();
                jumps as f64 <= 0.01 * r.alt_ft.len() as f64
            });
            let spikes = AltitudeFault::Spikes;
            let (h, t, hb) = (
                altitude_study(&hampel, &ok, spikes, 7),
                altitude_study(&traffic, &ok, spikes, 7),
                altitude_study(&hampel, &broken, spikes, 7),
            );
            println!(
                "{set}: {} runs, {} points: hampel flags {:.3} %, catches {:.2} % of {} injected; traffic flags {:.2} %, catches {:.2} % | {} broken runs, {} points: hampel flags {:.2} %, catches {:.2} %",
                ok.len(), h.points, pct(h.flag_rate()), pct(h.recall()), h.injected, pct(t.flag_rate()), pct(t.recall()),
                broken.len(), hb.points, pct(hb.flag_rate()), pct(hb.recall())
            );
            assert!(h.injected > 300, "{set}: too few spikes injected to measure ({})", h.injected);
            assert!(h.recall() >= 0.99, "{set}: hampel caught {:.2} % of the injected spikes", pct(h.recall()));
            if set != "noisy" {
                // noisy is chosen for its faults; the others are traffic as recorded.
                let all = h.points + hb.points;
                assert!(
                    ((h.flagged + hb.flagged) as f64) < 0.01 * all as f64,
                    "{set}: hampel flags {:.2} % of real altitudes",
                    pct((h.flagged + hb.flagged) as f64 / all as f64)
                );
                assert!(t.flagged > 2 * h.flagged, "{set}: traffic's rule should flag far more than hampel");
            }
        }
    }

    /// The default altitude tests (spikes and the vertical-rate check) on real flights: under
    /// 1 % of the points of recorded traffic flagged (savan, paris; ga's own ramps are real
    /// faults), and the points of injected glitch-and-ramp faults still 1,000 ft off caught
    /// (99 % on savan, which reports a fresh rate nearly everywhere; less where rates are
    /// missing or stale and the check cannot judge), which the spike test alone misses. Run with
    /// --nocapture for the table in ARCHITECTURE.md.
    #[test]
    fn vertrate_check_catches_ramps_the_spike_test_misses() {
        let all = CleanConfig::default();
        let spikes_only =
            CleanConfig { vertrate_check: VertrateCheckConfig { enabled: false, ..Default::default() }, ..CleanConfig::default() };
        let pct = |x: f64| 100.0 * x;
        for set in ["paris", "savan", "ga"] {
            let runs = real_runs(set);
            let (with, without) =
                (altitude_study(&all, &runs, AltitudeFault::Ramps, 11), altitude_study(&spikes_only, &runs, AltitudeFault::Ramps, 11));
            println!(
                "{set}: {} runs, {} points: spike test + vertical-rate check flag {:.3} % (spike test alone {:.3} %), catch {:.2} % of {} ramp points (spike test alone {:.2} %)",
                runs.len(), with.points, pct(with.flag_rate()), pct(without.flag_rate()), pct(with.recall()), with.injected, pct(without.recall())
            );
            assert!(with.injected > 1000, "{set}: too few ramp points to measure ({})", with.injected);
            // savan reports a fresh rate nearly everywhere; paris holds aircraft without rates
            // and ga stale ones, where the check cannot judge.
            let bar = match set {
                "savan" => 0.99,
                "paris" => 0.90,
                _ => 0.80,
            };
            assert!(with.recall() >= bar, "{set}: caught {:.2} % of the ramp points", pct(with.recall()));
            assert!(without.recall() < 0.5, "{set}: the spike test alone should miss ramps ({:.2} %)", pct(without.recall()));
            if set != "ga" {
                assert!(with.flag_rate() < 0.01, "{set}: flags {:.2} % of real altitudes", pct(with.flag_rate()));
            }
        }
        // The authors' 1-min segments: an instantaneous rate says little over a minute, so the
        // check leaves them alone (before max_step_s it moved 41 of their climb altitudes).
        let check = &all.vertrate_check;
        let moved: usize =
            real_runs("n202ga").iter().map(|r| vertrate_outliers(&r.t, &r.alt_ft, &r.vr_ms, check).iter().filter(|f| **f).count()).sum();
        assert_eq!(moved, 0, "n202ga: the check flagged {moved} altitudes of 1-min steps");
    }

    /// traffic's `ga` sample, 3924a4 on 2020-08-29: at 08:55:45 the altitude falls from
    /// 7,323 m to 2,697 m in 10 s and climbs back linearly at 15 m/s for four minutes while the
    /// aircraft reports level flight. Cleaned, the altitude there stays near the level.
    #[test]
    fn real_glitch_ramp_is_replaced() {
        let f = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/opensky/ga/states_2020-08-29-08.csv.tar");
        let mut rows = Vec::new();
        crate::opensky::source::read_source(&f, &mut |r| rows.push(r)).unwrap();
        let icao = parse_icao("3924a4").unwrap();
        rows.retain(|r| r.icao24 == icao);
        rows.sort_by_key(|r| r.time);
        let at = |out: &[Point], t: i64| out.iter().filter(|p| (p.time - t).abs() <= 5).map(|p| p.alt_m).next().unwrap();
        let glitch_start = 1598691345; // 2020-08-29 08:55:45 UTC
        let (raw, _) = clean(&rows, &no_filter());
        let (out, s) = clean(&rows, &CleanConfig::default());
        for dt in [15, 60, 120, 200] {
            let (before, after) = (at(&raw, glitch_start + dt), at(&out, glitch_start + dt));
            assert!(before < 6800.0, "the recording has the ramp at +{dt} s: {before}");
            assert!((after - 7320.0).abs() < 150.0, "+{dt} s: cleaned {after} m, raw {before} m");
        }
        assert!(s.changed.get("altitude_vertrate_replaced").copied().unwrap_or(0) > 40, "{:?}", s.changed);
        assert_eq!(out.len(), raw.len(), "values are replaced, rows stay");
    }

    #[test]
    fn median_filter_matches_a_naive_one() {
        let y: Vec<f64> = (0..300).map(|i| ((i * 7919) % 101) as f64 + (i / 10) as f64).collect();
        for k in [3, 17, 53] {
            let fast = median_filter(&y, k);
            let p = pad_odd(&y, k / 2);
            for i in 0..y.len() {
                let mut w = p[i..i + k].to_vec();
                w.sort_by(f64::total_cmp);
                assert_eq!(fast[i], w[k / 2], "k={k} i={i}");
            }
        }
        // A straight climb is its own median everywhere, ends included.
        let climb: Vec<f64> = (0..100).map(|i| 1000.0 + 25.0 * i as f64).collect();
        for k in [17, 53] {
            assert_eq!(median_filter(&climb, k), climb);
        }
    }
}
