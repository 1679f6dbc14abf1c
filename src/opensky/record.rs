//! One OpenSky state vector, typed, and its Arrow/parquet schema in the raw store.
//!
//! Units are OpenSky's: seconds since the Unix epoch (UTC), degrees, m/s, metres.
//! Floats use NaN for "no value" in memory and become parquet nulls on write.

use std::sync::Arc;

use arrow_array::builder::{BooleanBuilder, Float64Builder, Int64Builder, StringBuilder};
use arrow_array::{Array, ArrayRef, BooleanArray, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, SchemaRef};

/// A string of at most 8 bytes stored inline (callsign, squawk): no allocation per row.
#[derive(Clone, Copy, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub struct ShortStr {
    len: u8,
    buf: [u8; 8],
}

impl ShortStr {
    pub fn new(s: &str) -> Option<Self> {
        let b = s.as_bytes();
        if b.len() > 8 {
            return None;
        }
        let mut buf = [0u8; 8];
        buf[..b.len()].copy_from_slice(b);
        Some(Self { len: b.len() as u8, buf })
    }
    pub fn as_str(&self) -> &str {
        // Built only from &str, so always valid UTF-8.
        std::str::from_utf8(&self.buf[..self.len as usize]).unwrap_or("")
    }
}

impl std::fmt::Debug for ShortStr {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:?}", self.as_str())
    }
}

#[derive(Clone, Debug)]
pub struct StateRow {
    pub time: i64,
    /// The 24-bit ICAO address; written as 6 lower-case hex digits.
    pub icao24: u32,
    pub lat: f64,
    pub lon: f64,
    pub velocity: f64,
    pub heading: f64,
    pub vertrate: f64,
    pub callsign: Option<ShortStr>,
    pub onground: Option<bool>,
    pub alert: Option<bool>,
    pub spi: Option<bool>,
    pub squawk: Option<ShortStr>,
    pub baroaltitude: f64,
    pub geoaltitude: f64,
    pub lastposupdate: f64,
    pub lastcontact: f64,
}

impl StateRow {
    pub fn new(time: i64, icao24: u32) -> Self {
        Self {
            time,
            icao24,
            lat: f64::NAN,
            lon: f64::NAN,
            velocity: f64::NAN,
            heading: f64::NAN,
            vertrate: f64::NAN,
            callsign: None,
            onground: None,
            alert: None,
            spi: None,
            squawk: None,
            baroaltitude: f64::NAN,
            geoaltitude: f64::NAN,
            lastposupdate: f64::NAN,
            lastcontact: f64::NAN,
        }
    }
}

pub fn icao_hex(icao: u32) -> String {
    String::from_utf8_lossy(&icao_hex_bytes(icao)).into_owned()
}

/// Six lower-case hex digits without going through `format!` (hot in every writer).
pub fn icao_hex_bytes(icao: u32) -> [u8; 6] {
    const HEX: &[u8; 16] = b"0123456789abcdef";
    let mut out = [0u8; 6];
    for (i, o) in out.iter_mut().enumerate() {
        *o = HEX[((icao >> (20 - 4 * i)) & 0xf) as usize];
    }
    out
}

pub fn parse_icao(s: &str) -> Option<u32> {
    let s = crate::engine::util::trim(s);
    if s.is_empty() || s.len() > 6 {
        return None;
    }
    u32::from_str_radix(s, 16).ok()
}

/// The raw store's columns as OpenSky documents them: (column, unit, meaning), attached to the
/// store's parquet fields as metadata.
pub const STORE_DICTIONARY: &[(&str, &str, &str)] = &[
    ("time", "s", "Unix time (UTC seconds) of the state vector"),
    ("icao24", "", "24-bit ICAO transponder address, 6 lowercase hex digits"),
    ("lat", "deg", "WGS84 latitude; null when no position was received"),
    ("lon", "deg", "WGS84 longitude; null when no position was received"),
    ("velocity", "m/s", "ground speed"),
    ("heading", "deg", "true track over ground, clockwise from north"),
    ("vertrate", "m/s", "vertical rate, positive climbing"),
    ("callsign", "", "callsign as broadcast (8 characters, may be padded)"),
    ("onground", "", "the last position came from a surface position message"),
    ("alert", "", "the special-purpose alert indicator is set"),
    ("spi", "", "the special position identification flag is set"),
    ("squawk", "", "transponder code (4 octal digits)"),
    ("baroaltitude", "m", "barometric (pressure) altitude"),
    ("geoaltitude", "m", "geometric altitude (GNSS height)"),
    ("lastposupdate", "s", "Unix time of the last position update"),
    ("lastcontact", "s", "Unix time of the last message received from the transponder"),
];

/// The raw store's columns, named as in OpenSky's historical dumps.
pub fn store_schema() -> SchemaRef {
    let f = |n: &str, t: DataType, null: bool| Field::new(n, t, null);
    crate::engine::parquet::documented(
        vec![
            f("time", DataType::Int64, false),
            f("icao24", DataType::Utf8, false),
            f("lat", DataType::Float64, true),
            f("lon", DataType::Float64, true),
            f("velocity", DataType::Float64, true),
            f("heading", DataType::Float64, true),
            f("vertrate", DataType::Float64, true),
            f("callsign", DataType::Utf8, true),
            f("onground", DataType::Boolean, true),
            f("alert", DataType::Boolean, true),
            f("spi", DataType::Boolean, true),
            f("squawk", DataType::Utf8, true),
            f("baroaltitude", DataType::Float64, true),
            f("geoaltitude", DataType::Float64, true),
            f("lastposupdate", DataType::Float64, true),
            f("lastcontact", DataType::Float64, true),
        ],
        STORE_DICTIONARY,
    )
}

