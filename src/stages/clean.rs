//! Clean: raw store → `clean/states.parquet`.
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

use super::points::{points_schema, points_to_batch, Point};
use super::StageSummary;
use crate::config::{CleanConfig, SegmentConfig};
use crate::ingest::record::StateRow;
use crate::store::{StreamingParquet, Store};

const FT_PER_M: f64 = 1.0 / 0.3048;
/// Position quantisation and latency slack added to the implied-speed test, in metres.
const JUMP_SLACK_M: f64 = 250.0;

#[derive(Default)]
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
        let alt = if cfg.altitude_source == "geo" { r.geoaltitude } else { r.baroaltitude };
        let rule = if stale {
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
        };
        if let Some(rule) = rule {
            self.summary.add(rule, 1);
            return;
        }
        let pos_time = if r.lastposupdate.is_nan() { r.time as f64 } else { r.lastposupdate };
        let consistent = |p: &Point, pt: f64| {
            let dt = (pos_time - pt).abs().max(1.0);
            Haversine.distance(GeoPoint::new(p.lon, p.lat), GeoPoint::new(r.lon, r.lat)) <= cfg.max_implied_speed_ms * dt + JUMP_SLACK_M
        };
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
                    return;
                }
                // The new positions keep disagreeing with the anchor: believe them, and make
                // segment cut the flight here (a discontinuity counts as an endless gap).
                self.summary.add("position_discontinuity", 1);
                let run = std::mem::take(&mut ac.run);
                ac.pos_times.clear();
                emit_run(cfg, run, &mut self.out, &mut self.summary);
                ac.gap_since_kept = i64::MAX;
            }
        }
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
}

fn emit_run(cfg: &CleanConfig, mut run: Vec<Point>, out: &mut Vec<Point>, summary: &mut StageSummary) {
    if run.is_empty() {
        return;
    }
    if !cfg.altitude_filter_kernels.is_empty() {
        let alt_ft: Vec<f64> = run.iter().map(|p| p.alt_m * FT_PER_M).collect();
        let outlier = altitude_outliers(&alt_ft, &cfg.altitude_filter_kernels);
        let n = outlier.iter().filter(|o| **o).count();
        if n > 0 {
            summary.add("altitude_outlier", n as u64);
            let mut i = 0;
            run.retain(|_| {
                i += 1;
                !outlier[i - 1]
            });
        }
    }
    summary.rows_out += run.len() as u64;
    out.extend(run);
}

/// traffic's `FilterAboveSigmaMedian` test, literally: with m = medfilt(y, k), e² = (y − m)²,
/// a point is an outlier when e² > sqrt(medfilt(e², k)). (traffic compares a squared error with a
/// root; we keep that, in feet, so that results match.) Kernels longer than the series are
/// skipped; each kernel of the cascade runs on the series and their outliers are united.
/// Unlike scipy's zero padding, windows shrink at the ends, so a run's first and last points
/// are not judged against zeros.
pub fn altitude_outliers(y: &[f64], kernels: &[usize]) -> Vec<bool> {
    let mut out = vec![false; y.len()];
    for &k in kernels {
        if k < 3 || k > y.len() {
            continue;
        }
        let m = median_filter(y, k);
        let e2: Vec<f64> = y.iter().zip(&m).map(|(a, b)| (a - b) * (a - b)).collect();
        let s = median_filter(&e2, k);
        for i in 0..y.len() {
            if e2[i] > s[i].sqrt() {
                out[i] = true;
            }
        }
    }
    out
}

/// Centred running median of odd width `k` (windows shrink at the ends); O(n·k) on a sorted window.
pub fn median_filter(y: &[f64], k: usize) -> Vec<f64> {
    let h = k / 2;
    let n = y.len();
    let mut win: Vec<f64> = Vec::with_capacity(k + 1);
    let mut out = Vec::with_capacity(n);
    let insert = |w: &mut Vec<f64>, v: f64| {
        let pos = w.partition_point(|x| x.total_cmp(&v).is_lt());
        w.insert(pos, v);
    };
    for v in y.iter().take(h.min(n)) {
        insert(&mut win, *v);
    }
    for i in 0..n {
        if i + h < n {
            insert(&mut win, y[i + h]);
        }
        if i > h {
            let v = y[i - h - 1];
            let pos = win.partition_point(|x| x.total_cmp(&v).is_lt());
            win.remove(pos);
        }
        let len = win.len();
        out.push(if len % 2 == 1 { win[len / 2] } else { 0.5 * (win[len / 2 - 1] + win[len / 2]) });
    }
    out
}

/// Runs the clean stage over a whole store.
pub fn run(store: &Store, cfg: &CleanConfig, seg: &SegmentConfig, out_path: &Path, show_progress: bool) -> Result<StageSummary> {
    let t0 = std::time::Instant::now();
    let parts = store.partitions()?;
    let pb = show_progress.then(|| crate::util::progress(parts.len() as u64, "clean"));
    let mut writer = StreamingParquet::create(out_path, points_schema(false))?;
    let mut cleaner = Cleaner::new(cfg, seg);
    for p in &parts {
        for r in store.read_partition(p)? {
            cleaner.push(&r);
        }
        cleaner.close_idle((p.hour + 1) * 3600);
        let pts = cleaner.take_output();
        writer.write(&points_to_batch(&pts, None))?;
        if let Some(pb) = &pb {
            pb.inc(1);
        }
    }
    cleaner.finish_all();
    let pts = cleaner.take_output();
    writer.write(&points_to_batch(&pts, None))?;
    writer.finish()?;
    if let Some(pb) = pb {
        pb.finish_and_clear();
    }
    let mut s = cleaner.summary;
    s.seconds = t0.elapsed().as_secs_f64();
    Ok(s)
}
