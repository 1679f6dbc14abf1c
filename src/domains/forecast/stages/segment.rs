//! Segment: `clean/states.parquet` → `segment/points.parquet`, one `flight_id` per flight.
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

pub fn run(input: &Path, cfg: &SegmentConfig, min_duration_s: i64, out_path: &Path) -> Result<StageSummary> {
    let t0 = std::time::Instant::now();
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
    s.seconds = t0.elapsed().as_secs_f64();
    Ok(s)
}
