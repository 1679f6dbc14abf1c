//! The forecast store `pipeline serve --out` appends to, and `pipeline verify`, which scores it
//! against the positions the aircraft were later observed at.
//!
//! Layout (Hive-partitioned by the cycle's UTC hour, like the raw store):
//! ```text
//! <store>/serve.json                                   the server's settings and its run's config
//! <store>/latest.geojson, latest-light.geojson         the last cycle published (a restart shows it)
//! <store>/year=Y/month=M/day=D/hour=H/cycle_<t>.parquet one file per cycle, one row per sample step
//! ```

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result};
use arrow_array::{ArrayRef, Float64Array, Int32Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, SchemaRef};

use super::live::Cycle;
use crate::domains::forecast::config::ForecastConfig;
use crate::domains::forecast::models::Pos;
use crate::domains::forecast::stages::points::{secs, time_array, time_field, TimeArray};
use crate::engine::metrics::MetricRow;
use crate::engine::parquet::column;
use crate::opensky::record::{icao_hex, parse_icao, StateRow};

const DICTIONARY: &[(&str, &str, &str)] = &[
    (
        "cycle_time",
        "UTC",
        "data time of the forecast cycle that drew it (its last snapshot); later cycles keep it until the history gains a grid point",
    ),
    ("icao24", "", "24-bit ICAO transponder address, 6 lowercase hex digits"),
    ("callsign", "", "callsign of the aircraft's last history point"),
    ("issue_time", "UTC", "grid time of the history's last point: the forecast's time zero"),
    ("sample", "", "index of the sampled future, 0..K"),
    ("offset_s", "s", "seconds after issue_time"),
    ("time", "UTC", "issue_time + offset_s"),
    ("lon", "deg", "sampled WGS84 longitude"),
    ("lat", "deg", "sampled WGS84 latitude"),
    ("alt_m", "m", "sampled altitude (the trained run's altitude source)"),
    ("last_lon", "deg", "longitude of the history's last point"),
    ("last_lat", "deg", "latitude of the history's last point"),
    ("last_alt_m", "m", "altitude of the history's last point"),
    ("implausible_share", "share", "share of this aircraft's sampled steps outside the training flights' envelope"),
];

pub fn schema() -> SchemaRef {
    let f = |n: &str, t: DataType| Field::new(n, t, false);
    crate::engine::parquet::documented(
        vec![
            time_field("cycle_time"),
            f("icao24", DataType::Utf8),
            Field::new("callsign", DataType::Utf8, true),
            time_field("issue_time"),
            f("sample", DataType::Int32),
            f("offset_s", DataType::Int64),
            time_field("time"),
            f("lon", DataType::Float64),
            f("lat", DataType::Float64),
            f("alt_m", DataType::Float64),
            f("last_lon", DataType::Float64),
            f("last_lat", DataType::Float64),
            f("last_alt_m", DataType::Float64),
            f("implausible_share", DataType::Float64),
        ],
        DICTIONARY,
    )
}

/// The settings `serve` writes beside its forecasts (what verify needs to read them).
#[derive(serde::Serialize, serde::Deserialize)]
pub struct ServeMeta {
    pub serve: serde_json::Value,
    pub config: ForecastConfig,
}

pub struct ForecastStore {
    root: PathBuf,
}

fn hour_dir(root: &Path, t: i64) -> PathBuf {
    use chrono::{Datelike, Timelike};
    let dt = chrono::DateTime::from_timestamp(t, 0).unwrap_or_default();
    root.join(format!("year={}/month={}/day={}/hour={}", dt.year(), dt.month(), dt.day(), dt.hour()))
}

impl ForecastStore {
    pub fn open(root: &Path, meta: &serde_json::Value, cfg: &ForecastConfig) -> Result<Self> {
        std::fs::create_dir_all(root).with_context(|| format!("creating forecast store {}", root.display()))?;
        crate::engine::util::write_json_atomic(&root.join("serve.json"), &ServeMeta { serve: meta.clone(), config: cfg.clone() })?;
        Ok(Self { root: root.to_path_buf() })
    }

