//! The track point handed between clean, segment and resample, and its parquet form.

use std::sync::Arc;

use anyhow::{anyhow, Result};
use arrow_array::builder::{BooleanBuilder, StringBuilder};
use arrow_array::{Array, ArrayRef, BooleanArray, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, SchemaRef};

use crate::engine::parquet::column;
use crate::opensky::record::{icao_hex_bytes, nan_as_null, parse_icao, ShortStr};

/// One cleaned position. Altitude is in metres (barometric unless configured otherwise).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Point {
    pub icao24: u32,
    pub callsign: Option<ShortStr>,
    pub time: i64,
    pub lat: f64,
    pub lon: f64,
    pub alt_m: f64,
    pub velocity: f64,
    pub heading: f64,
    pub vertrate: f64,
    pub onground: Option<bool>,
    /// Longest silence (no row at all from this aircraft) since the previous kept point, in
    /// seconds (`i64::MAX` after a position discontinuity: a run's first point, which has no
    /// previous kept point; parquet stores that as null). Segment splits on it, so positions
    /// dropped by cleaning never split a flight.
    pub contact_gap_s: i64,
}

/// Time columns of the stage artefacts: parquet TIMESTAMP (UTC), so DuckDB, polars and pandas
/// read them as instants (the raw store keeps OpenSky's integer `time`). Milliseconds because
/// parquet has no seconds unit (arrow's seconds are written as a bare INT64); the values stay
/// whole seconds, read back with [`secs`].
pub type TimeArray = arrow_array::TimestampMillisecondArray;

pub fn time_type() -> DataType {
    DataType::Timestamp(arrow_schema::TimeUnit::Millisecond, Some("UTC".into()))
}

/// Seconds since the epoch of row i of a time column.
pub fn secs(a: &TimeArray, i: usize) -> i64 {
    a.value(i).div_euclid(1000)
}

pub fn time_field(name: &str) -> Field {
    Field::new(name, time_type(), false)
}

pub fn time_array(values: impl IntoIterator<Item = i64>) -> ArrayRef {
    Arc::new(TimeArray::from_iter_values(values.into_iter().map(|t| t * 1000)).with_timezone("UTC"))
}

