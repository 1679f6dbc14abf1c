//! Window: `resample/` → `window/{train,val,test}.parquet` + `window/metadata.json`.
//!
//! Flights (never windows) are split train/val/test by a seeded hash of their id, so no flight
//! leaks across splits and adding flights never moves one. lon/lat/alt are min/max-normalised to [−1, 1] with ranges taken from the
//! train flights only and stored in the metadata. A window is `history` consecutive grid points
//! followed directly by `future` points (future[0] is one step after the last history point).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};
use arrow_array::builder::{Float32Builder, Float64Builder, ListBuilder};
use arrow_array::{ArrayRef, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, SchemaRef};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::resample::{read_flights, FlightSummary};
use crate::domains::forecast::config::{ForecastConfig, WindowConfig};
use crate::domains::forecast::data::{Normalisation, Range, Window};
use crate::engine::parquet::StreamingParquet;
use crate::engine::parquet::{column, read_batches};
use crate::engine::stage::StageSummary;

pub const SPLITS: [&str; 3] = ["train", "val", "test"];
pub const FEATURES: [&str; 3] = ["lon", "lat", "alt_m"];

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct SplitCounts {
    pub flights: usize,
    pub windows: usize,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct WindowMetadata {
    pub schema_version: u32,
    pub step_s: i64,
    pub history: usize,
    pub future: usize,
    pub stride: usize,
    pub seed: u64,
    pub split_fractions: [f64; 3],
    /// `None` when no flight was long enough for a window (all splits are then empty).
    pub normalisation: Option<Normalisation>,
    pub counts: BTreeMap<String, SplitCounts>,
    pub flights: BTreeMap<String, Vec<String>>,
    pub store_fingerprint: String,
    pub config: ForecastConfig,
    pub created_at: String,
}

pub fn windows_schema() -> SchemaRef {
    let list64 = |n: &str| Field::new(n, DataType::List(Arc::new(Field::new("item", DataType::Float64, true))), false);
    let list32 = |n: &str| Field::new(n, DataType::List(Arc::new(Field::new("item", DataType::Float32, true))), false);
    let mut fields = vec![
        Field::new("window_id", DataType::Int64, false),
        Field::new("flight_id", DataType::Utf8, false),
        super::points::time_field("start_time"),
        super::points::time_field("forecast_time"),
    ];
    for part in ["history", "future"] {
        for f in FEATURES {
            fields.push(list64(&format!("{part}_{f}")));
        }
    }
    for part in ["history", "future"] {
        for f in FEATURES {
            fields.push(list32(&format!("{part}_{f}_n")));
        }
    }
    super::points::documented(fields)
}

/// One span of a committed split file (see `WindowConfig::split_file`).
#[derive(Debug, Clone, PartialEq)]
pub struct Span {
    pub id: String,
    pub icao24: u32,
    pub start: i64,
    pub end: i64,
    /// Index into [`SPLITS`].
    pub split: usize,
}

/// Reads a committed split file; an error names the file, line and field.
pub fn read_split_file(path: &Path) -> Result<Vec<Span>> {
    let mut rdr = csv::Reader::from_path(path).with_context(|| format!("reading split file {}", path.display()))?;
    let head = rdr.headers().with_context(|| format!("{}: no header", path.display()))?.clone();
    let col = |name: &str| {
        head.iter()
            .position(|h| h == name)
            .with_context(|| format!("{}: no column {name:?} (need segment, icao24, start_time, end_time, split)", path.display()))
    };
    let (cs, ci, ca, cb, cp) = (col("segment")?, col("icao24")?, col("start_time")?, col("end_time")?, col("split")?);
    let mut out = Vec::new();
    for (i, rec) in rdr.records().enumerate() {
        let line = i + 2;
        let rec = rec.with_context(|| format!("{}:{line}: unreadable row", path.display()))?;
        let field = |c: usize, name: &str| {
            rec.get(c).map(str::trim).filter(|v| !v.is_empty()).with_context(|| format!("{}:{line}: empty {name}", path.display()))
        };
        let int = |c: usize, name: &str| -> Result<i64> {
            let v = field(c, name)?;
            v.parse()
                .with_context(|| format!("{}:{line}: {name} {} is not an integer", path.display(), crate::engine::util::excerpt(v, 40)))
        };
        let icao = field(ci, "icao24")?;
        let icao24 = crate::opensky::record::parse_icao(icao)
            .with_context(|| format!("{}:{line}: icao24 {} is not 6 hex digits", path.display(), crate::engine::util::excerpt(icao, 40)))?;
        let split = field(cp, "split")?;
        let split = SPLITS.iter().position(|s| *s == split).with_context(|| {
            format!("{}:{line}: split {} is not train, val or test", path.display(), crate::engine::util::excerpt(split, 40))
        })?;
        let (start, end) = (int(ca, "start_time")?, int(cb, "end_time")?);
        anyhow::ensure!(start <= end, "{}:{line}: start_time {start} after end_time {end}", path.display());
        out.push(Span { id: format!("segment_{}", field(cs, "segment")?), icao24, start, end, split });
    }
    anyhow::ensure!(!out.is_empty(), "{}: no spans", path.display());
    Ok(out)
}

/// Moves the train spans whose seeded hash falls below `share` to validation
/// (`window.split_file_val`), before the normalisation is fitted on what stays train.
fn hold_out_val(spans: &mut [Span], share: f64, seed: u64) {
    for x in spans.iter_mut().filter(|x| x.split == 0) {
        if split_draw(&x.id, seed) < share {
            x.split = 1;
        }
    }
}

/// Normalisation ranges of the points inside train spans (a pass over the resampled points).
fn span_ranges(resample_dir: &Path, spans: &[Span], icao_of: &HashMap<&str, u32>) -> Result<Option<Normalisation>> {
    let mut r = [(f64::INFINITY, f64::NEG_INFINITY); 3];
    let mut any = false;
    for b in read_batches(&resample_dir.join("points.parquet"))? {
        let b = b?;
        let ids = column::<StringArray>(&b, "flight_id")?;
        let t = column::<super::points::TimeArray>(&b, "time")?;
        let cols = [column::<Float64Array>(&b, "lon")?, column::<Float64Array>(&b, "lat")?, column::<Float64Array>(&b, "alt_m")?];
        for i in 0..b.num_rows() {
            let icao = icao_of.get(ids.value(i)).copied();
            if spans.iter().any(|x| x.split == 0 && Some(x.icao24) == icao && (x.start..=x.end).contains(&super::points::secs(t, i))) {
                any = true;
                for (k, c) in cols.iter().enumerate() {
                    r[k] = (r[k].0.min(c.value(i)), r[k].1.max(c.value(i)));
                }
            }
        }
    }
    let range = |k: usize| Range { min: r[k].0, max: r[k].1 };
    Ok(any.then(|| Normalisation { lon: range(0), lat: range(1), alt_m: range(2) }))
}

/// Assigns flights to splits by a hash of the seed and the flight id: each flight's split is its
/// own, so adding flights (an hour more ingested) never moves a flight already assigned, and a
/// test flight stays a test flight run after run. The fractions hold in expectation, not
/// exactly. With three or more flights, a split with a non-zero fraction that got none takes the
/// flight whose hash lies nearest its interval (only small stores meet this).
pub fn assign_splits(mut ids: Vec<String>, fractions: [f64; 3], seed: u64) -> [Vec<String>; 3] {
    ids.sort();
    ids.dedup();
    let total: f64 = fractions.iter().sum();
    let cut = [fractions[0] / total, (fractions[0] + fractions[1]) / total];
    let bounds = [(0.0, cut[0]), (cut[0], cut[1]), (cut[1], 1.0)];
    let drawn: Vec<(f64, String)> = ids.into_iter().map(|id| (split_draw(&id, seed), id)).collect();
    let mut split: Vec<usize> = drawn.iter().map(|(u, _)| bounds.iter().position(|b| *u < b.1).unwrap_or(2)).collect();
    if drawn.len() >= 3 {
        for k in 0..3 {
            if fractions[k] > 0.0 && !split.contains(&k) {
                let dist = |u: f64| if u < bounds[k].0 { bounds[k].0 - u } else { u - bounds[k].1 };
                // Only from a split that keeps a flight, so no filled split is emptied.
                let count = |s: usize, split: &[usize]| split.iter().filter(|x| **x == s).count();
                let pick = (0..drawn.len())
                    .filter(|i| count(split[*i], &split) > 1)
                    .min_by(|a, b| dist(drawn[*a].0).total_cmp(&dist(drawn[*b].0)));
                if let Some(i) = pick {
                    split[i] = k;
                }
            }
        }
    }
    let mut out: [Vec<String>; 3] = Default::default();
    for ((_, id), k) in drawn.into_iter().zip(split) {
        out[k].push(id);
    }
    out
}

/// A flight's uniform draw in [0, 1): the first 8 bytes of SHA-256(seed, id).
fn split_draw(id: &str, seed: u64) -> f64 {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    h.update(seed.to_le_bytes());
    h.update(id.as_bytes());
    let d = h.finalize();
    u64::from_le_bytes(d[..8].try_into().expect("32-byte digest")) as f64 / 2f64.powi(64)
}

struct Buffers {
    ids: Vec<i64>,
    flight: Vec<String>,
    start: Vec<i64>,
    forecast: Vec<i64>,
    raw: Vec<ListBuilder<Float64Builder>>,
    norm: Vec<ListBuilder<Float32Builder>>,
}

impl Buffers {
    fn new() -> Self {
        Self {
            ids: vec![],
            flight: vec![],
            start: vec![],
            forecast: vec![],
            raw: (0..6).map(|_| ListBuilder::new(Float64Builder::new())).collect(),
            norm: (0..6).map(|_| ListBuilder::new(Float32Builder::new())).collect(),
        }
    }

    fn batch(&mut self) -> RecordBatch {
        let mut cols: Vec<ArrayRef> = vec![
            Arc::new(Int64Array::from(std::mem::take(&mut self.ids))),
            Arc::new(StringArray::from(std::mem::take(&mut self.flight))),
            super::points::time_array(std::mem::take(&mut self.start)),
            super::points::time_array(std::mem::take(&mut self.forecast)),
        ];
        for b in &mut self.raw {
            cols.push(Arc::new(b.finish()));
        }
        for b in &mut self.norm {
            cols.push(Arc::new(b.finish()));
        }
        RecordBatch::try_new(windows_schema(), cols).expect("columns match the windows schema")
    }
}

/// Cuts one resampled flight into windows, appending them to `buf`. Returns the count.
#[allow(clippy::too_many_arguments)]
fn cut_windows(
    flight_id: &str,
    time: &[i64],
    gaps: &[i64],
    feats: [&[f64]; 3],
    cfg: &WindowConfig,
    norm: &Normalisation,
    next_id: &mut i64,
    buf: &mut Buffers,
    summary: &mut StageSummary,
) -> usize {
    let len = cfg.history + cfg.future;
    let n = time.len();
    let mut count = 0;
    let ranges = norm.ranges();
    let mut s = 0;
    while s + len <= n {
        if gaps[s..s + len].iter().any(|g| *g > cfg.max_position_gap_s) {
            summary.add("windows_over_position_gap", 1);
            s += cfg.stride;
            continue;
        }
        buf.ids.push(*next_id);
        *next_id += 1;
        buf.flight.push(flight_id.to_string());
        buf.start.push(time[s]);
        buf.forecast.push(time[s + cfg.history - 1]);
        for (part, (lo, hi)) in [(s, s + cfg.history), (s + cfg.history, s + len)].into_iter().enumerate() {
            for f in 0..3 {
                let col = part * 3 + f;
                let vals = &feats[f][lo..hi];
                buf.raw[col].values().append_slice(vals);
                buf.raw[col].append(true);
                for v in vals {
                    buf.norm[col].values().append_value(ranges[f].normalise(*v) as f32);
                }
                buf.norm[col].append(true);
            }
        }
        count += 1;
        s += cfg.stride;
    }
    count
}

/// The grid points of the flight being read.
#[derive(Default)]
struct FlightBuf {
    id: String,
    time: Vec<i64>,
    gap: Vec<i64>,
    lon: Vec<f64>,
    lat: Vec<f64>,
    alt: Vec<f64>,
}

impl FlightBuf {
    fn clear(&mut self) {
        self.time.clear();
        self.gap.clear();
        self.lon.clear();
        self.lat.clear();
        self.alt.clear();
    }
}

/// The train flights' min/max per feature (none without a train flight).
fn train_ranges(flights: &[FlightSummary], split_of: &HashMap<&str, usize>) -> Option<Normalisation> {
    let train: Vec<&FlightSummary> = flights.iter().filter(|f| split_of.get(f.flight_id.as_str()) == Some(&0)).collect();
    let range = |get: fn(&FlightSummary) -> (f64, f64)| {
        let (lo, hi) = train.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), f| (lo.min(get(f).0), hi.max(get(f).1)));
        Range { min: lo, max: hi }
    };
    (!train.is_empty()).then(|| Normalisation { lon: range(|f| f.lon), lat: range(|f| f.lat), alt_m: range(|f| f.alt_m) })
}