    /// The last published cycle's GeoJSON (full, light), when a server wrote one here.
    pub fn latest(&self) -> Result<Option<(Vec<u8>, Vec<u8>)>> {
        let (f, l) = (self.root.join("latest.geojson"), self.root.join("latest-light.geojson"));
        if !(f.is_file() && l.is_file()) {
            return Ok(None);
        }
        let read = |p: &Path| std::fs::read(p).with_context(|| format!("reading {}", p.display()));
        let (full, light) = (read(&f)?, read(&l)?);
        // A torn or foreign file is not shown (and is replaced by the next cycle).
        let ok = |b: &[u8]| serde_json::from_slice::<serde_json::Value>(b).is_ok_and(|v| v.get("type").is_some());
        Ok((ok(&full) && ok(&light)).then_some((full, light)))
    }

    /// Appends a cycle (atomic per file: a killed server leaves whole cycles only).
    pub fn append(&mut self, cy: &Cycle, step_s: i64, full: &[u8], light: &[u8]) -> Result<()> {
        if cy.forecasts.iter().any(|f| f.fresh) {
            let b = cycle_batch(cy, step_s)?;
            let dest = hour_dir(&self.root, cy.time).join(format!("cycle_{}.parquet", cy.time));
            crate::engine::parquet::write_parquet_batches_atomic(&dest, b.schema(), &[b], crate::engine::parquet::Codec::Fast)?;
        }
        crate::engine::util::write_bytes_atomic(&self.root.join("latest.geojson"), full)?;
        crate::engine::util::write_bytes_atomic(&self.root.join("latest-light.geojson"), light)
    }
}

fn cycle_batch(cy: &Cycle, step_s: i64) -> Result<RecordBatch> {
    let (mut icao, mut call, mut issue, mut sample, mut off) = (vec![], vec![], vec![], vec![], vec![]);
    let (mut lon, mut lat, mut alt, mut last, mut imp) = (vec![], vec![], vec![], vec![], vec![]);
    // Each forecast once: in the cycle that drew it.
    for f in cy.forecasts.iter().filter(|f| f.fresh) {
        let id = icao_hex(f.ready.icao24);
        let l = *f.ready.history.last().expect("a full history");
        for (s, traj) in f.samples.iter().enumerate() {
            for (j, p) in traj.iter().enumerate() {
                icao.push(id.clone());
                call.push(f.ready.callsign.clone());
                issue.push(f.ready.issue_time);
                sample.push(s as i32);
                off.push((j as i64 + 1) * step_s);
                lon.push(p[0]);
                lat.push(p[1]);
                alt.push(p[2]);
                last.push(l);
                imp.push(f.implausible_share);
            }
        }
    }
    let n = icao.len();
    let times: Vec<i64> = issue.iter().zip(&off).map(|(a, b)| a + b).collect();
    let cols: Vec<ArrayRef> = vec![
        time_array(std::iter::repeat_n(cy.time, n)),
        Arc::new(StringArray::from(icao)),
        Arc::new(StringArray::from(call)),
        time_array(issue),
        Arc::new(Int32Array::from(sample)),
        Arc::new(Int64Array::from(off)),
        time_array(times),
        Arc::new(Float64Array::from(lon)),
        Arc::new(Float64Array::from(lat)),
        Arc::new(Float64Array::from(alt)),
        Arc::new(Float64Array::from_iter_values(last.iter().map(|p| p[0]))),
        Arc::new(Float64Array::from_iter_values(last.iter().map(|p| p[1]))),
        Arc::new(Float64Array::from_iter_values(last.iter().map(|p| p[2]))),
        Arc::new(Float64Array::from(imp)),
    ];
    Ok(RecordBatch::try_new(schema(), cols)?)
}

/// One stored forecast: K samples of `future` steps from one history.
struct Stored {
    icao24: u32,
    issue_time: i64,
    last: Pos,
    /// samples[s][j]
    samples: Vec<Vec<Pos>>,
}

