//! A cycle as a GeoJSON FeatureCollection (RFC 7946; lon, lat, altitude in metres), with the
//! cycle's own facts as a foreign member `cycle`.
//!
//! Features, each with a `kind` property: `aircraft` (a Point: the last cleaned position of every
//! aircraft tracked), and for each aircraft forecast `track` (its history on the grid), `mean`
//! (the samples' mean path, with every step's 50/80/95 % bands as a property), `band_80` (a
//! Polygon: the central 80 % of the samples across the mean path) and `samples` (the fan, a
//! MultiLineString from the last history point); `conflict` (a LineString between two aircraft,
//! with the probability of a loss of separation and when).

use serde_json::{json, Value};

use super::live::{AircraftForecast, Cycle};
use crate::domains::forecast::metrics::FT_PER_M;
use crate::domains::forecast::models::Pos;
use crate::opensky::record::icao_hex;

/// Rounded to ~1 m (5 decimals of a degree) and 1 m of altitude: the text is what a page loads.
fn c(p: &Pos) -> Value {
    let r = |v: f64, d: f64| (v * d).round() / d;
    json!([r(p[0], 1e5), r(p[1], 1e5), r(p[2], 1.0)])
}

fn line(points: impl Iterator<Item = Pos>) -> Value {
    Value::Array(points.map(|p| c(&p)).collect())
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

/// The cycle's FeatureCollection; `fans` false leaves out the `samples` features.
pub fn feature_collection(cy: &Cycle, meta: &Value, fans: bool) -> Value {
    let mut features = Vec::new();
    let forecast_of: std::collections::HashMap<u32, &AircraftForecast> = cy.forecasts.iter().map(|f| (f.ready.icao24, f)).collect();
    for p in &cy.positions {
        let f = forecast_of.get(&p.icao24);
        let callsign = p.callsign.map(|c| c.as_str().trim().to_string());
        features.push(json!({
            "type": "Feature",
            "geometry": {"type": "Point", "coordinates": c(&[p.lon, p.lat, p.alt_m])},
            "properties": {
                "kind": "aircraft",
                "icao24": icao_hex(p.icao24),
                "callsign": callsign,
                "time": p.time,
                "alt_ft": (p.alt_m * FT_PER_M).round(),
                "speed_ms": if p.velocity.is_finite() { Some(p.velocity) } else { None },
                "track_deg": if p.heading.is_finite() { Some(p.heading) } else { None },
                "vertrate_ms": if p.vertrate.is_finite() { Some(p.vertrate) } else { None },
                "forecast": f.is_some(),
                "issue_time": f.map(|f| f.ready.issue_time),
                "implausible_share": f.map(|f| f.implausible_share),
                "plausible": f.map(|f| f.plausible()),
            },
        }));
    }
    for f in &cy.forecasts {
        let id = icao_hex(f.ready.icao24);
        let props = |kind: &str| json!({"kind": kind, "icao24": id, "callsign": f.ready.callsign, "issue_time": f.ready.issue_time});
        let last = *f.ready.history.last().unwrap();
        features.push(json!({"type": "Feature", "geometry": {"type": "LineString", "coordinates": line(f.ready.history.iter().copied())}, "properties": props("track")}));
        let mut mean = props("mean");
        mean["steps"] = serde_json::to_value(&f.steps).unwrap_or(Value::Null);
        mean["plausible"] = json!(f.plausible());
        features.push(json!({"type": "Feature", "geometry": {"type": "LineString", "coordinates": line(std::iter::once(last).chain(f.steps.iter().map(|s| [s.lon, s.lat, s.alt_m])))}, "properties": mean}));
        features.push(json!({"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [line(band_ring(f, 0.8).into_iter())]}, "properties": props("band_80")}));
        if fans {
            let lines: Vec<Value> = f.samples.iter().map(|s| line(std::iter::once(last).chain(s.iter().copied()))).collect();
            features.push(
                json!({"type": "Feature", "geometry": {"type": "MultiLineString", "coordinates": lines}, "properties": props("samples")}),
            );
        }
    }
    for k in &cy.conflicts {
        let (a, b) = (&cy.forecasts[k.a], &cy.forecasts[k.b]);
        features.push(json!({
            "type": "Feature",
            "geometry": {"type": "LineString", "coordinates": line([*a.ready.history.last().unwrap(), *b.ready.history.last().unwrap()].into_iter())},
            "properties": {
                "kind": "conflict",
                "a": icao_hex(a.ready.icao24), "b": icao_hex(b.ready.icao24),
                "a_callsign": a.ready.callsign, "b_callsign": b.ready.callsign,
                "probability": k.probability, "first_s": k.first_s, "median_s": k.median_s,
            },
        }));
    }
    let mut cycle = meta.clone();
    cycle["time"] = json!(cy.time);
    cycle["time_utc"] = json!(chrono::DateTime::from_timestamp(cy.time, 0).map(|t| t.format("%Y-%m-%dT%H:%M:%SZ").to_string()));
    cycle["seconds"] = json!(cy.seconds);
    cycle["seed"] = json!(cy.seed);
    cycle["aircraft_tracked"] = json!(cy.aircraft_tracked);
    cycle["aircraft_forecast"] = json!(cy.forecasts.len());
    cycle["conflicts"] = json!(cy.conflicts.len());
    json!({"type": "FeatureCollection", "cycle": cycle, "features": features})
}