/// The pieces of a flight to cut windows from: the whole flight, or its parts inside the
/// split file's spans (points outside every span are counted).
fn pieces_of<'a>(
    f: &'a FlightBuf,
    spans: Option<&'a [Span]>,
    icao_of: &HashMap<&str, u32>,
    s: &mut StageSummary,
) -> Vec<(&'a str, std::ops::Range<usize>)> {
    let Some(sp) = spans else { return vec![(f.id.as_str(), 0..f.time.len())] };
    let icao = icao_of.get(f.id.as_str()).copied();
    let p: Vec<_> = sp
        .iter()
        .filter(|x| Some(x.icao24) == icao)
        .map(|x| (x.id.as_str(), f.time.partition_point(|t| *t < x.start)..f.time.partition_point(|t| *t <= x.end)))
        .filter(|(_, r)| !r.is_empty())
        .collect();
    let inside: usize = p.iter().map(|(_, r)| r.len()).sum();
    s.add("points_outside_split_file", f.time.len().saturating_sub(inside) as u64);
    p
}

impl WindowMetadata {
    fn new(
        cfg: &ForecastConfig,
        normalisation: Option<Normalisation>,
        counts: &[SplitCounts],
        splits: &[Vec<String>; 3],
        store_fingerprint: &str,
    ) -> Self {
        let w = &cfg.window;
        Self {
            schema_version: 1,
            step_s: cfg.resample.step_s,
            history: w.history,
            future: w.future,
            stride: w.stride,
            seed: w.seed,
            split_fractions: w.split,
            normalisation,
            counts: SPLITS.iter().zip(counts.iter()).map(|(n, c)| (n.to_string(), c.clone())).collect(),
            flights: SPLITS.iter().zip(splits.iter()).map(|(n, ids)| (n.to_string(), ids.clone())).collect(),
            store_fingerprint: store_fingerprint.to_string(),
            config: cfg.clone(),
            created_at: crate::engine::util::now_iso(),
        }
    }
}