/// Every forecast of a store's cycle files (offsets on a grid of `step_s`), in (cycle, icao24) order.
fn read_forecasts(root: &Path, step_s: i64) -> Result<Vec<Stored>> {
    let pattern = format!("{}/**/cycle_*.parquet", glob::Pattern::escape(&root.to_string_lossy()));
    let mut files: Vec<PathBuf> = glob::glob(&pattern)?.collect::<Result<_, _>>()?;
    files.sort();
    let mut out: Vec<Stored> = Vec::new();
    let mut index: HashMap<(i64, i64, u32), usize> = HashMap::new();
    for f in &files {
        for b in crate::engine::parquet::read_batches(f)? {
            let b = b?;
            let cyc = column::<TimeArray>(&b, "cycle_time")?;
            let ids = column::<StringArray>(&b, "icao24")?;
            let iss = column::<TimeArray>(&b, "issue_time")?;
            let smp = column::<Int32Array>(&b, "sample")?;
            let off = column::<Int64Array>(&b, "offset_s")?;
            let [lo, la, al, llo, lla, lal] =
                ["lon", "lat", "alt_m", "last_lon", "last_lat", "last_alt_m"].map(|c| column::<Float64Array>(&b, c));
            let (lo, la, al, llo, lla, lal) = (lo?, la?, al?, llo?, lla?, lal?);
            for i in 0..b.num_rows() {
                let icao =
                    parse_icao(ids.value(i)).with_context(|| format!("{}: row {}: icao24 {:?}", f.display(), i + 1, ids.value(i)))?;
                let key = (secs(cyc, i), secs(iss, i), icao);
                let at = *index.entry(key).or_insert_with(|| {
                    out.push(Stored { icao24: icao, issue_time: key.1, last: [llo.value(i), lla.value(i), lal.value(i)], samples: vec![] });
                    out.len() - 1
                });
                let (s, o) = (smp.value(i) as usize, off.value(i));
                anyhow::ensure!(
                    o >= step_s && o % step_s == 0,
                    "{}: row {}: offset_s {o} is not on the {step_s}-s grid of serve.json",
                    f.display(),
                    i + 1
                );
                let j = (o / step_s) as usize - 1;
                let st = &mut out[at];
                if st.samples.len() <= s {
                    st.samples.resize(s + 1, vec![]);
                }
                let traj = &mut st.samples[s];
                if traj.len() <= j {
                    traj.resize(j + 1, [f64::NAN; 3]);
                }
                traj[j] = [lo.value(i), la.value(i), al.value(i)];
            }
        }
    }
    Ok(out)
}

/// The observed positions on the model's grid: (icao24, grid time) → position, from the batch
/// stages' own code (clean over the whole record, segment's flights, resample per flight),
/// keeping the points the window stage would (none interpolated across more than
/// `window.max_position_gap_s`). Flights shorter than `min_duration_s` are left out, as segment
/// leaves out those too short for a window (0 keeps them all).
pub fn observed_grid(rows: &mut [StateRow], cfg: &ForecastConfig, min_duration_s: i64) -> Result<HashMap<(u32, i64), Pos>> {
    rows.sort_by_key(|r| (r.time, r.icao24));
    let mut cleaner = crate::domains::forecast::stages::clean::Cleaner::new(&cfg.clean, &cfg.segment);
    for r in rows.iter() {
        cleaner.push(r);
    }
    cleaner.finish_all();
    let mut grid = HashMap::new();
    let mut seg = crate::domains::forecast::stages::segment::Segmenter::new(&cfg.segment, min_duration_s);
    let mut emit = |_: String, pts: Vec<crate::domains::forecast::stages::points::Point>| -> Result<()> {
        let r = crate::domains::forecast::stages::resample::resample_flight("", &pts, cfg.resample.step_s);
        for k in 0..r.time.len() {
            if r.source_gap_s[k] <= cfg.window.max_position_gap_s {
                grid.insert((pts[0].icao24, r.time[k]), [r.lon[k], r.lat[k], r.alt_m[k]]);
            }
        }
        Ok(())
    };
    for p in cleaner.take_output() {
        seg.push(p, &mut emit)?;
    }
    seg.close(&mut emit)?;
    Ok(grid)
}

