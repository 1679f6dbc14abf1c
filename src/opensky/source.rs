//! Readers for OpenSky's published formats: hourly `states_*.csv.tar` dumps (a tar holding a
//! gzip CSV), bare `*.csv.gz` / `*.csv`, and REST `/api/states/all` JSON snapshots.
//! Rows stream out through a callback; malformed rows are returned as [`Reject`]s with the reason,
//! while a file that is not what it claims (bad gzip, truncated tar, unsafe member) fails whole.

use std::fs::File;
use std::io::{BufRead, BufReader, Read};
use std::ops::Range;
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

/// Expands files and folders (recursively, sorted) into ingestible sources. Each folder is
/// listed once however it is reached (a symlink cycle ends there), and only regular files are
/// taken: a named pipe or a device would block the reader, so it is named in a warning.
pub fn collect_sources(paths: &[PathBuf]) -> Result<Sources> {
    let mut out = Vec::new();
    let mut skipped = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for p in &expand_patterns(paths)? {
        let md = std::fs::metadata(p).with_context(|| format!("{}: no such file or folder", p.display()))?;
        if md.is_dir() {
            let mut stack = vec![p.clone()];
            while let Some(dir) = stack.pop() {
                let canon = std::fs::canonicalize(&dir).with_context(|| format!("resolving {}", dir.display()))?;
                if !seen.insert(canon) {
                    continue;
                }
                let mut entries: Vec<PathBuf> = std::fs::read_dir(&dir)
                    .with_context(|| format!("listing {}", dir.display()))?
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .collect();
                entries.sort();
                for e in entries {
                    match std::fs::metadata(&e) {
                        Ok(m) if m.is_dir() => stack.push(e),
                        Ok(m) if m.is_file() && SourceKind::of(&e).is_some() => out.push(e),
                        Ok(m) if !m.is_file() && SourceKind::of(&e).is_some() => {
                            skipped.push((e.display().to_string(), "not a regular file (a named pipe or device)".to_string()))
                        }
                        Ok(_) => {}
                        Err(err) if SourceKind::of(&e).is_some() => skipped.push((e.display().to_string(), err.to_string())),
                        Err(_) => {}
                    }
                }
            }
        } else if md.is_file() {
            if SourceKind::of(p).is_none() {
                bail!("{}: not an OpenSky file (expected .csv.tar, .csv.gz, .csv or .json)", p.display());
            }
            out.push(p.clone());
        } else {
            bail!("{}: not a regular file (a named pipe or device?)", p.display());
        }
    }
    out.sort();
    out.dedup();
    Ok(Sources { files: out, skipped })
}

/// The inputs found: the files to read, and those named like inputs but skipped (path, why),
/// which a caller counts as failed inputs (exit status 2).
#[derive(Debug, Default)]
pub struct Sources {
    pub files: Vec<PathBuf>,
    pub skipped: Vec<(String, String)>,
}

/// Expands glob patterns (`*`, `?`, `[…]`) among the inputs, sorted; a path that exists as
/// written is taken as is, and a pattern that matches nothing is an error naming it.
fn expand_patterns(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        let text = p.to_string_lossy();
        if p.exists() || !text.contains(['*', '?', '[']) {
            out.push(p.clone());
            continue;
        }
        let mut hits: Vec<PathBuf> =
            glob::glob(&text).with_context(|| format!("{text}: not a valid pattern"))?.filter_map(|e| e.ok()).collect();
        if hits.is_empty() {
            bail!("{text}: the pattern matches no file");
        }
        hits.sort();
        out.extend(hits);
    }
    Ok(out)
}

/// Reads one source, handing each good row to `on_row`. Returns the rejects.
pub fn read_source(path: &Path, on_row: &mut dyn FnMut(StateRow)) -> Result<Vec<Reject>> {
    let mut rejects = Vec::new();
    if SourceKind::of(path) == Some(SourceKind::ApiJson) {
        let file = File::open(path).with_context(|| format!("opening {}", path.display()))?;
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let mut bytes = Vec::new();
        BufReader::new(file).read_to_end(&mut bytes)?;
        read_api_json(&bytes, &name, on_row, &mut rejects)?;
    } else {
        // read_csv buffers its reader itself.
        for_each_csv(path, &mut |member, r| read_csv(r, member, on_row, &mut rejects))?;
    }
    Ok(rejects)
}