/// Hands each flight of a resampled points file to `f`, one at a time (the file is sorted by flight).
fn for_each_flight(path: &Path, s: &mut StageSummary, f: &mut dyn FnMut(&mut FlightBuf, &mut StageSummary) -> Result<()>) -> Result<()> {
    let mut cur = FlightBuf::default();
    for b in read_batches(path)? {
        let b = b?;
        let ids = column::<StringArray>(&b, "flight_id")?;
        let t = column::<super::points::TimeArray>(&b, "time")?;
        let (lo, la, al) = (column::<Float64Array>(&b, "lon")?, column::<Float64Array>(&b, "lat")?, column::<Float64Array>(&b, "alt_m")?);
        let gap = column::<Int64Array>(&b, "source_gap_s")?;
        for i in 0..b.num_rows() {
            s.rows_in += 1;
            if ids.value(i) != cur.id {
                if !cur.id.is_empty() {
                    f(&mut cur, s)?;
                }
                cur.id = ids.value(i).to_string();
            }
            cur.time.push(super::points::secs(t, i));
            cur.gap.push(gap.value(i));
            cur.lon.push(lo.value(i));
            cur.lat.push(la.value(i));
            cur.alt.push(al.value(i));
        }
    }
    if !cur.id.is_empty() {
        f(&mut cur, s)?;
    }
    Ok(())
}

