//! A cycle as a GeoJSON FeatureCollection (RFC 7946; lon, lat, altitude in metres), with the
//! cycle's own facts as a foreign member `cycle`.
//!
//! Features, each with a `kind` property: `aircraft` (a Point: the last cleaned position of every
//! aircraft tracked), and for each aircraft forecast `track` (its history on the grid), `mean`
//! (the samples' mean path, with every step's 50/80/95 % bands as a property), `band_80` (a
//! Polygon: the central 80 % of the samples across the mean path) and `samples` (the fan, a
//! MultiLineString from the last history point); `conflict` (a LineString between two aircraft,
//! with the probability of a loss of separation and when).

use std::io::Write;

use rayon::prelude::*;
use serde_json::{json, Value};

use super::live::{AircraftForecast, Cycle};
use crate::domains::forecast::metrics::FT_PER_M;
use crate::domains::forecast::models::Pos;
use crate::opensky::record::icao_hex;

/// A number rounded to `d` decimals (null when not finite): the text is what a page loads, and
/// 5 decimals of a degree are ~1 m.
fn num(b: &mut Vec<u8>, v: f64, d: i32) {
    if v.is_finite() {
        let f = 10f64.powi(d);
        let _ = write!(b, "{}", (v * f).round() / f);
    } else {
        b.extend_from_slice(b"null");
    }
}

/// A position as [lon, lat, altitude in m] (1 m).
fn coord(b: &mut Vec<u8>, p: &Pos) {
    b.push(b'[');
    num(b, p[0], 5);
    b.push(b',');
    num(b, p[1], 5);
    b.push(b',');
    num(b, p[2], 0);
    b.push(b']');
}

fn line(b: &mut Vec<u8>, points: impl Iterator<Item = Pos>) {
    b.push(b'[');
    for (i, p) in points.enumerate() {
        if i > 0 {
            b.push(b',');
        }
        coord(b, &p);
    }
    b.push(b']');
}

fn string(b: &mut Vec<u8>, s: Option<&str>) {
    let _ = serde_json::to_writer(&mut *b, &s);
}