/// Hands every CSV of a CSV source (a plain or gzipped file, or each member of a dump's tar)
/// decompressed to `f` with its name. The reader and `pipeline bench etl`'s floor (decompress +
/// CSV parse alone) share this walk, so the floor reads exactly what ingest reads.
pub fn for_each_csv(path: &Path, f: &mut dyn FnMut(&str, &mut dyn Read) -> Result<()>) -> Result<()> {
    let kind = SourceKind::of(path).ok_or_else(|| anyhow!("unknown file type"))?;
    let mut file = File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    match kind {
        SourceKind::Csv => f(&name, &mut file),
        SourceKind::CsvGz => f(&name, &mut MultiGzDecoder::new(BufReader::with_capacity(1 << 16, file))),
        // The tar reader's errors can quote header bytes of a file that is no tar: bounded, escaped.
        SourceKind::CsvTar => for_each_tar_csv(file, f).map_err(|e| anyhow!("{}", crate::engine::util::excerpt(&format!("{e:#}"), 160))),
        SourceKind::ApiJson => bail!("{} is a REST snapshot, not a CSV", path.display()),
    }
}

fn for_each_tar_csv(file: File, f: &mut dyn FnMut(&str, &mut dyn Read) -> Result<()>) -> Result<()> {
    let mut archive = tar::Archive::new(BufReader::with_capacity(1 << 16, file));
    let mut csv_members = 0usize;
    for entry in archive.entries().context("reading tar")? {
        let mut entry = entry.context("reading tar header (truncated or not a tar?)")?;
        let path = entry.path().context("tar member name")?.into_owned();
        let member = crate::engine::util::excerpt(&path.to_string_lossy(), 60);
        // We never extract to disk, but a member escaping its folder means the archive is not an OpenSky dump.
        if path.components().any(|c| matches!(c, Component::ParentDir | Component::RootDir | Component::Prefix(_))) {
            bail!("tar member {member:?} has an unsafe path");
        }
        if !entry.header().entry_type().is_file() {
            continue;
        }
        let lower = member.to_ascii_lowercase();
        let done = if lower.ends_with(".csv.gz") {
            f(&member, &mut MultiGzDecoder::new(entry))
        } else if lower.ends_with(".csv") {
            f(&member, &mut entry)
        } else {
            continue;
        };
        done.with_context(|| format!("tar member {member:?}"))?;
        csv_members += 1;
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

/// OpenSky's state-vector columns with the other names they go by (REST field names, the
/// traffic library's). Every one is required: a file without one of them is an error, never
/// stored as nulls.
const COLUMN_NAMES: [(&str, &[&str]); 16] = [
    ("time", &["time", "timestamp"]),
    ("icao24", &["icao24"]),
    ("lat", &["lat", "latitude"]),
    ("lon", &["lon", "longitude"]),
    ("velocity", &["velocity", "groundspeed"]),
    ("heading", &["heading", "true_track", "track"]),
    ("vertrate", &["vertrate", "vertical_rate"]),
    ("callsign", &["callsign"]),
    ("onground", &["onground", "on_ground"]),
    ("alert", &["alert"]),
    ("spi", &["spi"]),
    ("squawk", &["squawk"]),
    ("baroaltitude", &["baroaltitude", "baro_altitude"]),
    ("geoaltitude", &["geoaltitude", "geo_altitude"]),
    ("lastposupdate", &["lastposupdate", "time_position"]),
    ("lastcontact", &["lastcontact", "last_contact"]),
];

/// Extra columns OpenSky's dumps carry that we do not store (no warning for them).
const KNOWN_EXTRA: [&str; 2] = ["serials", "hour"];

impl Columns {
    fn from_header(header: &csv::ByteRecord, member: &str) -> Result<Self> {
        let names: Vec<String> =
            header.iter().map(|h| String::from_utf8_lossy(h).trim().trim_start_matches('\u{feff}').to_ascii_lowercase()).collect();
        let idx: Vec<Option<usize>> =
            COLUMN_NAMES.iter().map(|(_, aliases)| names.iter().position(|h| aliases.contains(&h.as_str()))).collect();
        // Two columns for one field (`lat` twice, or `lat` and `latitude`): which one is meant
        // is not ours to guess.
        for (n, aliases) in COLUMN_NAMES {
            let at: Vec<usize> = names.iter().enumerate().filter(|(_, h)| aliases.contains(&h.as_str())).map(|(i, _)| i + 1).collect();
            if at.len() > 1 {
                bail!(
                    "{member}: header has {} columns for \"{n}\" (columns {}): keep one",
                    at.len(),
                    at.iter().map(|i| i.to_string()).collect::<Vec<_>>().join(", ")
                );
            }
        }
        let missing: Vec<String> = COLUMN_NAMES
            .iter()
            .zip(&idx)
            .filter(|(_, i)| i.is_none())
            .map(
                |((n, aliases), _)| {
                    if aliases.len() > 1 {
                        format!("\"{n}\" (or {})", aliases[1..].join(", "))
                    } else {
                        format!("\"{n}\"")
                    }
                },
            )
            .collect();
        if !missing.is_empty() {
            bail!("{member}: header lacks column {}", missing.join(", "));
        }
        let unknown: Vec<&str> = names
            .iter()
            .map(String::as_str)
            .filter(|h| !KNOWN_EXTRA.contains(h) && !COLUMN_NAMES.iter().any(|(_, a)| a.contains(h)))
            .collect();
        if !unknown.is_empty() {
            tracing::warn!(
                "{member}: ignoring unknown column(s) {}",
                unknown.iter().map(|u| format!("{:?}", crate::engine::util::excerpt(u, 40))).collect::<Vec<_>>().join(", ")
            );
        }
        Ok(Self {
            time: idx[0].unwrap_or_default(),
            icao24: idx[1].unwrap_or_default(),
            lat: idx[2],
            lon: idx[3],
            velocity: idx[4],
            heading: idx[5],
            vertrate: idx[6],
            callsign: idx[7],
            onground: idx[8],
            alert: idx[9],
            spi: idx[10],
            squawk: idx[11],
            baroaltitude: idx[12],
            geoaltitude: idx[13],
            lastposupdate: idx[14],
            lastcontact: idx[15],
        })
    }
}

/// A record whose bytes were checked as UTF-8 once, so fields are sliced, not re-validated.
struct Fields<'a> {
    text: &'a str,
    ranges: &'a [Range<usize>],
}

impl<'a> Fields<'a> {
    fn new(text: &'a [u8], ranges: &'a [Range<usize>]) -> Result<Self, String> {
        let text = std::str::from_utf8(text).map_err(|e| format!("not UTF-8 at byte {}", e.valid_up_to()))?;
        Ok(Self { text, ranges })
    }
    fn get(&self, idx: Option<usize>) -> &'a str {
        match idx.and_then(|i| self.ranges.get(i)) {
            Some(r) => crate::engine::util::trim(&self.text[r.clone()]),
            None => "",
        }
    }
}