pub fn run(resample_dir: &Path, cfg: &ForecastConfig, store_fingerprint: &str, out_dir: &Path) -> Result<StageSummary> {
    let t0 = std::time::Instant::now();
    let wcfg = &cfg.window;
    let mut s = StageSummary::new("window");
    let flights: Vec<FlightSummary> = read_flights(&resample_dir.join("flights.parquet"))?;
    let mut spans = wcfg.split_file.as_deref().map(read_split_file).transpose()?;
    if let Some(sp) = spans.as_mut() {
        hold_out_val(sp, wcfg.split_file_val, wcfg.seed);
    }
    let icao_of: HashMap<&str, u32> = flights.iter().map(|f| (f.flight_id.as_str(), f.icao24)).collect();
    let splits: [Vec<String>; 3] = match &spans {
        Some(sp) => std::array::from_fn(|k| sp.iter().filter(|x| x.split == k).map(|x| x.id.clone()).collect()),
        None => assign_splits(flights.iter().map(|f| f.flight_id.clone()).collect(), wcfg.split, wcfg.seed),
    };
    let split_of: HashMap<&str, usize> =
        splits.iter().enumerate().flat_map(|(i, ids)| ids.iter().map(move |id| (id.as_str(), i))).collect();
    let normalisation = match &spans {
        Some(sp) => span_ranges(resample_dir, sp, &icao_of)?,
        None => train_ranges(&flights, &split_of),
    };
    if normalisation.is_none() {
        tracing::warn!("no train flight ({} flights in all): the splits are empty", flights.len());
    }
    // Only train flights exist when normalisation is None, and there are none; any value works.
    let norm = normalisation.clone().unwrap_or(Normalisation {
        lon: Range { min: -180.0, max: 180.0 },
        lat: Range { min: -90.0, max: 90.0 },
        alt_m: Range { min: 0.0, max: 20_000.0 },
    });

    let mut writers: Vec<StreamingParquet> = SPLITS
        .iter()
        .map(|name| StreamingParquet::create(&out_dir.join(format!("{name}.parquet")), windows_schema()))
        .collect::<Result<_>>()?;
    let mut bufs: Vec<Buffers> = (0..3).map(|_| Buffers::new()).collect();
    // One counter over the three splits: a window_id names one window of the run (a global key).
    let mut next_id = 0i64;
    let mut counts: Vec<SplitCounts> = (0..3).map(|_| SplitCounts::default()).collect();
    for (i, ids) in splits.iter().enumerate() {
        counts[i].flights = ids.len();
    }

    let mut flush_flight = |f: &mut FlightBuf, s: &mut StageSummary| -> Result<()> {
        // The pieces of this flight to cut windows from: the whole flight, or its parts inside spans.
        let pieces = pieces_of(f, spans.as_deref(), &icao_of, s);
        for (id, r) in pieces {
            if let Some(&k) = split_of.get(id) {
                let cols = [&f.lon[r.clone()], &f.lat[r.clone()], &f.alt[r.clone()]];
                let n = cut_windows(id, &f.time[r.clone()], &f.gap[r.clone()], cols, wcfg, &norm, &mut next_id, &mut bufs[k], s);
                counts[k].windows += n;
                s.rows_out += n as u64;
                if bufs[k].ids.len() >= 4096 {
                    writers[k].write(&bufs[k].batch())?;
                }
            }
        }
        f.clear();
        Ok(())
    };
    for_each_flight(&resample_dir.join("points.parquet"), &mut s, &mut flush_flight)?;
    for (k, mut w) in writers.into_iter().enumerate() {
        w.write(&bufs[k].batch())?;
        w.finish()?;
    }
    let meta = WindowMetadata::new(cfg, normalisation, &counts, &splits, store_fingerprint);
    crate::engine::util::write_json_atomic(&out_dir.join("metadata.json"), &meta)?;
    for (n, c) in SPLITS.iter().zip(counts.iter()) {
        s.add(&format!("{n}_windows"), c.windows as u64);
        s.add(&format!("{n}_flights"), c.flights as u64);
    }
    s.seconds = t0.elapsed().as_secs_f64();
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn turned_copies_keep_every_step_and_turn_the_heading() {
        use geo::{Bearing, Distance, Haversine, Point};
        // A climbing left turn at ~130 m/s, 30-s steps (history 10, future 60) near Toulon.
        let track: Vec<[f64; 3]> = (0..70)
            .map(|i| {
                let a = i as f64 * 0.02;
                [6.0 + 0.25 * a.sin(), 43.0 + 0.18 * (1.0 - a.cos()), 3000.0 + 10.0 * i as f64]
            })
            .collect();
        let w = Window { window_id: 7, flight_id: "f".into(), start_time: 0, history: track[..10].to_vec(), future: track[10..].to_vec() };
        let copies = turned_copies(std::slice::from_ref(&w), 8, 0, 1.0);
        assert_eq!(copies.len(), 8);
        let steps = |w: &Window| -> Vec<f64> {
            let all: Vec<Point> = w.history.iter().chain(&w.future).map(|p| Point::new(p[0], p[1])).collect();
            all.windows(2).map(|p| Haversine.distance(p[0], p[1])).collect()
        };
        let (orig, heading) = (steps(&w), |w: &Window| {
            Haversine.bearing(Point::new(w.history[9][0], w.history[9][1]), Point::new(w.future[59][0], w.future[59][1]))
        });
        let mut headings = Vec::new();
        for c in &copies {
            assert_eq!(c.history[9], w.history[9], "the pivot stays");
            for (a, b) in steps(c).iter().zip(&orig) {
                assert!((a - b).abs() < 1e-6 * b, "a step changed length: {a} m against {b} m");
            }
            for (p, q) in c.history.iter().chain(&c.future).zip(w.history.iter().chain(&w.future)) {
                assert_eq!(p[2], q[2], "altitude kept");
            }
            headings.push(heading(c));
        }
        // Mirrored copies turn the other way.
        let turn = |w: &Window| {
            let b = |p: &[f64; 3], q: &[f64; 3]| Haversine.bearing(Point::new(p[0], p[1]), Point::new(q[0], q[1]));
            let d = b(&w.future[58], &w.future[59]) - b(&w.history[0], &w.history[1]);
            (d + 540.0).rem_euclid(360.0) - 180.0
        };
        let signs: Vec<bool> = copies.iter().map(|c| turn(c) * turn(&w) > 0.0).collect();
        assert!(signs.contains(&true) && signs.contains(&false), "{signs:?}");
        headings.sort_by(f64::total_cmp);
        assert!(headings[7] - headings[0] > 90.0, "the copies face other ways: {headings:?}");
        assert_eq!(turned_copies(std::slice::from_ref(&w), 8, 0, 1.0)[3].future, copies[3].future, "seeded");
        assert_ne!(turned_copies(std::slice::from_ref(&w), 8, 1, 1.0)[3].future, copies[3].future);
    }

    #[test]
    fn a_split_files_train_spans_lend_a_seeded_share_to_validation() {
        let spans: Vec<Span> = (0..1000)
            .map(|i| Span { id: format!("segment_{i}"), icao24: 1, start: i, end: i, split: if i % 5 == 0 { 2 } else { 0 } })
            .collect();
        let held = |share: f64, seed: u64| {
            let mut sp = spans.clone();
            hold_out_val(&mut sp, share, seed);
            sp
        };
        assert_eq!(held(0.0, 42), spans, "share 0: the file's split as it is");
        let a = held(0.15, 42);
        let val: Vec<&str> = a.iter().filter(|x| x.split == 1).map(|x| x.id.as_str()).collect();
        assert!((90..=150).contains(&val.len()), "about 15 % of 800 train spans (±3 sd): {}", val.len());
        assert!(a.iter().zip(&spans).all(|(x, y)| y.split != 2 || x.split == 2), "test spans never move");
        assert_eq!(held(0.15, 42), a, "seeded");
        assert_ne!(held(0.15, 7), a);
        // A larger share holds out a superset: raising it never moves a val span back to train.
        let more = held(0.3, 42);
        assert!(val.iter().all(|id| more.iter().any(|x| x.id == *id && x.split == 1)));
    }

    #[test]
    fn speed_scaled_copies_fly_the_same_turn_faster_or_slower() {
        use geo::{Bearing, Distance, Haversine, Point};
        // A level right turn at ~90 m/s (a GA aircraft), 30-s steps.
        let track: Vec<[f64; 3]> = (0..70)
            .map(|i| {
                let a = i as f64 * 0.015;
                [-81.0 + 0.2 * a.sin(), 32.0 - 0.15 * (1.0 - a.cos()), 1500.0]
            })
            .collect();
        let w = Window { window_id: 1, flight_id: "g".into(), start_time: 0, history: track[..10].to_vec(), future: track[10..].to_vec() };
        let pts = |w: &Window| -> Vec<Point> { w.history.iter().chain(&w.future).map(|p| Point::new(p[0], p[1])).collect() };
        let steps = |w: &Window| -> Vec<f64> { pts(w).windows(2).map(|p| Haversine.distance(p[0], p[1])).collect() };
        // Heading change between consecutive steps: what a turn rate is on a fixed time grid.
        let turns = |w: &Window| -> Vec<f64> {
            let b: Vec<f64> = pts(w).windows(2).map(|p| Haversine.bearing(p[0], p[1])).collect();
            b.windows(2).map(|x| ((x[1] - x[0]) + 540.0).rem_euclid(360.0) - 180.0).collect()
        };
        let (orig_steps, orig_turns) = (steps(&w), turns(&w));
        let copies = turned_copies(std::slice::from_ref(&w), 40, 3, 2.0);
        let mut factors = Vec::new();
        for c in &copies {
            assert_eq!(c.history[9], w.history[9], "the pivot stays");
            let s = steps(c);
            let k = s[0] / orig_steps[0];
            assert!((0.5 - 1e-9..=2.0 + 1e-9).contains(&k), "speed factor {k} outside [1/2, 2]");
            for (a, b) in s.iter().zip(&orig_steps) {
                assert!((a / b - k).abs() < 2e-3 * k, "one factor for the whole window: {} against {k}", a / b);
            }
            // The same turn rate (mirrored copies turn the other way).
            let sign = if turns(c)[30] * orig_turns[30] > 0.0 { 1.0 } else { -1.0 };
            for (a, b) in turns(c).iter().zip(&orig_turns) {
                assert!((a - sign * b).abs() < 0.02, "turn rate changed: {a} against {b} deg per step");
            }
            assert!(c.future.iter().all(|p| p[2] == 1500.0), "altitude kept");
            factors.push(k);
        }
        assert!(factors.iter().any(|&k| k < 0.8) && factors.iter().any(|&k| k > 1.25), "both slower and faster copies: {factors:?}");
        // Without speeds the copies are the turned copies, draw for draw.
        let plain = turned_copies(std::slice::from_ref(&w), 4, 3, 1.0);
        assert!(plain.iter().all(|c| steps(c).iter().zip(&orig_steps).all(|(a, b)| (a - b).abs() < 1e-6 * b)));
    }

    #[test]
    fn splits_are_disjoint_complete_seeded_and_stable() {
        let ids: Vec<String> = (0..400).map(|i| format!("f{i:03}")).collect();
        let a = assign_splits(ids.clone(), [0.8, 0.1, 0.1], 42);
        let n: Vec<usize> = a.iter().map(Vec::len).collect();
        // Binomial(400, 0.1) has a standard deviation of 6.
        assert!(n[1].abs_diff(40) <= 20 && n[2].abs_diff(40) <= 20, "{n:?}");
        let mut all: Vec<String> = a.iter().flatten().cloned().collect();
        all.sort();
        assert_eq!(all, ids);
        let mut shuffled = ids.clone();
        shuffled.reverse();
        assert_eq!(assign_splits(shuffled, [0.8, 0.1, 0.1], 42), a, "input order must not matter");
        assert_ne!(assign_splits(ids.clone(), [0.8, 0.1, 0.1], 7), a, "seed changes the split");
        // More flights (another hour ingested) leave every earlier flight where it was.
        let more: Vec<String> = (0..600).map(|i| format!("f{i:03}")).collect();
        let b = assign_splits(more, [0.8, 0.1, 0.1], 42);
        for k in 0..3 {
            assert!(a[k].iter().all(|id| b[k].contains(id)), "split {k} lost a flight");
        }
        let small = assign_splits(ids[..3].to_vec(), [0.8, 0.1, 0.1], 1);
        assert_eq!(small.iter().map(Vec::len).collect::<Vec<_>>(), vec![1, 1, 1]);
        let none_val = assign_splits(ids[..5].to_vec(), [0.9, 0.0, 0.1], 3);
        assert!(none_val[1].is_empty() && none_val[2].len() >= 1 && none_val[0].len() >= 1, "{none_val:?}");
    }

    #[test]
    fn normalisation_round_trips_and_maps_range_to_unit_interval() {
        let r = Range { min: -88.0, max: -69.97 };
        assert!((r.normalise(-88.0) + 1.0).abs() < 1e-12);
        assert!((r.normalise(-69.97) - 1.0).abs() < 1e-12);
        assert!((r.denormalise(r.normalise(-75.5)) + 75.5).abs() < 1e-12);
    }
}