/// What verify found: the batch evaluation's metric rows, each horizon's over the forecasts
/// observed at every step up to it (so that an aircraft that landed or left the box still counts
/// at the horizons it was seen), ADE/FDE over those observed to the end.
pub struct Verified {
    pub rows: Vec<MetricRow>,
    pub forecasts: usize,
    /// (horizon in minutes, forecasts scored there); the last entry is the whole future.
    pub scored: Vec<(f64, usize)>,
    pub model: String,
}

/// `whole_future`: score only the forecasts observed at every future step, at every horizon, on
/// flights long enough for a window: the windows the batch evaluation would cut from the same
/// record. Otherwise a flight seen for ten minutes still verifies the forecasts' first minutes.
pub fn verify(forecasts: &Path, rows: &mut [StateRow], whole_future: bool) -> Result<Verified> {
    use crate::domains::forecast::metrics::{distribution_rows, evaluate, horizons};
    let meta: ServeMeta = crate::engine::util::read_json(&forecasts.join("serve.json"))
        .with_context(|| format!("{}: not a forecast store of `pipeline serve --out`", forecasts.display()))?;
    let step_s = meta.config.resample.step_s;
    let stored = read_forecasts(forecasts, step_s)?;
    let grid = observed_grid(rows, &meta.config, if whole_future { meta.config.min_flight_duration_s() } else { 0 })?;
    // Each forecast's truth for as many leading steps as were observed.
    let observed: Vec<(Stored, Vec<Pos>)> = stored
        .into_iter()
        .map(|f| {
            let future = f.samples.first().map_or(0, |s| s.len()) as i64;
            let t: Vec<Pos> = (1..=future).map_while(|j| grid.get(&(f.icao24, f.issue_time + j * step_s)).copied()).collect();
            (f, t)
        })
        .collect();
    let model = meta.serve.get("model").and_then(|m| m.as_str()).unwrap_or("tcfm").to_string();
    let steps = meta.serve.get("sampling_steps").and_then(|s| s.as_i64()).unwrap_or(0);
    let seed = meta.serve.get("seed").and_then(|s| s.as_u64()).unwrap_or(0);
    let future = observed.iter().map(|(f, _)| f.samples.first().map_or(0, |s| s.len())).max().unwrap_or(0);
    let (mut out, mut scored) = (Vec::new(), Vec::new());
    // The reported horizons, then the whole future (for ADE and FDE).
    let mut cuts: Vec<(usize, Option<f64>)> = horizons(step_s, future).into_iter().map(|(i, m)| (i + 1, Some(m))).collect();
    cuts.push((future, None));
    for (len, minutes) in cuts {
        let (mut preds, mut truths, mut lasts) = (vec![], vec![], vec![]);
        for (f, t) in &observed {
            let whole = t.len() == f.samples.first().map_or(0, |s| s.len());
            if t.len() >= len && len > 0 && (whole || !whole_future) {
                preds.push(f.samples.iter().map(|s| s[..len].to_vec()).collect::<Vec<_>>());
                truths.push(t[..len].to_vec());
                lasts.push(f.last);
            }
        }
        scored.push((minutes.unwrap_or((len as i64 * step_s) as f64 / 60.0), truths.len()));
        let mut rows = evaluate(&model, steps, seed, &preds, &truths, step_s);
        rows.extend(distribution_rows(&model, steps, seed, &preds, &truths, &lasts, step_s, None, true));
        out.extend(rows.into_iter().filter(|r| match minutes {
            Some(m) => r.horizon_min == m && !r.metric.ends_with("de_km"),
            None => r.metric.ends_with("de_km"),
        }));
    }
    Ok(Verified { rows: out, forecasts: observed.len(), scored, model })
}

/// Every row of raw stores (all their hours) or OpenSky files/folders, as verify reads them; a
/// file that cannot be read is named and skipped, as ingest skips it.
pub fn read_observed(paths: &[PathBuf]) -> Result<Vec<StateRow>> {
    let mut rows = Vec::new();
    for p in paths {
        let mut recorded = super::Recorded::open(p)?;
        while let Some(next) = recorded.next_rows() {
            match next {
                Ok(r) => rows.extend(r),
                Err(e) => eprintln!("warning: skipping: {e:#}"),
            }
        }
    }
    Ok(rows)
}