fn parse_f64(s: &str, name: &str) -> Result<f64, String> {
    if s.is_empty() {
        return Ok(f64::NAN);
    }
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        // "inf", "nan" and overflows such as 1e400 parse, but are no measurement.
        Ok(_) => Err(format!("field {name}: not a finite number: {:?}", crate::engine::util::excerpt(s, 40))),
        Err(_) => Err(format!("field {name}: invalid number {:?}", crate::engine::util::excerpt(s, 40))),
    }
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

/// 2000-01-01T00:00:00Z: ADS-B state vectors before it are not real (OpenSky starts in 2013).
pub const EARLIEST_TIME: i64 = 946_684_800;

/// A state's time: whole Unix seconds (a float form such as `1.6e9` is accepted when whole)
/// from 2000 up to `latest` ([`latest_time`], taken once per file: the clock read showed in
/// profiles); anything else is a reject, never cut or stored.
pub fn parse_time(s: &str, latest: i64) -> Result<i64, String> {
    let t = match s.parse::<i64>() {
        Ok(t) => t,
        Err(_) => match s.parse::<f64>() {
            Ok(f) if f.is_finite() && f.fract() == 0.0 && f.abs() < 1e12 => f as i64,
            Ok(f) if f.is_finite() && f.abs() < 1e12 => {
                return Err(format!("field time: not whole seconds: {:?}", crate::engine::util::excerpt(s, 40)))
            }
            _ => return Err(format!("field time: invalid time {:?}", crate::engine::util::excerpt(s, 40))),
        },
    };
    check_time(t, latest)
}