/// `{"type":"Feature","geometry":{"type":<geometry>,"coordinates":` … the caller writes the
/// coordinates, then [`props`].
fn open(b: &mut Vec<u8>, geometry: &str) {
    let _ = write!(b, r#"{{"type":"Feature","geometry":{{"type":"{geometry}","coordinates":"#);
}

/// Closes the geometry and writes the properties a forecast's features share, `extra` after them.
fn props(b: &mut Vec<u8>, kind: &str, f: &AircraftForecast, extra: &dyn Fn(&mut Vec<u8>)) {
    let _ = write!(b, r#"}},"properties":{{"kind":"{kind}","icao24":"{}","callsign":"#, icao_hex(f.ready.icao24));
    string(b, f.ready.callsign.as_deref());
    let _ = write!(b, r#","issue_time":{}"#, f.ready.issue_time);
    extra(b);
    b.extend_from_slice(b"}},");
}

/// A step's mean and bands, as `pipeline predict` names them, rounded like the coordinates.
fn step(b: &mut Vec<u8>, s: &crate::domains::forecast::predict::Step) {
    let _ = write!(b, r#"{{"offset_s":{},"lon":"#, s.offset_s);
    num(b, s.lon, 5);
    b.extend_from_slice(br#","lat":"#);
    num(b, s.lat, 5);
    b.extend_from_slice(br#","alt_m":"#);
    num(b, s.alt_m, 0);
    for (name, band) in [("band_50", &s.band_50), ("band_80", &s.band_80), ("band_95", &s.band_95)] {
        let _ = write!(b, r#","{name}":{{"lon":["#);
        num(b, band.lon[0], 5);
        b.push(b',');
        num(b, band.lon[1], 5);
        b.extend_from_slice(br#"],"lat":["#);
        num(b, band.lat[0], 5);
        b.push(b',');
        num(b, band.lat[1], 5);
        b.extend_from_slice(br#"],"alt_m":["#);
        num(b, band.alt_m[0], 0);
        b.push(b',');
        num(b, band.alt_m[1], 0);
        b.extend_from_slice(b"]}");
    }
    b.push(b'}');
}

/// One forecast's features: (track, mean, band_80) and its samples, each ending in a comma.
fn forecast_features(f: &AircraftForecast) -> (Vec<u8>, Vec<u8>) {
    let last = *f.ready.history.last().expect("a full history");
    let mut b = Vec::with_capacity(16 * 1024);
    open(&mut b, "LineString");
    line(&mut b, f.ready.history.iter().copied());
    props(&mut b, "track", f, &|_| {});
    open(&mut b, "LineString");
    line(&mut b, std::iter::once(last).chain(f.steps.iter().map(|s| [s.lon, s.lat, s.alt_m])));
    props(&mut b, "mean", f, &|b| {
        let _ = write!(b, r#","plausible":{},"implausible_share":"#, f.plausible());
        num(b, f.implausible_share, 4);
        b.extend_from_slice(br#","steps":["#);
        for (j, s) in f.steps.iter().enumerate() {
            if j > 0 {
                b.push(b',');
            }
            step(b, s);
        }
        b.push(b']');
    });
    open(&mut b, "Polygon");
    b.push(b'[');
    line(&mut b, band_ring(f, 0.8).into_iter());
    b.push(b']');
    props(&mut b, "band_80", f, &|_| {});
    let mut s = Vec::with_capacity(24 * 1024);
    open(&mut s, "MultiLineString");
    s.push(b'[');
    for (i, traj) in f.samples.iter().enumerate() {
        if i > 0 {
            s.push(b',');
        }
        line(&mut s, std::iter::once(last).chain(traj.iter().copied()));
    }
    s.push(b']');
    props(&mut s, "samples", f, &|_| {});
    (b, s)
}

/// The central `level` of the samples across the mean path, as a closed ring: at each step the
/// samples' offsets perpendicular to the mean path's direction there (metres on a local plane),
/// their quantiles giving the band's two edges.
pub fn band_ring(f: &AircraftForecast, level: f64) -> Vec<Pos> {
    let last = *f.ready.history.last().expect("a full history");
    let coslat = last[1].to_radians().cos().max(0.01);
    let mean: Vec<Pos> = f.steps.iter().map(|s| [s.lon, s.lat, s.alt_m]).collect();
    let (mut left, mut right) = (Vec::new(), Vec::new());
    for (j, m) in mean.iter().enumerate() {
        let prev = if j == 0 { last } else { mean[j - 1] };
        let (dx, dy) = ((m[0] - prev[0]) * coslat, m[1] - prev[1]);
        let norm = dx.hypot(dy);
        // A mean that stands still has no direction: use the cross-track of the step before.
        let (nx, ny) = if norm > 1e-12 { (-dy / norm, dx / norm) } else { (0.0, 1.0) };
        let mut off: Vec<f64> = f.samples.iter().map(|s| (s[j][0] - m[0]) * coslat * nx + (s[j][1] - m[1]) * ny).collect();
        off.sort_by(f64::total_cmp);
        let q = |p: f64| crate::engine::metrics::ensemble_quantile_sorted(&off, p);
        let at = |o: f64| [m[0] + o * nx / coslat, m[1] + o * ny, m[2]];
        left.push(at(q((1.0 + level) / 2.0)));
        right.push(at(q((1.0 - level) / 2.0)));
    }
    let mut ring = vec![last];
    ring.extend(left);
    ring.extend(right.into_iter().rev());
    ring.push(last);
    ring
}

/// The cycle's FeatureCollection as JSON text: (with the sample fans, without). Each aircraft's
/// features are written in parallel, straight to text (no JSON tree: it is most of a cycle's
/// cost with a thousand aircraft).
pub fn feature_collections(cy: &Cycle, meta: &Value) -> (Vec<u8>, Vec<u8>) {
    let forecast_of: std::collections::HashMap<u32, &AircraftForecast> = cy.forecasts.iter().map(|f| (f.ready.icao24, f)).collect();
    let points: Vec<u8> = cy
        .positions
        .par_iter()
        .map(|p| {
            let f = forecast_of.get(&p.icao24);
            let mut b = Vec::with_capacity(400);
            open(&mut b, "Point");
            coord(&mut b, &[p.lon, p.lat, p.alt_m]);
            let _ = write!(b, r#"}},"properties":{{"kind":"aircraft","icao24":"{}","callsign":"#, icao_hex(p.icao24));
            string(&mut b, p.callsign.map(|c| c.as_str().trim().to_string()).as_deref());
            let _ = write!(b, r#","time":{},"alt_ft":"#, p.time);
            num(&mut b, p.alt_m * FT_PER_M, 0);
            for (k, v, d) in [("speed_ms", p.velocity, 1), ("track_deg", p.heading, 1), ("vertrate_ms", p.vertrate, 1)] {
                let _ = write!(b, r#","{k}":"#);
                num(&mut b, v, d);
            }
            match f {
                Some(f) => {
                    let _ = write!(
                        b,
                        r#","forecast":true,"issue_time":{},"plausible":{},"implausible_share":"#,
                        f.ready.issue_time,
                        f.plausible()
                    );
                    num(&mut b, f.implausible_share, 4);
                }
                None => b.extend_from_slice(br#","forecast":false,"issue_time":null,"plausible":null,"implausible_share":null"#),
            }
            b.extend_from_slice(b"}},");
            b
        })
        .flatten_iter()
        .collect();
    let parts: Vec<(Vec<u8>, Vec<u8>)> = cy.forecasts.par_iter().map(forecast_features).collect();
    let mut conflicts = Vec::new();
    for k in &cy.conflicts {
        let (a, b) = (&cy.forecasts[k.a], &cy.forecasts[k.b]);
        let v = json!({
            "type": "Feature",
            "geometry": {"type": "LineString", "coordinates": [a.ready.history.last().unwrap(), b.ready.history.last().unwrap()]},
            "properties": {
                "kind": "conflict",
                "a": icao_hex(a.ready.icao24), "b": icao_hex(b.ready.icao24),
                "a_callsign": a.ready.callsign, "b_callsign": b.ready.callsign,
                "probability": k.probability, "first_s": k.first_s, "median_s": k.median_s,
            },
        });
        let _ = serde_json::to_writer(&mut conflicts, &v);
        conflicts.push(b',');
    }
    let mut cycle = meta.clone();
    cycle["time"] = json!(cy.time);
    cycle["time_utc"] = json!(chrono::DateTime::from_timestamp(cy.time, 0).map(|t| t.format("%Y-%m-%dT%H:%M:%SZ").to_string()));
    cycle["seconds"] = json!(cy.seconds);
    cycle["seed"] = json!(cy.seed.to_string());
    cycle["aircraft_tracked"] = json!(cy.aircraft_tracked);
    cycle["aircraft_forecast"] = json!(cy.forecasts.len());
    cycle["conflicts"] = json!(cy.conflicts.len());
    let assemble = |fans: bool| {
        let mut b =
            Vec::with_capacity(points.len() + parts.iter().map(|(c, s)| c.len() + if fans { s.len() } else { 0 }).sum::<usize>() + 4096);
        b.extend_from_slice(br#"{"type":"FeatureCollection","cycle":"#);
        let _ = serde_json::to_writer(&mut b, &cycle);
        b.extend_from_slice(br#","features":["#);
        b.extend_from_slice(&points);
        for (core, samples) in &parts {
            b.extend_from_slice(core);
            if fans {
                b.extend_from_slice(samples);
            }
        }
        b.extend_from_slice(&conflicts);
        if b.last() == Some(&b',') {
            b.pop();
        }
        b.extend_from_slice(b"]}");
        b
    };
    (assemble(true), assemble(false))
}