/// `copies` more of each window, copy by copy: each turned about its last history point by its
/// own uniform angle and mirrored east–west with probability ½, on the sphere (every point
/// keeps its distance from the pivot, and the bearing turns), the altitude kept. A flight's
/// physics is the same in every heading and in its mirror image, and the training flights
/// (a few dozen) cover few headings. With `speed_max` > 1 each copy's distances from the pivot
/// are also scaled by a factor log-uniform in [1/speed_max, speed_max] (see
/// [`Augment::RotationsAndSpeeds`]); at 1 the draws are the turned copies' alone.
pub fn turned_copies(windows: &[Window], copies: usize, seed: u64, speed_max: f64) -> Vec<Window> {
    use geo::{Bearing, Destination, Distance, Haversine, Point};
    use rand::Rng;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(windows.len() * copies);
    for _ in 0..copies {
        for w in windows {
            let turn_deg = rng.random::<f64>() * 360.0;
            let mirror = rng.random::<bool>();
            // Drawn only when asked for, so the turned copies stay what they were.
            let speed = if speed_max > 1.0 { speed_max.powf(2.0 * rng.random::<f64>() - 1.0) } else { 1.0 };
            let Some(&[lon0, lat0, _]) = w.history.last() else { continue };
            let pivot = Point::new(lon0, lat0);
            let turn = |p: &[f64; 3]| -> [f64; 3] {
                let q = Point::new(p[0], p[1]);
                let d = Haversine.distance(pivot, q);
                if d == 0.0 {
                    return *p;
                }
                let b = Haversine.bearing(pivot, q);
                let moved = Haversine.destination(pivot, if mirror { -b } else { b } + turn_deg, d * speed);
                [moved.x(), moved.y(), p[2]]
            };
            out.push(Window {
                window_id: w.window_id,
                flight_id: w.flight_id.clone(),
                start_time: w.start_time,
                history: w.history.iter().map(turn).collect(),
                future: w.future.iter().map(turn).collect(),
            });
        }
    }
    out
}