/// A Float64 column where NaN (our in-memory "no value") becomes a parquet null.
pub fn nan_as_null(values: impl ExactSizeIterator<Item = f64>) -> ArrayRef {
    let mut b = Float64Builder::with_capacity(values.len());
    for v in values {
        if v.is_nan() {
            b.append_null()
        } else {
            b.append_value(v)
        }
    }
    Arc::new(b.finish())
}

fn floats(rows: &[StateRow], get: impl Fn(&StateRow) -> f64) -> ArrayRef {
    nan_as_null(rows.iter().map(get))
}

fn bools(rows: &[StateRow], get: impl Fn(&StateRow) -> Option<bool>) -> ArrayRef {
    let mut b = BooleanBuilder::with_capacity(rows.len());
    for r in rows {
        b.append_option(get(r));
    }
    Arc::new(b.finish())
}

fn short_strs(rows: &[StateRow], get: impl Fn(&StateRow) -> Option<ShortStr>) -> ArrayRef {
    let mut b = StringBuilder::with_capacity(rows.len(), rows.len() * 8);
    for r in rows {
        match get(r) {
            Some(s) => b.append_value(s.as_str()),
            None => b.append_null(),
        }
    }
    Arc::new(b.finish())
}

pub fn rows_to_batch(rows: &[StateRow]) -> RecordBatch {
    let mut time = Int64Builder::with_capacity(rows.len());
    let mut icao = StringBuilder::with_capacity(rows.len(), rows.len() * 6);
    for r in rows {
        time.append_value(r.time);
        icao.append_value(std::str::from_utf8(&icao_hex_bytes(r.icao24)).unwrap_or_default());
    }
    let cols: Vec<ArrayRef> = vec![
        Arc::new(time.finish()),
        Arc::new(icao.finish()),
        floats(rows, |r| r.lat),
        floats(rows, |r| r.lon),
        floats(rows, |r| r.velocity),
        floats(rows, |r| r.heading),
        floats(rows, |r| r.vertrate),
        short_strs(rows, |r| r.callsign),
        bools(rows, |r| r.onground),
        bools(rows, |r| r.alert),
        bools(rows, |r| r.spi),
        short_strs(rows, |r| r.squawk),
        floats(rows, |r| r.baroaltitude),
        floats(rows, |r| r.geoaltitude),
        floats(rows, |r| r.lastposupdate),
        floats(rows, |r| r.lastcontact),
    ];
    RecordBatch::try_new(store_schema(), cols).expect("columns match the store schema")
}

/// Reads a store batch back into rows. Columns are found by name, so extra columns are ignored.
pub fn batch_to_rows(batch: &RecordBatch, out: &mut Vec<StateRow>) -> anyhow::Result<()> {
    fn col<'a, T: 'static>(b: &'a RecordBatch, name: &str) -> anyhow::Result<&'a T> {
        b.column_by_name(name)
            .ok_or_else(|| anyhow::anyhow!("store file lacks column {name:?}"))?
            .as_any()
            .downcast_ref::<T>()
            .ok_or_else(|| anyhow::anyhow!("store column {name:?} has an unexpected type"))
    }
    let time = col::<Int64Array>(batch, "time")?.values();
    let icao = col::<StringArray>(batch, "icao24")?;
    // Plain slices plus null checks: `PrimitiveArray::value` did not inline and showed at 7 % in profiles.
    fn floats<'a>(b: &'a RecordBatch, n: &str) -> anyhow::Result<Vec<f64>> {
        let a = col::<Float64Array>(b, n)?;
        Ok(match a.nulls() {
            None => a.values().to_vec(),
            Some(nulls) => a.values().iter().enumerate().map(|(i, v)| if nulls.is_null(i) { f64::NAN } else { *v }).collect(),
        })
    }
    let (lat, lon, vel, hdg, vr) =
        (floats(batch, "lat")?, floats(batch, "lon")?, floats(batch, "velocity")?, floats(batch, "heading")?, floats(batch, "vertrate")?);
    let (baro, geo, lpu, lc) =
        (floats(batch, "baroaltitude")?, floats(batch, "geoaltitude")?, floats(batch, "lastposupdate")?, floats(batch, "lastcontact")?);
    let cs = col::<StringArray>(batch, "callsign")?;
    let sq = col::<StringArray>(batch, "squawk")?;
    let bo = |n| col::<BooleanArray>(batch, n);
    let (og, al, spi) = (bo("onground")?, bo("alert")?, bo("spi")?);
    let b = |a: &BooleanArray, i: usize| if a.is_null(i) { None } else { Some(a.value(i)) };
    let s = |a: &StringArray, i: usize| if a.is_null(i) { None } else { ShortStr::new(a.value(i)) };
    out.reserve(batch.num_rows());
    for i in 0..batch.num_rows() {
        let icao24 = parse_icao(icao.value(i)).ok_or_else(|| anyhow::anyhow!("bad icao24 {:?} in store", icao.value(i)))?;
        out.push(StateRow {
            time: time[i],
            icao24,
            lat: lat[i],
            lon: lon[i],
            velocity: vel[i],
            heading: hdg[i],
            vertrate: vr[i],
            callsign: s(cs, i),
            onground: b(og, i),
            alert: b(al, i),
            spi: b(spi, i),
            squawk: s(sq, i),
            baroaltitude: baro[i],
            geoaltitude: geo[i],
            lastposupdate: lpu[i],
            lastcontact: lc[i],
        });
    }
    Ok(())
}
