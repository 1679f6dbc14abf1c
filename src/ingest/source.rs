//! Readers for OpenSky's published formats: hourly `states_*.csv.tar` dumps (a tar holding a
//! gzip CSV), bare `*.csv.gz` / `*.csv`, and REST `/api/states/all` JSON snapshots.
//! Rows stream out through a callback; malformed rows are returned as [`Reject`]s with the reason,
//! while a file that is not what it claims (bad gzip, truncated tar, unsafe member) fails whole.

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Component, Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use flate2::read::MultiGzDecoder;
use serde::{Deserialize, Serialize};

use super::record::{parse_icao, ShortStr, StateRow};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SourceKind {
    CsvTar,
    CsvGz,
    Csv,
    ApiJson,
}

impl SourceKind {
    pub fn of(path: &Path) -> Option<Self> {
        let name = path.file_name()?.to_string_lossy().to_ascii_lowercase();
        if name.ends_with(".tar") {
            Some(Self::CsvTar)
        } else if name.ends_with(".csv.gz") {
            Some(Self::CsvGz)
        } else if name.ends_with(".csv") {
            Some(Self::Csv)
        } else if name.ends_with(".json") {
            Some(Self::ApiJson)
        } else {
            None
        }
    }
}

/// A malformed row, kept aside with where it was and why.
#[derive(Debug, Clone, Serialize)]
pub struct Reject {
    /// Member of the tar (or the file itself) the row came from.
    pub member: String,
    /// 1-based line in the CSV, or 1-based index of the state in a JSON snapshot.
    pub line: u64,
    pub reason: String,
    pub raw: String,
}

/// Expands files and folders (recursively, sorted) into ingestible sources.
pub fn collect_sources(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut stack = vec![p.clone()];
            while let Some(dir) = stack.pop() {
                let mut entries: Vec<PathBuf> = std::fs::read_dir(&dir)
                    .with_context(|| format!("listing {}", dir.display()))?
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .collect();
                entries.sort();
                for e in entries {
                    if e.is_dir() {
                        stack.push(e);
                    } else if SourceKind::of(&e).is_some() {
                        out.push(e);
                    }
                }
            }
        } else if p.is_file() {
            if SourceKind::of(p).is_none() {
                bail!("{}: not an OpenSky file (expected .csv.tar, .csv.gz, .csv or .json)", p.display());
            }
            out.push(p.clone());
        } else {
            bail!("{}: no such file or folder", p.display());
        }
    }
    out.sort();
    out.dedup();
    Ok(out)
}

/// Reads one source, handing each good row to `on_row`. Returns the rejects.
pub fn read_source(path: &Path, on_row: &mut dyn FnMut(StateRow)) -> Result<Vec<Reject>> {
    let kind = SourceKind::of(path).ok_or_else(|| anyhow!("unknown file type"))?;
    let file = File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let mut rejects = Vec::new();
    match kind {
        SourceKind::Csv => read_csv(BufReader::with_capacity(1 << 16, file), &name, on_row, &mut rejects)?,
        SourceKind::CsvGz => {
            let gz = MultiGzDecoder::new(BufReader::with_capacity(1 << 16, file));
            read_csv(BufReader::with_capacity(1 << 16, gz), &name, on_row, &mut rejects)?
        }
        SourceKind::CsvTar => read_tar(file, on_row, &mut rejects)?,
        SourceKind::ApiJson => {
            let mut bytes = Vec::new();
            BufReader::new(file).read_to_end(&mut bytes)?;
            read_api_json(&bytes, &name, on_row, &mut rejects)?
        }
    }
    Ok(rejects)
}

