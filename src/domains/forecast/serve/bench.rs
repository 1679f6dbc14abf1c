//! `pipeline bench serve`: cycle time with many aircraft in view, memory with many tracked, and
//! `/api/forecasts` latency under a paced loopback load, all measured in one run.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Result;
use rand::{Rng, SeedableRng};

use super::{geojson, http, live, load_model};
use crate::engine::metrics::quantile;
use crate::engine::models::Generative;
use crate::opensky::record::{ShortStr, StateRow};

/// Straight, level flights of `n` aircraft around (lon0, lat0), one row each every 10 s from
/// `t0` for `secs`: snapshots as the REST API gives them, made one at a time (so that the
/// memory figure is the tracks', not the input's).
fn synthetic(n: usize, lon0: f64, lat0: f64, t0: i64, secs: i64, seed: u64) -> impl Iterator<Item = (i64, Vec<StateRow>)> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let planes: Vec<(f64, f64, f64, f64, f64)> = (0..n)
        .map(|_| {
            (
                lon0 + rng.random_range(-3.0..3.0),
                lat0 + rng.random_range(-2.0..2.0),
                rng.random_range(0.0..360.0f64),
                rng.random_range(120.0..250.0),
                rng.random_range(3000.0..11000.0),
            )
        })
        .collect();
    (0..=secs / 10).map(move |i| {
        let t = t0 + i * 10;
        let rows = planes
            .iter()
            .enumerate()
            .map(|(a, &(lon, lat, hdg, v, alt))| {
                let d = v * (i * 10) as f64;
                let (s, c) = hdg.to_radians().sin_cos();
                let mut r = StateRow::new(t, a as u32 + 1);
                r.lat = lat + d * c / 111_195.0;
                r.lon = lon + d * s / (111_195.0 * lat.to_radians().cos());
                (r.velocity, r.heading, r.vertrate) = (v, hdg, 0.0);
                (r.baroaltitude, r.geoaltitude) = (alt, alt);
                (r.lastposupdate, r.lastcontact) = (t as f64, t as f64);
                r.onground = Some(false);
                r.callsign = ShortStr::new(&format!("BEN{a}"));
                r
            })
            .collect();
        (t, rows)
    })
}

fn rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmRSS:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok()))
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

pub struct BenchOptions<'a> {
    pub model: &'a Path,
    pub aircraft: &'a [usize],
    pub k: usize,
    pub steps: Option<usize>,
    pub repeat: usize,
    pub tracked: usize,
    pub load_s: f64,
    pub rate: f64,
}