/// The data dictionary of the stage artefacts: (column, unit, meaning). Attached to every
/// schema's fields as parquet field metadata (`unit`, `description`; pyarrow and polars show it).
pub const DICTIONARY: &[(&str, &str, &str)] = &[
    ("flight_id", "", "<icao24>_<callsign>_<first point UTC %Y%m%dT%H%M%SZ>, or segment_<n> from a split file"),
    ("icao24", "", "24-bit ICAO transponder address, 6 lowercase hex digits"),
    ("callsign", "", "callsign as broadcast, trailing spaces removed; null when none was heard"),
    ("time", "UTC", "time of the state vector (OpenSky's `time`; the position is at most 15 s older)"),
    ("start_time", "UTC", "first point (flights) or first history point (windows)"),
    ("end_time", "UTC", "last point of the flight"),
    ("forecast_time", "UTC", "last history point: the forecast is issued here"),
    ("lat", "deg", "WGS84 latitude"),
    ("lon", "deg", "WGS84 longitude"),
    (
        "alt_m",
        "m",
        "barometric altitude (pressure altitude, OpenSky baroaltitude) unless clean.altitude_source = geo (geometric, GNSS height)",
    ),
    ("velocity", "m/s", "ground speed (not airspeed)"),
    ("heading", "deg", "true track over ground, clockwise from north (not the nose heading)"),
    ("track", "deg", "true track over ground, clockwise from north"),
    ("vertrate", "m/s", "vertical rate, positive climbing"),
    ("onground", "", "surface position message; null when not sent"),
    ("contact_gap_s", "s", "longest silence of the aircraft since the previous kept point; null at a run's first point"),
    ("source_gap_s", "s", "time between the two raw points this grid point was interpolated from (0 when one sits on it)"),
    ("window_id", "", "window number, unique across the train, val and test files of a run"),
    (
        "horizon_min",
        "min",
        "the tables' horizon label: 0 is the first future point, 15 and 30 the points at future index 15·60/step − 1 and 30·60/step − 1",
    ),
    ("seed", "", "evaluation seed of the samples (a deterministic model: 0 only)"),
    ("error_km", "km", "geodesic distance from the mean of the K samples to the true position"),
    ("alt_error_ft", "ft", "altitude of the mean of the K samples minus the true altitude"),
    ("crps_lon", "deg", "CRPS of the K samples' longitude (a deterministic model: its absolute error)"),
    ("crps_lat", "deg", "CRPS of the K samples' latitude"),
    ("crps_alt_ft", "ft", "CRPS of the K samples' altitude"),
    ("in_band_80_lon", "", "the K samples' central 80 % band (10th–90th percentile at p·(K + 1)) holds the true longitude"),
    ("in_band_80_lat", "", "the same for the latitude"),
    ("in_band_80_alt_ft", "", "the same for the altitude"),
    (
        "last_point_source_gap_s",
        "s",
        "source_gap_s of the window's last history point: over one grid step, the forecast starts from an interpolated line (null: not known)",
    ),
    ("n_raw", "", "raw (cleaned) points of the flight"),
    ("n_points", "", "grid points of the flight after resampling"),
    ("lon_min", "deg", "westernmost grid point of the flight"),
    ("lon_max", "deg", "easternmost grid point of the flight"),
    ("lat_min", "deg", "southernmost grid point of the flight"),
    ("lat_max", "deg", "northernmost grid point of the flight"),
    ("alt_m_min", "m", "lowest grid point of the flight"),
    ("alt_m_max", "m", "highest grid point of the flight"),
    ("history_lon", "deg", "longitudes of the history points, oldest first, one per grid step"),
    ("history_lat", "deg", "latitudes of the history points, oldest first"),
    ("history_alt_m", "m", "altitudes of the history points, oldest first"),
    ("future_lon", "deg", "longitudes to forecast; element 0 is one grid step after forecast_time"),
    ("future_lat", "deg", "latitudes to forecast; element 0 is one grid step after forecast_time"),
    ("future_alt_m", "m", "altitudes to forecast; element 0 is one grid step after forecast_time"),
    ("history_lon_n", "1", "history_lon normalised to [-1, 1] with the train split's range (window/metadata.json)"),
    ("history_lat_n", "1", "history_lat normalised to [-1, 1] with the train split's range"),
    ("history_alt_m_n", "1", "history_alt_m normalised to [-1, 1] with the train split's range"),
    ("future_lon_n", "1", "future_lon normalised to [-1, 1] with the train split's range"),
    ("future_lat_n", "1", "future_lat normalised to [-1, 1] with the train split's range"),
    ("future_alt_m_n", "1", "future_alt_m normalised to [-1, 1] with the train split's range"),
];

/// A schema of `fields`, each with its unit and meaning from [`DICTIONARY`] as field metadata.
pub fn documented(fields: Vec<Field>) -> SchemaRef {
    crate::engine::parquet::documented(fields, DICTIONARY)
}

pub fn points_schema(with_flight_id: bool) -> SchemaRef {
    let mut fields = Vec::new();
    if with_flight_id {
        fields.push(Field::new("flight_id", DataType::Utf8, false));
    }
    fields.extend([
        Field::new("icao24", DataType::Utf8, false),
        Field::new("callsign", DataType::Utf8, true),
        time_field("time"),
        Field::new("lat", DataType::Float64, false),
        Field::new("lon", DataType::Float64, false),
        Field::new("alt_m", DataType::Float64, false),
        Field::new("velocity", DataType::Float64, true),
        Field::new("heading", DataType::Float64, true),
        Field::new("vertrate", DataType::Float64, true),
        Field::new("onground", DataType::Boolean, true),
        Field::new("contact_gap_s", DataType::Int64, true),
    ]);
    documented(fields)
}

fn opt_floats(points: &[Point], get: impl Fn(&Point) -> f64) -> ArrayRef {
    nan_as_null(points.iter().map(get))
}

