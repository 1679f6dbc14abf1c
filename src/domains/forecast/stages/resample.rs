//! Resample: `segment/points/` (its parts in order) → `resample/points.parquet` + `resample/flights.parquet`.
//!
//! Each flight goes onto a regular grid of `step_s` seconds aligned to the Unix epoch (so grids
//! of different flights share instants), by linear interpolation between the raw points around
//! each grid time, inside the flight only. Track (heading) and longitude are unwrapped before
//! interpolation and wrapped after, so 359° → 1° and the antimeridian do not sweep backwards.

use std::path::Path;
use std::sync::Arc;

use anyhow::Result;
use arrow_array::{ArrayRef, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, SchemaRef};

use super::points::{for_each_point, Point};
use crate::domains::forecast::config::ResampleConfig;
use crate::engine::parquet::read_batches;
use crate::engine::parquet::StreamingParquet;
use crate::engine::stage::StageSummary;
use crate::opensky::record::icao_hex;

/// One flight on the regular grid. Altitude in metres, angles in degrees, speeds in m/s.
#[derive(Debug, Clone, Default)]
pub struct Resampled {
    pub flight_id: String,
    pub icao24: u32,
    pub callsign: Option<String>,
    pub n_raw: usize,
    pub time: Vec<i64>,
    pub lon: Vec<f64>,
    pub lat: Vec<f64>,
    pub alt_m: Vec<f64>,
    pub velocity: Vec<f64>,
    pub track: Vec<f64>,
    pub vertrate: Vec<f64>,
    /// Time between the two raw points a grid point was interpolated from (0 when one sits on it).
    pub source_gap_s: Vec<i64>,
}

pub fn resampled_schema() -> SchemaRef {
    super::points::documented(vec![
        Field::new("flight_id", DataType::Utf8, false),
        super::points::time_field("time"),
        Field::new("lon", DataType::Float64, false),
        Field::new("lat", DataType::Float64, false),
        Field::new("alt_m", DataType::Float64, false),
        Field::new("velocity", DataType::Float64, true),
        Field::new("track", DataType::Float64, true),
        Field::new("vertrate", DataType::Float64, true),
        Field::new("source_gap_s", DataType::Int64, false),
    ])
}

pub fn flights_schema() -> SchemaRef {
    let f = |n: &str, t: DataType, null: bool| Field::new(n, t, null);
    super::points::documented(vec![
        f("flight_id", DataType::Utf8, false),
        f("icao24", DataType::Utf8, false),
        f("callsign", DataType::Utf8, true),
        super::points::time_field("start_time"),
        super::points::time_field("end_time"),
        f("n_raw", DataType::Int64, false),
        f("n_points", DataType::Int64, false),
        f("lon_min", DataType::Float64, false),
        f("lon_max", DataType::Float64, false),
        f("lat_min", DataType::Float64, false),
        f("lat_max", DataType::Float64, false),
        f("alt_m_min", DataType::Float64, false),
        f("alt_m_max", DataType::Float64, false),
    ])
}

/// Unwraps an angle series in degrees (numpy.unwrap with period 360).
pub fn unwrap_deg(v: &[f64]) -> Vec<f64> {
    let mut out = Vec::with_capacity(v.len());
    let mut offset = 0.0;
    let mut prev: Option<f64> = None;
    for &x in v {
        if x.is_nan() {
            out.push(f64::NAN);
            continue;
        }
        if let Some(p) = prev {
            let d = x - p;
            if d > 180.0 {
                offset -= 360.0;
            } else if d < -180.0 {
                offset += 360.0;
            }
        }
        prev = Some(x);
        out.push(x + offset);
    }
    out
}

fn lerp(a: f64, b: f64, w: f64) -> f64 {
    if a.is_nan() || b.is_nan() {
        // A speed or track missing on one side: take the side that has it rather than lose the point.
        if w < 0.5 && !a.is_nan() {
            a
        } else if !b.is_nan() {
            b
        } else {
            a
        }
    } else {
        a + (b - a) * w
    }
}

