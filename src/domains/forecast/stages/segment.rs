//! Segment: `clean/states/` → `segment/points/epoch_hour=H/{part,open}.parquet`, one `flight_id` per flight.
//!
//! Per icao24, a flight ends where the aircraft was silent for longer than `max_gap_s`
//! (traffic's 10 min, measured on every received row, see `contact_gap_s`) or, when
//! `split_on_callsign`, where the callsign changes (a missing callsign continues the current one).
//! Flights too short for one window are dropped and counted.
//! `flight_id` = `<icao24>_<callsign or NOCALL>_<start, UTC, %Y%m%dT%H%M%SZ>`: stable across runs,
//! readable, and unique because one aircraft cannot start two flights in the same second.

use std::path::Path;

use anyhow::Result;

use super::points::{for_each_point, points_schema, points_to_batch, Point};
use crate::domains::forecast::config::SegmentConfig;
use crate::engine::parquet::read_batches;
use crate::engine::parquet::StreamingParquet;
use crate::engine::stage::StageSummary;
use crate::opensky::record::{icao_hex, ShortStr};

pub fn flight_id(p: &Point, callsign: Option<&str>) -> String {
    let start = chrono::DateTime::from_timestamp(p.time, 0).unwrap_or_default();
    format!("{}_{}_{}", icao_hex(p.icao24), callsign.unwrap_or("NOCALL"), start.format("%Y%m%dT%H%M%SZ"))
}

pub struct Segmenter<'a> {
    cfg: &'a SegmentConfig,
    min_duration_s: i64,
    current: Vec<Point>,
    callsign: Option<ShortStr>,
    pub summary: StageSummary,
    pub flights: usize,
}

impl<'a> Segmenter<'a> {
    pub fn new(cfg: &'a SegmentConfig, min_duration_s: i64) -> Self {
        Self { cfg, min_duration_s, current: Vec::new(), callsign: None, summary: StageSummary::new("segment"), flights: 0 }
    }

    /// Feeds one point; calls `emit` with each finished flight.
    pub fn push(&mut self, mut p: Point, emit: &mut dyn FnMut(String, Vec<Point>) -> Result<()>) -> Result<()> {
        self.summary.rows_in += 1;
        if let Some(last) = self.current.last() {
            let callsign_change =
                self.cfg.split_on_callsign && p.callsign.is_some() && self.callsign.is_some() && p.callsign != self.callsign;
            if last.icao24 != p.icao24 || p.contact_gap_s > self.cfg.max_gap_s || p.time <= last.time || callsign_change {
                self.close(emit)?;
            }
        }
        if self.callsign.is_none() {
            self.callsign = p.callsign;
        }
        if p.callsign.is_none() {
            // Forward-fill, as traffic does for string columns.
            p.callsign = self.callsign;
        }
        self.current.push(p);
        Ok(())
    }

    pub fn close(&mut self, emit: &mut dyn FnMut(String, Vec<Point>) -> Result<()>) -> Result<()> {
        let pts = std::mem::take(&mut self.current);
        let cs = self.callsign.take();
        if pts.is_empty() {
            return Ok(());
        }
        let duration = pts[pts.len() - 1].time - pts[0].time;
        if pts.len() < 2 || duration < self.min_duration_s {
            self.summary.add("too_short_flights", 1);
            self.summary.add("too_short_rows", pts.len() as u64);
            return Ok(());
        }
        self.flights += 1;
        self.summary.rows_out += pts.len() as u64;
        let id = flight_id(&pts[0], cs.as_ref().map(|c| c.as_str()));
        emit(id, pts)
    }
}

/// Finished flights waiting to be written, flushed in batches of about 64k points.
struct Pending {
    ids: Vec<String>,
    points: Vec<Point>,
    writer: StreamingParquet,
}