/// `flight_ids[i]` names point i's flight when given.
pub fn points_to_batch(points: &[Point], flight_ids: Option<&[&str]>) -> RecordBatch {
    let mut cols: Vec<ArrayRef> = Vec::new();
    if let Some(ids) = flight_ids {
        cols.push(Arc::new(StringArray::from_iter_values(ids.iter())));
    }
    let mut icao = StringBuilder::with_capacity(points.len(), points.len() * 6);
    let mut cs = StringBuilder::with_capacity(points.len(), points.len() * 8);
    let mut og = BooleanBuilder::with_capacity(points.len());
    for p in points {
        icao.append_value(std::str::from_utf8(&icao_hex_bytes(p.icao24)).unwrap_or_default());
        cs.append_option(p.callsign.as_ref().map(|c| c.as_str()));
        og.append_option(p.onground);
    }
    cols.push(Arc::new(icao.finish()));
    cols.push(Arc::new(cs.finish()));
    cols.push(time_array(points.iter().map(|p| p.time)));
    cols.push(Arc::new(Float64Array::from_iter_values(points.iter().map(|p| p.lat))));
    cols.push(Arc::new(Float64Array::from_iter_values(points.iter().map(|p| p.lon))));
    cols.push(Arc::new(Float64Array::from_iter_values(points.iter().map(|p| p.alt_m))));
    cols.push(opt_floats(points, |p| p.velocity));
    cols.push(opt_floats(points, |p| p.heading));
    cols.push(opt_floats(points, |p| p.vertrate));
    cols.push(Arc::new(og.finish()));
    cols.push(Arc::new(points.iter().map(|p| (p.contact_gap_s != i64::MAX).then_some(p.contact_gap_s)).collect::<Int64Array>()));
    RecordBatch::try_new(points_schema(flight_ids.is_some()), cols).expect("columns match the points schema")
}

/// Hands each point of a batch to `f`, with its flight id ("" when the batch has none).
pub fn for_each_point(b: &RecordBatch, f: &mut dyn FnMut(&str, Point) -> Result<()>) -> Result<()> {
    let fid = b.column_by_name("flight_id").and_then(|c| c.as_any().downcast_ref::<StringArray>());
    let icao = column::<StringArray>(b, "icao24")?;
    let cs = column::<StringArray>(b, "callsign")?;
    let time = column::<TimeArray>(b, "time")?;
    let (lat, lon, alt) = (column::<Float64Array>(b, "lat")?, column::<Float64Array>(b, "lon")?, column::<Float64Array>(b, "alt_m")?);
    let (vel, hdg, vr) =
        (column::<Float64Array>(b, "velocity")?, column::<Float64Array>(b, "heading")?, column::<Float64Array>(b, "vertrate")?);
    let og = column::<BooleanArray>(b, "onground")?;
    let gap = column::<Int64Array>(b, "contact_gap_s")?;
    let fl = |a: &Float64Array, i: usize| if a.is_null(i) { f64::NAN } else { a.value(i) };
    for i in 0..b.num_rows() {
        let p = Point {
            icao24: parse_icao(icao.value(i)).ok_or_else(|| anyhow!("bad icao24 {:?}", icao.value(i)))?,
            callsign: if cs.is_null(i) { None } else { ShortStr::new(cs.value(i)) },
            time: secs(time, i),
            lat: lat.value(i),
            lon: lon.value(i),
            alt_m: alt.value(i),
            velocity: fl(vel, i),
            heading: fl(hdg, i),
            vertrate: fl(vr, i),
            onground: if og.is_null(i) { None } else { Some(og.value(i)) },
            contact_gap_s: if gap.is_null(i) { i64::MAX } else { gap.value(i) },
        };
        f(fid.map_or("", |a| a.value(i)), p)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_start_has_a_null_contact_gap_not_a_huge_number() {
        let p = |t: i64, gap: i64| Point {
            icao24: 0x39b415,
            callsign: None,
            time: t,
            lat: 43.0,
            lon: 6.0,
            alt_m: 1000.0,
            velocity: f64::NAN,
            heading: 90.0,
            vertrate: 0.0,
            onground: None,
            contact_gap_s: gap,
        };
        let b = points_to_batch(&[p(1, i64::MAX), p(2, 1)], None);
        let gap = column::<Int64Array>(&b, "contact_gap_s").unwrap();
        assert!(gap.is_null(0) && gap.value(1) == 1, "an average over the column must not see i64::MAX");
        let mut back = Vec::new();
        for_each_point(&b, &mut |_, q| {
            back.push(q.contact_gap_s);
            Ok(())
        })
        .unwrap();
        assert_eq!(back, vec![i64::MAX, 1], "segment still splits on a run start");
    }
}