/// Puts one flight (points in time order) on the grid.
pub fn resample_flight(flight_id: &str, pts: &[Point], step_s: i64) -> Resampled {
    let mut r = Resampled {
        flight_id: flight_id.to_string(),
        icao24: pts.first().map(|p| p.icao24).unwrap_or(0),
        callsign: pts.iter().find_map(|p| p.callsign.map(|c| c.as_str().to_string())),
        n_raw: pts.len(),
        ..Default::default()
    };
    if pts.is_empty() {
        return r;
    }
    let lon_u = unwrap_deg(&pts.iter().map(|p| p.lon).collect::<Vec<_>>());
    let trk_u = unwrap_deg(&pts.iter().map(|p| p.heading).collect::<Vec<_>>());
    let t_first = pts[0].time;
    let t_last = pts[pts.len() - 1].time;
    let mut g = t_first.div_euclid(step_s) * step_s;
    if g < t_first {
        g += step_s;
    }
    let mut j = 0; // pts[j].time <= g < pts[j + 1].time
    while g <= t_last {
        while j + 1 < pts.len() && pts[j + 1].time <= g {
            j += 1;
        }
        let (a, b) = (&pts[j], &pts[(j + 1).min(pts.len() - 1)]);
        let w = if b.time > a.time { (g - a.time) as f64 / (b.time - a.time) as f64 } else { 0.0 };
        let jb = (j + 1).min(pts.len() - 1);
        r.time.push(g);
        r.lon.push(crate::domains::forecast::data::wrap_lon(lon_u[j] + (lon_u[jb] - lon_u[j]) * w));
        r.lat.push(a.lat + (b.lat - a.lat) * w);
        r.alt_m.push(a.alt_m + (b.alt_m - a.alt_m) * w);
        r.velocity.push(lerp(a.velocity, b.velocity, w));
        let t = lerp(trk_u[j], trk_u[jb], w);
        r.track.push(if t.is_nan() { t } else { t.rem_euclid(360.0) });
        r.vertrate.push(lerp(a.vertrate, b.vertrate, w));
        r.source_gap_s.push(if a.time == g { 0 } else { b.time - a.time });
        g += step_s;
    }
    r
}

fn opt(v: &[f64]) -> ArrayRef {
    crate::opensky::record::nan_as_null(v.iter().copied())
}

pub fn resampled_to_batch(flights: &[Resampled]) -> RecordBatch {
    let ids = StringArray::from_iter_values(flights.iter().flat_map(|f| std::iter::repeat_n(f.flight_id.as_str(), f.time.len())));
    let cat = |get: fn(&Resampled) -> &Vec<f64>| -> Vec<f64> { flights.iter().flat_map(|f| get(f).iter().copied()).collect() };
    let cols: Vec<ArrayRef> = vec![
        Arc::new(ids),
        super::points::time_array(flights.iter().flat_map(|f| f.time.iter().copied())),
        Arc::new(Float64Array::from(cat(|f| &f.lon))),
        Arc::new(Float64Array::from(cat(|f| &f.lat))),
        Arc::new(Float64Array::from(cat(|f| &f.alt_m))),
        opt(&cat(|f| &f.velocity)),
        opt(&cat(|f| &f.track)),
        opt(&cat(|f| &f.vertrate)),
        Arc::new(Int64Array::from_iter_values(flights.iter().flat_map(|f| f.source_gap_s.iter().copied()))),
    ];
    RecordBatch::try_new(resampled_schema(), cols).expect("columns match the resampled schema")
}

fn min_max(v: &[f64]) -> (f64, f64) {
    v.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| (lo.min(*x), hi.max(*x)))
}

/// One row of `flights.parquet`: what the window stage needs to split and normalise
/// without holding any flight's points.
#[derive(Debug, Clone)]
pub struct FlightSummary {
    pub flight_id: String,
    pub icao24: u32,
    pub callsign: Option<String>,
    pub start_time: i64,
    pub end_time: i64,
    pub n_raw: usize,
    pub n_points: usize,
    pub lon: (f64, f64),
    pub lat: (f64, f64),
    pub alt_m: (f64, f64),
}

impl From<&Resampled> for FlightSummary {
    fn from(f: &Resampled) -> Self {
        Self {
            flight_id: f.flight_id.clone(),
            icao24: f.icao24,
            callsign: f.callsign.clone(),
            start_time: f.time[0],
            end_time: f.time[f.time.len() - 1],
            n_raw: f.n_raw,
            n_points: f.time.len(),
            lon: min_max(&f.lon),
            lat: min_max(&f.lat),
            alt_m: min_max(&f.alt_m),
        }
    }
}