impl Pending {
    fn add(&mut self, id: String, pts: Vec<Point>) -> Result<()> {
        self.ids.extend(std::iter::repeat_n(id, pts.len()));
        self.points.extend(pts);
        if self.points.len() >= 65_536 {
            self.flush()?;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        let refs: Vec<&str> = self.ids.iter().map(String::as_str).collect();
        self.writer.write(&points_to_batch(&self.points, Some(&refs)))?;
        self.ids.clear();
        self.points.clear();
        Ok(())
    }
}

/// Segments one clean part into `out`.
fn segment_file(input: &Path, cfg: &SegmentConfig, min_duration_s: i64, out_path: &Path) -> Result<StageSummary> {
    let mut out = Pending { ids: vec![], points: vec![], writer: StreamingParquet::create(out_path, points_schema(true))? };
    let mut seg = Segmenter::new(cfg, min_duration_s);
    for batch in read_batches(input)? {
        for_each_point(&batch?, &mut |_, p| seg.push(p, &mut |id, pts| out.add(id, pts)))?;
    }
    seg.close(&mut |id, pts| out.add(id, pts))?;
    out.flush()?;
    out.writer.finish()?;
    let mut s = seg.summary;
    s.add("flights", seg.flights as u64);
    Ok(s)
}

/// Segments clean's parts one by one into `<dir>/points/epoch_hour=H/{part,open}.parquet`. A clean
/// part holds whole runs (a run is written in the hour it ended), and a flight never spans two
/// runs, so each part segments alone, in the order one pass over all of them would; a part is
/// reused while clean's part is the one it was computed from. The open part (runs still in
/// progress at the store's end) is segmented on every run; `reuse` false (`--force`) redoes all.
pub fn run(clean_dir: &Path, cfg: &SegmentConfig, min_duration_s: i64, dir: &Path, reuse: bool) -> Result<StageSummary> {
    use crate::engine::parts::{self, Ledger, PartRecord};
    let t0 = std::time::Instant::now();
    let clean = Ledger::read(clean_dir)?;
    let (clean_root, root) = (clean_dir.join("states"), dir.join("points"));
    let setup = crate::engine::util::fingerprint([
        crate::engine::pipeline::code_identity(),
        serde_json::to_string(cfg)?,
        min_duration_s.to_string(),
    ]);
    let ledger = if reuse { Ledger::load(dir, &setup) } else { Ledger::default() };
    let mut records = Vec::with_capacity(clean.parts.len());
    let mut reused = 0;
    for c in &clean.parts {
        let out = parts::part_dir(&root, c.key).join(parts::CLOSED);
        let rec = match ledger.reusable(c.key, &c.input, &out) {
            Some(r) => {
                reused += 1;
                r.clone()
            }
            None => {
                let input = parts::part_dir(&clean_root, c.key).join(parts::CLOSED);
                PartRecord { key: c.key, input: c.input.clone(), summary: segment_file(&input, cfg, min_duration_s, &out)? }
            }
        };
        records.push(rec);
    }
    let keys: Vec<i64> = records.iter().map(|r| r.key).collect();
    let mut summary = StageSummary::new("segment");
    if let Some(last) = keys.last() {
        let open = parts::part_dir(&clean_root, *last).join(parts::OPEN);
        if open.exists() {
            summary.merge(&segment_file(&open, cfg, min_duration_s, &parts::part_dir(&root, *last).join(parts::OPEN))?);
        }
    }
    parts::remove_stale_open(&root, &keys)?;
    parts::remove_other_parts(&root, &keys)?;
    for r in &records {
        summary.merge(&r.summary);
    }
    Ledger { setup, parts: records }.save(dir)?;
    summary.parts = Some((reused, keys.len() as u64));
    summary.seconds = t0.elapsed().as_secs_f64();
    Ok(summary)
}

/// The files a partition-wise stage (clean, segment) left, in the order one pass writes them.
pub fn part_files(stage_dir: &Path, root: &str) -> Result<Vec<std::path::PathBuf>> {
    Ok(crate::engine::parts::Ledger::read(stage_dir)?.files(&stage_dir.join(root)))
}