/// Reads a split's windows (raw values) from its parquet file.
pub fn read_windows(path: &Path) -> Result<Vec<Window>> {
    use arrow_array::{Array, ListArray};
    let mut out = Vec::new();
    for b in read_batches(path)? {
        let b = b?;
        let ids = column::<StringArray>(&b, "flight_id")?;
        let wids = column::<Int64Array>(&b, "window_id")?;
        let start = column::<super::points::TimeArray>(&b, "start_time")?;
        let lists: Vec<&ListArray> = ["history_lon", "history_lat", "history_alt_m", "future_lon", "future_lat", "future_alt_m"]
            .iter()
            .map(|n| column::<ListArray>(&b, n))
            .collect::<Result<_>>()?;
        for i in 0..b.num_rows() {
            let get = |k: usize| -> Vec<f64> {
                let v = lists[k].value(i);
                v.as_any().downcast_ref::<Float64Array>().map(|a| a.values().to_vec()).unwrap_or_default()
            };
            let zip3 = |a: Vec<f64>, b: Vec<f64>, c: Vec<f64>| a.into_iter().zip(b).zip(c).map(|((x, y), z)| [x, y, z]).collect::<Vec<_>>();
            out.push(Window {
                window_id: wids.value(i),
                flight_id: ids.value(i).to_string(),
                start_time: super::points::secs(start, i),
                history: zip3(get(0), get(1), get(2)),
                future: zip3(get(3), get(4), get(5)),
            });
        }
    }
    Ok(out)
}