pub fn flights_to_batch(flights: &[FlightSummary]) -> RecordBatch {
    let f64col = |get: fn(&FlightSummary) -> f64| -> ArrayRef { Arc::new(Float64Array::from_iter_values(flights.iter().map(get))) };
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(flights.iter().map(|f| f.flight_id.as_str()))),
        Arc::new(StringArray::from_iter_values(flights.iter().map(|f| icao_hex(f.icao24)))),
        Arc::new(StringArray::from_iter(flights.iter().map(|f| f.callsign.as_deref()))),
        super::points::time_array(flights.iter().map(|f| f.start_time)),
        super::points::time_array(flights.iter().map(|f| f.end_time)),
        Arc::new(Int64Array::from_iter_values(flights.iter().map(|f| f.n_raw as i64))),
        Arc::new(Int64Array::from_iter_values(flights.iter().map(|f| f.n_points as i64))),
        f64col(|f| f.lon.0),
        f64col(|f| f.lon.1),
        f64col(|f| f.lat.0),
        f64col(|f| f.lat.1),
        f64col(|f| f.alt_m.0),
        f64col(|f| f.alt_m.1),
    ];
    RecordBatch::try_new(flights_schema(), cols).expect("columns match the flights schema")
}

pub fn read_flights(path: &Path) -> Result<Vec<FlightSummary>> {
    use crate::engine::parquet::column;
    let mut out = Vec::new();
    for b in read_batches(path)? {
        let b = b?;
        let id = column::<StringArray>(&b, "flight_id")?;
        let icao = column::<StringArray>(&b, "icao24")?;
        let cs = column::<StringArray>(&b, "callsign")?;
        let i64c = |n| column::<Int64Array>(&b, n);
        let tc = |n| column::<super::points::TimeArray>(&b, n);
        let (st, en, nr, np) = (tc("start_time")?, tc("end_time")?, i64c("n_raw")?, i64c("n_points")?);
        let f = |n| column::<Float64Array>(&b, n);
        let (a, bb, c, d, e, g) = (f("lon_min")?, f("lon_max")?, f("lat_min")?, f("lat_max")?, f("alt_m_min")?, f("alt_m_max")?);
        for i in 0..b.num_rows() {
            use arrow_array::Array;
            out.push(FlightSummary {
                flight_id: id.value(i).to_string(),
                icao24: crate::opensky::record::parse_icao(icao.value(i)).unwrap_or(0),
                callsign: (!cs.is_null(i)).then(|| cs.value(i).to_string()),
                start_time: super::points::secs(st, i),
                end_time: super::points::secs(en, i),
                n_raw: nr.value(i) as usize,
                n_points: np.value(i) as usize,
                lon: (a.value(i), bb.value(i)),
                lat: (c.value(i), d.value(i)),
                alt_m: (e.value(i), g.value(i)),
            });
        }
    }
    Ok(out)
}

/// The share of grid points interpolated over more than one grid step from which the stage
/// warns (OpenSky's live feed reports every few seconds; a store at 60 s on a 30-s grid gives half).
pub const SPARSE_WARN_SHARE: f64 = 0.25;