fn read_tar(file: File, on_row: &mut dyn FnMut(StateRow), rejects: &mut Vec<Reject>) -> Result<()> {
    let mut archive = tar::Archive::new(BufReader::with_capacity(1 << 16, file));
    let mut csv_members = 0usize;
    for entry in archive.entries().context("reading tar")? {
        let entry = entry.context("reading tar header (truncated or not a tar?)")?;
        let path = entry.path().context("tar member name")?.into_owned();
        let member = path.to_string_lossy().into_owned();
        // We never extract to disk, but a member escaping its folder means the archive is not an OpenSky dump.
        if path.components().any(|c| matches!(c, Component::ParentDir | Component::RootDir | Component::Prefix(_))) {
            bail!("tar member {member:?} has an unsafe path");
        }
        if !entry.header().entry_type().is_file() {
            continue;
        }
        let lower = member.to_ascii_lowercase();
        if lower.ends_with(".csv.gz") {
            let gz = MultiGzDecoder::new(entry);
            read_csv(BufReader::with_capacity(1 << 16, gz), &member, on_row, rejects)
                .with_context(|| format!("tar member {member:?}"))?;
            csv_members += 1;
        } else if lower.ends_with(".csv") {
            read_csv(BufReader::with_capacity(1 << 16, entry), &member, on_row, rejects)
                .with_context(|| format!("tar member {member:?}"))?;
            csv_members += 1;
        }
    }
    if csv_members == 0 {
        bail!("tar holds no .csv.gz or .csv member");
    }
    Ok(())
}

/// Column positions found by header name.
#[derive(Default)]
struct Columns {
    time: usize,
    icao24: usize,
    lat: Option<usize>,
    lon: Option<usize>,
    velocity: Option<usize>,
    heading: Option<usize>,
    vertrate: Option<usize>,
    callsign: Option<usize>,
    onground: Option<usize>,
    alert: Option<usize>,
    spi: Option<usize>,
    squawk: Option<usize>,
    baroaltitude: Option<usize>,
    geoaltitude: Option<usize>,
    lastposupdate: Option<usize>,
    lastcontact: Option<usize>,
}

impl Columns {
    fn from_header(header: &csv::ByteRecord) -> Result<Self> {
        let find = |names: &[&str]| {
            header.iter().position(|h| {
                let h = String::from_utf8_lossy(h);
                let h = h.trim().trim_start_matches('\u{feff}').to_ascii_lowercase();
                names.iter().any(|n| *n == h)
            })
        };
        let time = find(&["time", "timestamp"]).ok_or_else(|| anyhow!("header lacks column \"time\""))?;
        let icao24 = find(&["icao24"]).ok_or_else(|| anyhow!("header lacks column \"icao24\""))?;
        Ok(Self {
            time,
            icao24,
            lat: find(&["lat", "latitude"]),
            lon: find(&["lon", "longitude"]),
            velocity: find(&["velocity", "groundspeed"]),
            heading: find(&["heading", "true_track", "track"]),
            vertrate: find(&["vertrate", "vertical_rate"]),
            callsign: find(&["callsign"]),
            onground: find(&["onground", "on_ground"]),
            alert: find(&["alert"]),
            spi: find(&["spi"]),
            squawk: find(&["squawk"]),
            baroaltitude: find(&["baroaltitude", "baro_altitude"]),
            geoaltitude: find(&["geoaltitude", "geo_altitude"]),
            lastposupdate: find(&["lastposupdate", "time_position"]),
            lastcontact: find(&["lastcontact", "last_contact"]),
        })
    }
}

/// A record whose bytes were checked as UTF-8 once, so fields are sliced, not re-validated.
struct Fields<'a> {
    text: &'a str,
    rec: &'a csv::ByteRecord,
}

impl<'a> Fields<'a> {
    fn new(rec: &'a csv::ByteRecord) -> Result<Self, String> {
        let text = std::str::from_utf8(rec.as_slice()).map_err(|e| format!("not UTF-8 at byte {}", e.valid_up_to()))?;
        Ok(Self { text, rec })
    }
    fn get(&self, idx: Option<usize>) -> &'a str {
        match idx.and_then(|i| self.rec.range(i)) {
            Some(r) => self.text[r].trim(),
            None => "",
        }
    }
}

fn field<'a>(rec: &Fields<'a>, idx: Option<usize>, _name: &str) -> Result<&'a str, String> {
    Ok(rec.get(idx))
}

fn parse_f64(s: &str, name: &str) -> Result<f64, String> {
    if s.is_empty() {
        return Ok(f64::NAN);
    }
    s.parse::<f64>().map_err(|_| format!("field {name}: invalid number {s:?}"))
}

fn parse_bool(s: &str, name: &str) -> Result<Option<bool>, String> {
    if s.is_empty() {
        return Ok(None);
    }
    if s.eq_ignore_ascii_case("true") || s == "1" {
        Ok(Some(true))
    } else if s.eq_ignore_ascii_case("false") || s == "0" {
        Ok(Some(false))
    } else {
        Err(format!("field {name}: invalid boolean {s:?}"))
    }
}