pub fn run(o: &BenchOptions) -> Result<()> {
    let m = load_model(o.model, Generative::Tcfm, o.steps, "flex", 512)?;
    let cfg: &'static crate::domains::forecast::config::ForecastConfig = Box::leak(Box::new(m.cfg.clone()));
    let r = m.forecaster.norm.ranges();
    let (lon0, lat0) = ((r[0].min + r[0].max) / 2.0, ((r[1].min + r[1].max) / 2.0).clamp(-60.0, 60.0));
    let span = (cfg.window.history as i64 + 1) * cfg.resample.step_s;
    let copts = live::CycleOptions { k: o.k, seed: 0, separation: Default::default() };
    println!(
        "pipeline bench serve: {} ({} Euler step(s), U-Net dim {}), K = {}, {} future steps; {} threads",
        m.dir.display(),
        m.forecaster.steps,
        crate::engine::util::read_json::<serde_json::Value>(&m.dir.join("model.json"))?["unet"]["dim"],
        o.k,
        m.future,
        rayon::current_num_threads()
    );
    // Memory: many aircraft tracked for 20 minutes of data (runs are trimmed to a history's span).
    let before = rss_mb();
    let mut tracks = live::Tracks::new(cfg);
    let (mut at5, mut pts5) = (0.0, 0);
    for (t, rows) in synthetic(o.tracked, lon0, lat0, 1_700_000_000, 1200, 11) {
        tracks.push(t, &rows);
        if t == 1_700_000_000 + 300 {
            (at5, pts5) = (rss_mb(), tracks.points());
        }
    }
    let at20 = rss_mb();
    println!(
        "memory: {} aircraft tracked: RSS +{:.1} MB after 5 min of data ({} points held), +{:.1} MB after 20 min ({} points held): {:.0} bytes per aircraft",
        tracks.aircraft(),
        at5 - before,
        pts5,
        at20 - before,
        tracks.points(),
        (at20 - before) * 1024.0 * 1024.0 / o.tracked.max(1) as f64
    );
    drop(tracks);
    println!(
        "| aircraft in view | forecast | cycle (median of {}) | min | max | of it the network | of it GeoJSON | GeoJSON bytes |",
        o.repeat
    );
    println!("|---|---|---|---|---|---|---|---|");
    let mut load_cycle = None;
    for &n in o.aircraft {
        let mut tracks = live::Tracks::new(cfg);
        for (t, rows) in synthetic(n, lon0, lat0, 1_700_000_000, span, 7) {
            tracks.push(t, &rows);
        }
        let meta = serde_json::json!({"model": "tcfm", "k": o.k, "future": m.future});
        let (mut times, mut gj, mut net) = (Vec::new(), Vec::new(), Vec::new());
        let mut last = None;
        for _ in 0..o.repeat.max(1) {
            let t0 = Instant::now();
            let cy = live::cycle(&tracks, &m.forecaster, m.future, m.step_s, &m.envelope, &copts, &[])?;
            let tg = Instant::now();
            let (full, light) = geojson::feature_collections(&cy, &meta);
            gj.push(tg.elapsed().as_secs_f64());
            net.push(cy.net_seconds);
            times.push(t0.elapsed().as_secs_f64());
            last = Some((cy.forecasts.len(), full, light));
        }
        let (forecast, full, light) = last.unwrap();
        let med = quantile(&mut times.clone(), 0.5);
        let mn = times.iter().copied().fold(f64::INFINITY, f64::min);
        let mx = times.iter().copied().fold(0.0, f64::max);
        println!(
            "| {n} | {forecast} | {med:.3} s | {mn:.3} s | {mx:.3} s | {:.3} s | {:.3} s | {} |",
            quantile(&mut net, 0.5),
            quantile(&mut gj, 0.5),
            full.len()
        );
        if load_cycle.is_none() || n == 100 {
            load_cycle = Some((full, light));
        }
    }
    // /api/forecasts under a paced load: request i is due at t0 + i / rate; its latency counts
    // from when it was due, so a slow server cannot hide queueing (no coordinated omission).
    let (full, light) = load_cycle.expect("at least one aircraft count");
    let shared = http::Shared::new(Duration::from_secs(3600), String::new());
    shared.publish(full.clone(), light);
    {
        let mut c = shared.counters.lock().unwrap();
        c.source_done = true;
    }
    let addr = http::start("127.0.0.1:0".parse()?, shared)?;
    let url = format!("http://{addr}/api/forecasts");
    let total = (o.load_s * o.rate).round() as usize;
    let workers = 8;
    let t0 = Instant::now() + Duration::from_millis(200);
    let lat: Vec<f64> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..workers)
            .map(|w| {
                let url = url.clone();
                s.spawn(move || {
                    let client = reqwest::blocking::Client::new();
                    let mut out = Vec::new();
                    for i in (w..total).step_by(workers) {
                        let due = t0 + Duration::from_secs_f64(i as f64 / o.rate);
                        if let Some(d) = due.checked_duration_since(Instant::now()) {
                            std::thread::sleep(d);
                        }
                        let ok = client.get(&url).send().and_then(|r| r.bytes()).is_ok_and(|b| b.len() > 100);
                        out.push(if ok { due.elapsed().as_secs_f64() } else { f64::INFINITY });
                    }
                    out
                })
            })
            .collect();
        hs.into_iter().flat_map(|h| h.join().unwrap()).collect()
    });
    let failed = lat.iter().filter(|l| l.is_infinite()).count();
    let mut ok: Vec<f64> = lat.into_iter().filter(|l| l.is_finite()).collect();
    println!(
        "/api/forecasts ({} bytes, the {}-aircraft cycle): {} requests at {} /s over {} s: p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms, {} failed",
        full.len() + 30,
        o.aircraft.iter().copied().find(|n| *n == 100).unwrap_or(o.aircraft[0]),
        total,
        o.rate,
        o.load_s,
        quantile(&mut ok, 0.5) * 1e3,
        quantile(&mut ok, 0.99) * 1e3,
        ok.iter().copied().fold(0.0, f64::max) * 1e3,
        failed
    );
    Ok(())
}