pub fn run(inputs: &[std::path::PathBuf], cfg: &ResampleConfig, out_dir: &Path) -> Result<StageSummary> {
    let t0 = std::time::Instant::now();
    let mut s = StageSummary::new("resample");
    let mut points_w = StreamingParquet::create(&out_dir.join("points.parquet"), resampled_schema())?;
    let mut all_flights: Vec<FlightSummary> = Vec::new();
    let mut pending: Vec<Resampled> = Vec::new();
    let mut pending_rows = 0usize;
    let mut cur_id: Option<String> = None;
    let mut cur: Vec<Point> = Vec::new();
    let finish_flight = |id: &str, pts: &mut Vec<Point>, pending: &mut Vec<Resampled>, pending_rows: &mut usize, s: &mut StageSummary| {
        let r = resample_flight(id, pts, cfg.step_s);
        pts.clear();
        if r.time.is_empty() {
            s.add("flights_without_grid_point", 1);
            return;
        }
        s.rows_out += r.time.len() as u64;
        // A store reporting more sparsely than the grid: its grid points are drawn lines.
        s.add("grid_points_interpolated_over_step", r.source_gap_s.iter().filter(|&&g| g > cfg.step_s).count() as u64);
        *pending_rows += r.time.len();
        pending.push(r);
    };
    for batch in inputs.iter().map(|f| read_batches(f)).collect::<Result<Vec<_>>>()?.into_iter().flatten() {
        for_each_point(&batch?, &mut |id, p| {
            s.rows_in += 1;
            if cur_id.as_deref() != Some(id) {
                if let Some(prev) = cur_id.take() {
                    finish_flight(&prev, &mut cur, &mut pending, &mut pending_rows, &mut s);
                }
                cur_id = Some(id.to_string());
            }
            cur.push(p);
            Ok(())
        })?;
        if pending_rows >= 65_536 {
            points_w.write(&resampled_to_batch(&pending))?;
            all_flights.extend(pending.drain(..).map(|f| FlightSummary::from(&f)));
            pending_rows = 0;
        }
    }
    if let Some(prev) = cur_id.take() {
        finish_flight(&prev, &mut cur, &mut pending, &mut pending_rows, &mut s);
    }
    points_w.write(&resampled_to_batch(&pending))?;
    all_flights.extend(pending.drain(..).map(|f| FlightSummary::from(&f)));
    points_w.finish()?;
    crate::engine::parquet::write_parquet_atomic(&out_dir.join("flights.parquet"), &flights_to_batch(&all_flights))?;
    s.add("flights", all_flights.len() as u64);
    let over = s.counts.get("grid_points_interpolated_over_step").copied().unwrap_or(0);
    if over as f64 >= SPARSE_WARN_SHARE * s.rows_out.max(1) as f64 {
        tracing::warn!(
            "{over} of {} grid points ({:.0} %) lie between raw reports more than one grid step ({} s) apart: the store reports \
             more sparsely than the grid, so those points are interpolated lines (constant velocity extrapolates them exactly)",
            s.rows_out,
            100.0 * over as f64 / s.rows_out.max(1) as f64,
            cfg.step_s
        );
    }
    s.seconds = t0.elapsed().as_secs_f64();
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pt(time: i64, lat: f64, lon: f64, alt: f64, heading: f64) -> Point {
        Point {
            icao24: 1,
            callsign: None,
            time,
            lat,
            lon,
            alt_m: alt,
            velocity: 100.0,
            heading,
            vertrate: 0.0,
            onground: None,
            contact_gap_s: 1,
        }
    }

    #[test]
    fn grid_points_interpolate_linearly_between_raw_points() {
        let pts = vec![pt(1000, 43.0, 6.0, 3000.0, 90.0), pt(1040, 43.4, 6.8, 3400.0, 90.0), pt(1100, 43.4, 7.4, 3400.0, 90.0)];
        let r = resample_flight("f", &pts, 30);
        assert_eq!(r.time, vec![1020, 1050, 1080]);
        assert!((r.lat[0] - 43.2).abs() < 1e-12);
        assert!((r.lon[0] - 6.4).abs() < 1e-12);
        assert!((r.alt_m[0] - 3200.0).abs() < 1e-9);
        assert!((r.lon[1] - 6.9).abs() < 1e-12);
        assert_eq!(r.source_gap_s, vec![40, 60, 60]);
    }

    #[test]
    fn track_and_longitude_are_unwrapped_then_wrapped() {
        let pts = vec![pt(0, 0.0, 179.9, 1000.0, 359.0), pt(60, 0.0, -179.9, 1000.0, 1.0)];
        let r = resample_flight("f", &pts, 30);
        assert_eq!(r.time, vec![0, 30, 60]);
        assert!((r.track[1] - 0.0).abs() < 1e-9 || (r.track[1] - 360.0).abs() < 1e-9, "{:?}", r.track);
        assert!((r.lon[1].abs() - 180.0).abs() < 1e-9, "crosses the antimeridian, not 0°: {:?}", r.lon);
        assert!((r.lon[2] + 179.9).abs() < 1e-9);
    }
}