fn parse_short(s: &str, name: &str) -> Result<Option<ShortStr>, String> {
    if s.is_empty() {
        return Ok(None);
    }
    ShortStr::new(s).map(Some).ok_or_else(|| format!("field {name}: longer than 8 characters: {s:?}"))
}

pub fn parse_time(s: &str) -> Result<i64, String> {
    if let Ok(t) = s.parse::<i64>() {
        return Ok(t);
    }
    match s.parse::<f64>() {
        Ok(f) if f.is_finite() && f.abs() < 1e12 => Ok(f.floor() as i64),
        _ => Err(format!("field time: invalid time {s:?}")),
    }
}

fn parse_csv_row(rec: &csv::ByteRecord, c: &Columns) -> Result<StateRow, String> {
    let rec = &Fields::new(rec)?;
    let time_s = field(rec, Some(c.time), "time")?;
    if time_s.is_empty() {
        return Err("field time: empty".into());
    }
    let time = parse_time(time_s)?;
    let icao_s = field(rec, Some(c.icao24), "icao24")?;
    let icao24 = parse_icao(icao_s).ok_or_else(|| format!("field icao24: not a 24-bit hex address: {icao_s:?}"))?;
    let mut r = StateRow::new(time, icao24);
    r.lat = parse_f64(field(rec, c.lat, "lat")?, "lat")?;
    r.lon = parse_f64(field(rec, c.lon, "lon")?, "lon")?;
    r.velocity = parse_f64(field(rec, c.velocity, "velocity")?, "velocity")?;
    r.heading = parse_f64(field(rec, c.heading, "heading")?, "heading")?;
    r.vertrate = parse_f64(field(rec, c.vertrate, "vertrate")?, "vertrate")?;
    r.callsign = parse_short(field(rec, c.callsign, "callsign")?, "callsign")?;
    r.onground = parse_bool(field(rec, c.onground, "onground")?, "onground")?;
    r.alert = parse_bool(field(rec, c.alert, "alert")?, "alert")?;
    r.spi = parse_bool(field(rec, c.spi, "spi")?, "spi")?;
    r.squawk = parse_short(field(rec, c.squawk, "squawk")?, "squawk")?;
    r.baroaltitude = parse_f64(field(rec, c.baroaltitude, "baroaltitude")?, "baroaltitude")?;
    r.geoaltitude = parse_f64(field(rec, c.geoaltitude, "geoaltitude")?, "geoaltitude")?;
    r.lastposupdate = parse_f64(field(rec, c.lastposupdate, "lastposupdate")?, "lastposupdate")?;
    r.lastcontact = parse_f64(field(rec, c.lastcontact, "lastcontact")?, "lastcontact")?;
    Ok(r)
}

fn raw_text(rec: &csv::ByteRecord) -> String {
    let parts: Vec<String> = rec.iter().map(|f| String::from_utf8_lossy(f).into_owned()).collect();
    let mut s = parts.join(",");
    s.truncate(s.char_indices().nth(500).map(|(i, _)| i).unwrap_or(s.len()));
    s
}

fn read_csv<R: Read>(reader: R, member: &str, on_row: &mut dyn FnMut(StateRow), rejects: &mut Vec<Reject>) -> Result<()> {
    let mut rdr = csv::ReaderBuilder::new().has_headers(true).flexible(true).from_reader(reader);
    let header = rdr.byte_headers().context("reading CSV header")?.clone();
    let cols = Columns::from_header(&header)?;
    let width = header.len();
    let mut rec = csv::ByteRecord::new();
    loop {
        match rdr.read_byte_record(&mut rec) {
            Ok(true) => {}
            Ok(false) => break,
            // Unequal lengths cannot happen with `flexible`; what is left is I/O (a broken gzip stream).
            Err(e) => return Err(anyhow!(e).context("reading CSV")),
        }
        let line = rec.position().map(|p| p.line()).unwrap_or(0);
        if rec.len() != width {
            rejects.push(Reject {
                member: member.to_string(),
                line,
                reason: format!("expected {width} fields, found {}", rec.len()),
                raw: raw_text(&rec),
            });
            continue;
        }
        match parse_csv_row(&rec, &cols) {
            Ok(r) => on_row(r),
            Err(reason) => rejects.push(Reject { member: member.to_string(), line, reason, raw: raw_text(&rec) }),
        }
    }
    Ok(())
}