/// The latest time a state may carry: a day after now.
pub fn latest_time() -> i64 {
    chrono::Utc::now().timestamp() + 86_400
}

/// `t` (Unix seconds) when it lies between 2000 and `latest`.
pub fn check_time(t: i64, latest: i64) -> Result<i64, String> {
    if t < EARLIEST_TIME {
        Err(format!("field time: {t} is before 2000"))
    } else if t > latest {
        Err(format!("field time: {t} is in the future"))
    } else {
        Ok(t)
    }
}

fn parse_csv_row(rec: &Fields, c: &Columns, latest: i64) -> Result<StateRow, String> {
    let time_s = rec.get(Some(c.time));
    if time_s.is_empty() {
        return Err("field time: empty".into());
    }
    let time = parse_time(time_s, latest)?;
    let icao_s = rec.get(Some(c.icao24));
    let icao24 = parse_icao(icao_s).ok_or_else(|| format!("field icao24: not a 24-bit hex address: {icao_s:?}"))?;
    let mut r = StateRow::new(time, icao24);
    r.lat = parse_f64(rec.get(c.lat), "lat")?;
    r.lon = parse_f64(rec.get(c.lon), "lon")?;
    r.velocity = parse_f64(rec.get(c.velocity), "velocity")?;
    r.heading = parse_f64(rec.get(c.heading), "heading")?;
    r.vertrate = parse_f64(rec.get(c.vertrate), "vertrate")?;
    r.callsign = parse_short(rec.get(c.callsign), "callsign")?;
    r.onground = parse_bool(rec.get(c.onground), "onground")?;
    r.alert = parse_bool(rec.get(c.alert), "alert")?;
    r.spi = parse_bool(rec.get(c.spi), "spi")?;
    r.squawk = parse_short(rec.get(c.squawk), "squawk")?;
    r.baroaltitude = parse_f64(rec.get(c.baroaltitude), "baroaltitude")?;
    r.geoaltitude = parse_f64(rec.get(c.geoaltitude), "geoaltitude")?;
    r.lastposupdate = parse_f64(rec.get(c.lastposupdate), "lastposupdate")?;
    r.lastcontact = parse_f64(rec.get(c.lastcontact), "lastcontact")?;
    check_position(r)
}

/// A position is on the globe or absent: a latitude outside ±90° or a longitude outside ±180°
/// is no measurement (both readers reject it here, before the store).
fn check_position(r: StateRow) -> Result<StateRow, String> {
    for (name, v, lim) in [("lat", r.lat, 90.0), ("lon", r.lon, 180.0)] {
        if v.abs() > lim {
            let shown = if v.abs() < 1e6 { v.to_string() } else { format!("{v:e}") };
            return Err(format!("field {name}: {shown} is outside -{lim}..{lim} degrees"));
        }
    }
    Ok(r)
}

fn raw_text(line: &[u8]) -> String {
    crate::engine::util::excerpt(&String::from_utf8_lossy(line), 500)
}

/// Longest record kept (OpenSky's rows are ~200 bytes; `serials` lists can be a few KB).
pub const MAX_RECORD_BYTES: usize = 64 * 1024;

/// Splits one CSV line: returns the bytes its fields lie in and puts each field's range in
/// `ranges`. OpenSky's CSV has no quoted field that spans lines, so a record is a line: a stray
/// quote can spoil its own line only. Lines without a quote (nearly all) are cut at their commas
/// in place (copying each field into a `csv::ByteRecord` cost a tenth of ingest); the others go
/// through the csv parser into `rec`.
fn split_line<'a>(line: &'a [u8], rec: &'a mut csv::ByteRecord, ranges: &mut Vec<Range<usize>>) -> Result<&'a [u8], String> {
    ranges.clear();
    if memchr::memchr(b'"', line).is_none() {
        let mut start = 0;
        for end in memchr::memchr_iter(b',', line) {
            ranges.push(start..end);
            start = end + 1;
        }
        ranges.push(start..line.len());
        return Ok(line);
    }
    rec.clear();
    let mut rdr = csv::ReaderBuilder::new().has_headers(false).flexible(true).from_reader(line);
    match rdr.read_byte_record(rec) {
        Ok(true) if rdr.read_byte_record(&mut csv::ByteRecord::new()).map_or(true, |more| !more) => {}
        Ok(true) => return Err("unbalanced quote".into()),
        Ok(false) => {}
        Err(e) => return Err(format!("unreadable CSV: {e}")),
    }
    ranges.extend((0..rec.len()).filter_map(|i| rec.range(i)));
    Ok(rec.as_slice())
}

/// Reads one line into `buf` (without its line ending) and returns whether there was one; a
/// line over [`MAX_RECORD_BYTES`] is consumed without being kept and reported as `Err(length)`.
fn read_line<R: BufRead>(reader: &mut R, buf: &mut Vec<u8>) -> std::io::Result<Option<Result<(), usize>>> {
    buf.clear();
    let n = reader.by_ref().take(MAX_RECORD_BYTES as u64 + 1).read_until(b'\n', buf)?;
    if n == 0 {
        return Ok(None);
    }
    if buf.last() != Some(&b'\n') && buf.len() > MAX_RECORD_BYTES {
        // Too long: skip to the end of the line in bounded chunks.
        let mut total = buf.len();
        loop {
            buf.clear();
            let m = reader.by_ref().take(1 << 16).read_until(b'\n', buf)?;
            total += m;
            if m == 0 || buf.last() == Some(&b'\n') {
                break;
            }
        }
        buf.clear();
        return Ok(Some(Err(total)));
    }
    while matches!(buf.last(), Some(b'\n' | b'\r')) {
        buf.pop();
    }
    Ok(Some(Ok(())))
}

fn read_csv<R: Read>(reader: R, member: &str, on_row: &mut dyn FnMut(StateRow), rejects: &mut Vec<Reject>) -> Result<()> {
    let mut reader = BufReader::with_capacity(1 << 16, reader);
    let (mut buf, mut rec, mut ranges) = (Vec::new(), csv::ByteRecord::new(), Vec::new());
    let header = match read_line(&mut reader, &mut buf).with_context(|| format!("{member}: reading the CSV header"))? {
        None => bail!("{member}: empty file (no CSV header)"),
        Some(Err(n)) => bail!("{member}: the header line is {n} bytes long, not a CSV header"),
        Some(Ok(())) => {
            let text = split_line(&buf, &mut rec, &mut ranges).map_err(|e| anyhow!("{member}: CSV header: {e}"))?;
            csv::ByteRecord::from(ranges.iter().map(|r| &text[r.clone()]).collect::<Vec<_>>())
        }
    };
    let latest = latest_time();
    let cols = Columns::from_header(&header, member)?;
    let width = header.len();
    let mut line = 1u64;
    // I/O errors (a broken gzip stream) fail the file; everything else costs one row.
    while let Some(got) = read_line(&mut reader, &mut buf).with_context(|| format!("{member}: reading CSV line {}", line + 1))? {
        line += 1;
        let reject = |reason: String, raw: String| Reject { member: member.to_string(), line, reason, raw };
        if let Err(n) = got {
            rejects.push(reject(format!("record longer than {MAX_RECORD_BYTES} bytes ({n} bytes)"), String::new()));
            continue;
        }
        if buf.is_empty() {
            continue;
        }
        let text = match split_line(&buf, &mut rec, &mut ranges) {
            Ok(text) => text,
            Err(reason) => {
                rejects.push(reject(reason, raw_text(&buf)));
                continue;
            }
        };
        if ranges.len() != width {
            rejects.push(reject(format!("expected {width} fields, found {}", ranges.len()), raw_text(&buf)));
            continue;
        }
        match Fields::new(text, &ranges).and_then(|f| parse_csv_row(&f, &cols, latest)) {
            Ok(r) => on_row(r),
            Err(reason) => rejects.push(reject(reason, raw_text(&buf))),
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
    check_time(time, latest_time()).map_err(|e| anyhow!("snapshot {e}"))?;
    for (i, s) in states.iter().enumerate() {
        match parse_api_state(time, s) {
            Ok(r) => on_row(r),
            Err(reason) => rejects.push(Reject {
                member: member.to_string(),
                line: i as u64 + 1,
                reason,
                raw: crate::engine::util::excerpt(&s.to_string(), 500),
            }),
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
    check_position(r)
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

    const HEADER: &str = "time,icao24,lat,lon,velocity,heading,vertrate,callsign,onground,alert,spi,squawk,baroaltitude,geoaltitude,lastposupdate,lastcontact";
    const GOOD: &str =
        "1647421385,39b415,43.21407,6.774968,84.369,100.555,7.8029,SAVAN17 ,False,,,4720,3535.68,3733.8,1647421383.84,1647421385.0";

    #[test]
    fn a_missing_column_is_an_error_and_aliases_are_mapped() {
        for drop in ["lat", "baroaltitude", "lastcontact", "callsign"] {
            let header: Vec<&str> = HEADER.split(',').filter(|h| *h != drop).collect();
            let err = read_csv(format!("{}\n", header.join(",")).as_bytes(), "f.csv", &mut |_| {}, &mut Vec::new()).unwrap_err();
            assert!(format!("{err:#}").contains(&format!("lacks column \"{drop}\"")) && format!("{err:#}").contains("f.csv"), "{err:#}");
        }
        let aliased = HEADER.replace("lat,lon", "latitude,longitude").replace("heading", "true_track");
        let (rows, rejects) = parse(&format!("{aliased},extra\n{GOOD},x\n"));
        assert!(
            rejects.is_empty() && rows.len() == 1 && rows[0].lat == 43.21407 && rows[0].lon == 6.774968 && rows[0].heading == 100.555,
            "{rejects:?}"
        );
    }

    #[test]
    fn a_stray_quote_costs_its_own_row_only() {
        let mut text = format!("{HEADER}\n");
        for i in 0..10 {
            let row = GOOD.replacen("1647421385", &(1647421385 + i).to_string(), 1);
            text.push_str(&if i == 5 { format!("\"{row}") } else { row });
            text.push('\n');
        }
        let (rows, rejects) = parse(&text);
        assert_eq!(rows.len(), 9, "every good row survives: {rejects:?}");
        assert_eq!(rejects.len(), 1);
        assert_eq!(rejects[0].line, 7);
        // Quoted fields with commas (OpenSky's `serials`) still parse.
        let (rows, rejects) = parse(REAL);
        assert!(rejects.is_empty() && rows.len() == 2);
    }

    #[test]
    fn infinities_overflows_and_impossible_times_are_rejected_with_a_reason() {
        let cases = [
            (GOOD.replace("43.21407", "inf"), "field lat: not a finite number"),
            (GOOD.replace("100.555", "-inf"), "field heading: not a finite number"),
            (GOOD.replace("3535.68", "1e400"), "field baroaltitude: not a finite number"),
            (GOOD.replace("84.369", "NaN"), "field velocity: not a finite number"),
            (GOOD.replace("43.21407", "95"), "field lat: 95 is outside -90..90 degrees"),
            (GOOD.replace("6.774968", "200"), "field lon: 200 is outside -180..180 degrees"),
            (GOOD.replace("43.21407", "1e308"), "field lat: 1e308 is outside -90..90 degrees"),
            (GOOD.replacen("1647421385", "-5", 1), "before 2000"),
            (GOOD.replacen("1647421385", "32503680000", 1), "in the future"),
            (GOOD.replacen("1647421385", "1500000000.5", 1), "not whole seconds"),
        ];
        let text = format!("{HEADER}\n{}\n{GOOD}\n", cases.iter().map(|c| c.0.as_str()).collect::<Vec<_>>().join("\n"));
        let (rows, rejects) = parse(&text);
        assert_eq!(rows.len(), 1, "{rejects:?}");
        for (r, (_, want)) in rejects.iter().zip(&cases) {
            assert!(r.reason.contains(want), "{} vs {want}", r.reason);
        }
        assert_eq!(rejects.len(), cases.len());
        assert_eq!(parse_time("1.6e9", latest_time()), Ok(1_600_000_000));
    }

    #[test]
    fn an_overlong_record_is_rejected_without_being_kept_and_reading_goes_on() {
        let long = "9".repeat(3 * MAX_RECORD_BYTES);
        let (rows, rejects) = parse(&format!("{HEADER}\n{long}\n{GOOD}\n"));
        assert_eq!(rows.len(), 1);
        assert_eq!(rejects.len(), 1);
        assert!(
            rejects[0].reason.contains("record longer than") && rejects[0].raw.is_empty() && rejects[0].line == 2,
            "{:?}",
            rejects[0].reason
        );
    }

    #[test]
    fn folder_walks_end_at_symlink_cycles_and_skip_named_pipes() {
        let d = tempfile::tempdir().unwrap();
        let sub = d.path().join("a");
        std::fs::create_dir(&sub).unwrap();
        std::fs::write(sub.join("x.csv"), format!("{HEADER}\n{GOOD}\n")).unwrap();
        std::os::unix::fs::symlink(d.path(), sub.join("loop")).unwrap();
        let fifo = d.path().join("p.csv");
        assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
        let got = collect_sources(&[d.path().to_path_buf()]).unwrap();
        assert_eq!(got.files, vec![sub.join("x.csv")], "the cycle is walked once, the pipe is not opened");
        // The pipe is reported as skipped, for the caller to count (exit status 2).
        assert_eq!(got.skipped.len(), 1);
        assert!(got.skipped[0].0.ends_with("p.csv") && got.skipped[0].1.contains("named pipe"), "{:?}", got.skipped);
        let err = collect_sources(std::slice::from_ref(&fifo)).unwrap_err();
        assert!(format!("{err:#}").contains("not a regular file"), "{err:#}");
    }

    /// A file that only claims to be a dump: random bytes, and a tar whose member name is binary
    /// garbage. The message names the problem and quotes at most a short escaped excerpt.
    #[test]
    fn a_file_of_random_bytes_named_like_a_dump_gets_a_short_message() {
        use rand::{RngCore, SeedableRng};
        let dir = tempfile::tempdir().unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut noise = vec![0u8; 64 * 1024];
        rng.fill_bytes(&mut noise);
        // A header that checks out, around a name of control bytes and invalid UTF-8.
        let mut h = tar::Header::new_old();
        h.as_old_mut().name.copy_from_slice(&noise[..100]);
        h.set_size(512);
        h.set_entry_type(tar::EntryType::Regular);
        h.set_cksum();
        let mut garbage_name = h.as_bytes().to_vec();
        garbage_name.extend_from_slice(&noise[..512]);
        garbage_name.extend_from_slice(&[0u8; 1024]);
        for (name, bytes) in [("states_x.csv.tar", noise.clone()), ("states_y.csv.tar", garbage_name)] {
            let p = dir.path().join(name);
            std::fs::write(&p, bytes).unwrap();
            let err = format!("{:#}", for_each_csv(&p, &mut |_, _| Ok(())).unwrap_err());
            assert!(err.chars().count() <= 161 && !err.chars().any(|c| c.is_control()), "{name}: {} chars: {err}", err.chars().count());
        }
    }

    #[test]
    fn a_header_with_two_columns_for_one_field_is_an_error_naming_them() {
        for header in [HEADER.replace("lon,", "lat,"), HEADER.replace("time,", "time,latitude,")] {
            let err = read_csv(format!("{header}\n").as_bytes(), "two.csv", &mut |_| {}, &mut Vec::new()).unwrap_err();
            let msg = format!("{err:#}");
            assert!(msg.contains("two.csv") && msg.contains("2 columns for \"lat\""), "{msg}");
        }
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
        // Off the globe is a reject with its reason, as in a dump.
        let off = br#"{"time": 1633608601, "states": [["0a0047", "X", null, 1633608600, 1633608601, 200.0, 48.47, 4000.5, false, 158.4, 321.4, -6.5, null, 4100.0, "1010", false, 0]]}"#;
        let mut rejects = Vec::new();
        read_api_json(off, "s.json", &mut |_| n += 1, &mut rejects).unwrap();
        assert_eq!((n, rejects.len()), (0, 1));
        assert!(rejects[0].reason.contains("field lon: 200 is outside -180..180 degrees"), "{}", rejects[0].reason);
    }
}