/// Parses one REST `/api/states/all` response body.
pub fn read_api_json(bytes: &[u8], member: &str, on_row: &mut dyn FnMut(StateRow), rejects: &mut Vec<Reject>) -> Result<()> {
    use serde_json::Value;
    let v: Value = serde_json::from_slice(bytes).context("not valid JSON (truncated response?)")?;
    let time = v.get("time").and_then(Value::as_i64).ok_or_else(|| anyhow!("snapshot lacks an integer \"time\""))?;
    let states = match v.get("states") {
        None => bail!("snapshot lacks \"states\""),
        Some(Value::Null) => return Ok(()),
        Some(Value::Array(a)) => a,
        Some(_) => bail!("\"states\" is not an array"),
    };
    for (i, s) in states.iter().enumerate() {
        match parse_api_state(time, s) {
            Ok(r) => on_row(r),
            Err(reason) => {
                let mut raw = s.to_string();
                raw.truncate(raw.char_indices().nth(500).map(|(i, _)| i).unwrap_or(raw.len()));
                rejects.push(Reject { member: member.to_string(), line: i as u64 + 1, reason, raw })
            }
        }
    }
    Ok(())
}

fn parse_api_state(time: i64, s: &serde_json::Value) -> Result<StateRow, String> {
    use serde_json::Value;
    let a = s.as_array().ok_or("state is not an array")?;
    if a.len() < 17 {
        return Err(format!("expected 17 or 18 fields, found {}", a.len()));
    }
    let num = |i: usize, name: &str| -> Result<f64, String> {
        match &a[i] {
            Value::Null => Ok(f64::NAN),
            Value::Number(n) => n.as_f64().ok_or_else(|| format!("field {name}: not a number")),
            other => Err(format!("field {name}: expected a number, found {other}")),
        }
    };
    let boolean = |i: usize, name: &str| -> Result<Option<bool>, String> {
        match &a[i] {
            Value::Null => Ok(None),
            Value::Bool(b) => Ok(Some(*b)),
            other => Err(format!("field {name}: expected a boolean, found {other}")),
        }
    };
    let text = |i: usize, name: &str| -> Result<Option<ShortStr>, String> {
        match &a[i] {
            Value::Null => Ok(None),
            Value::String(s) => parse_short(s.trim(), name),
            other => Err(format!("field {name}: expected a string, found {other}")),
        }
    };
    let icao_s = a[0].as_str().ok_or("field icao24: not a string")?;
    let icao24 = parse_icao(icao_s).ok_or_else(|| format!("field icao24: not a 24-bit hex address: {icao_s:?}"))?;
    let mut r = StateRow::new(time, icao24);
    r.callsign = text(1, "callsign")?;
    r.lastposupdate = num(3, "time_position")?;
    r.lastcontact = num(4, "last_contact")?;
    r.lon = num(5, "longitude")?;
    r.lat = num(6, "latitude")?;
    r.baroaltitude = num(7, "baro_altitude")?;
    r.onground = boolean(8, "on_ground")?;
    r.velocity = num(9, "velocity")?;
    r.heading = num(10, "true_track")?;
    r.vertrate = num(11, "vertical_rate")?;
    r.geoaltitude = num(13, "geo_altitude")?;
    r.squawk = text(14, "squawk")?;
    r.spi = boolean(15, "spi")?;
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> (Vec<StateRow>, Vec<Reject>) {
        let mut rows = Vec::new();
        let mut rejects = Vec::new();
        read_csv(text.as_bytes(), "t.csv", &mut |r| rows.push(r), &mut rejects).unwrap();
        (rows, rejects)
    }

    // Two real savan rows, with the columns reordered and OpenSky's extra `serials`/`hour` columns added.
    const REAL: &str = "hour,icao24,time,lat,lon,velocity,heading,vertrate,callsign,onground,alert,spi,squawk,baroaltitude,geoaltitude,lastposupdate,lastcontact,serials\n\
        1647421200,39B415,1647421385,43.21407,6.774968,84.369,100.555,7.8029,SAVAN17 ,FALSE,,,4720,3535.68,3733.8,1647421383.84,1647421385.0,\"[1,2]\"\n\
        1647421200,39b415,1647421386,43.213852,6.77652,84.369,100.211,7.8029,  SAVAN17,true,,,4720,3535.68,,1647421385.372,1647421386.0,\n";

    #[test]
    fn columns_by_name_booleans_any_case_empty_is_null_callsign_trimmed() {
        let (rows, rejects) = parse(REAL);
        assert!(rejects.is_empty(), "{rejects:?}");
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].icao24, 0x39b415, "upper-case hex accepted");
        assert_eq!(rows[0].time, 1647421385);
        assert_eq!(rows[0].lat, 43.21407);
        assert_eq!(rows[0].callsign.unwrap().as_str(), "SAVAN17");
        assert_eq!(rows[1].callsign.unwrap().as_str(), "SAVAN17");
        assert_eq!(rows[0].onground, Some(false));
        assert_eq!(rows[1].onground, Some(true));
        assert_eq!(rows[0].alert, None);
        assert!(rows[1].geoaltitude.is_nan(), "empty field is null");
        assert_eq!(rows[0].squawk.unwrap().as_str(), "4720");
    }

    #[test]
    fn malformed_rows_are_rejected_with_line_and_reason() {
        let text = "time,icao24,lat,lon,velocity,heading,vertrate,callsign,onground,alert,spi,squawk,baroaltitude,geoaltitude,lastposupdate,lastcontact\n\
            1647421385,39b415,43.21407,6.774968,84.369,100.555,7.8029,SAVAN17 ,False,,,4720,3535.68,3733.8,1647421383.84,1647421385.0\n\
            1647421387,39b415,abc,6.77,,,,,,,,,,,,\n\
            1647421388,zzzzzz,43.2,6.77,,,,,,,,,,,,\n\
            1647421389,39b415,43.2\n\
            1647421390,39b415,43.2,6.7,,,,,maybe,,,,,,,\n";
        let (rows, rejects) = parse(text);
        assert_eq!(rows.len(), 1, "the good row survives");
        let got: Vec<(u64, &str)> = rejects.iter().map(|r| (r.line, r.reason.as_str())).collect();
        assert_eq!(got.len(), 4, "{got:?}");
        assert_eq!(got.iter().map(|g| g.0).collect::<Vec<_>>(), vec![3, 4, 5, 6]);
        assert!(got[0].1.contains("field lat") && got[0].1.contains("abc"), "{got:?}");
        assert!(got[1].1.contains("icao24"), "{got:?}");
        assert!(got[2].1.contains("expected 16 fields, found 3"), "{got:?}");
        assert!(got[3].1.contains("onground"), "{got:?}");
        assert!(rejects[0].raw.starts_with("1647421387,39b415,abc"));
    }

    #[test]
    fn header_without_time_is_an_error() {
        let mut rows = Vec::new();
        let err = read_csv("icao24,lat\n39b415,1\n".as_bytes(), "x", &mut |r| rows.push(r), &mut Vec::new()).unwrap_err();
        assert!(format!("{err:#}").contains("\"time\""), "{err:#}");
    }

    #[test]
    fn api_snapshot_positional_fields() {
        let body = br#"{"time": 1633608601, "states": [["0a0047", "DAH1000 ", null, 1633608600, 1633608601, 3.73, 48.47, 4000.5, false, 158.4, 321.4, -6.5, null, 4100.0, "1010", false, 0], ["bad"]]}"#;
        let mut rows = Vec::new();
        let mut rejects = Vec::new();
        read_api_json(body, "s.json", &mut |r| rows.push(r), &mut rejects).unwrap();
        assert_eq!(rows.len(), 1);
        let r = &rows[0];
        assert_eq!((r.time, r.lon, r.lat, r.baroaltitude, r.geoaltitude), (1633608601, 3.73, 48.47, 4000.5, 4100.0));
        assert_eq!((r.lastposupdate, r.lastcontact), (1633608600.0, 1633608601.0));
        assert_eq!(r.callsign.unwrap().as_str(), "DAH1000");
        assert_eq!(rejects.len(), 1);
        assert_eq!(rejects[0].line, 2);
        assert!(read_api_json(&body[..60], "s.json", &mut |_| {}, &mut Vec::new()).is_err(), "truncated JSON is a file error");
        let mut n = 0;
        read_api_json(br#"{"time": 5, "states": null}"#, "e.json", &mut |_| n += 1, &mut Vec::new()).unwrap();
        assert_eq!(n, 0);
    }
}
