//! Forecast errors, un-normalised: lon and lat in degrees, altitude in feet (as the T-CFM paper
//! reports), positions as geodesic (WGS84, Karney) distance in km.
//!
//! Horizons: "0, 15, 30 min" are future indices 0, 29 and 59 on the 30-s grid, i.e. 30 s,
//! 15 min and 30 min after the last history point (the definition; index 0 is the
//! first forecast step, not the present).

use geo::{Distance, Geodesic, Point};
use serde::{Deserialize, Serialize};

use crate::domains::forecast::models::Pos;
use crate::engine::metrics::{central_bands_hold, crps, mae, quantile, rmse, MetricRow};

pub const FT_PER_M: f64 = 1.0 / 0.3048;

/// The reported features: (index in a position, metric feature name, factor from SI units).
const FEATURES: [(usize, &str, f64); 3] = [(0, "lon", 1.0), (1, "lat", 1.0), (2, "alt_ft", FT_PER_M)];

/// (future index, label in minutes) of the reported horizons for a grid step.
pub fn horizons(step_s: i64, future: usize) -> Vec<(usize, f64)> {
    [0.0, 15.0, 30.0]
        .iter()
        .filter_map(|&m| {
            let idx = if m == 0.0 { 0 } else { ((m * 60.0) / step_s as f64).round() as usize - 1 };
            (idx < future).then_some((idx, m))
        })
        .collect()
}

pub fn geodesic_km(a: &Pos, b: &Pos) -> f64 {
    Geodesic.distance(Point::new(a[0], a[1]), Point::new(b[0], b[1])) / 1000.0
}

/// The element-wise mean of K samples.
pub fn mean_sample(samples: &[Vec<Pos>]) -> Vec<Pos> {
    let n = samples[0].len();
    let k = samples.len() as f64;
    (0..n)
        .map(|j| {
            let mut m = [0.0; 3];
            for s in samples {
                for f in 0..3 {
                    m[f] += s[j][f] / k;
                }
            }
            m
        })
        .collect()
}

/// The sample with the smallest summed geodesic error over the horizon.
pub fn best_sample<'a>(samples: &'a [Vec<Pos>], truth: &[Pos]) -> &'a Vec<Pos> {
    let err = |s: &Vec<Pos>| s.iter().zip(truth).map(|(p, t)| geodesic_km(p, t)).sum::<f64>();
    samples.iter().min_by(|a, b| err(a).total_cmp(&err(b))).expect("at least one sample")
}

/// Average displacement error: each window's mean geodesic error (km) over its steps, averaged
/// over the windows.
pub fn ade_km(preds: &[Vec<Pos>], truths: &[Vec<Pos>]) -> f64 {
    let per_window = |(p, t): (&Vec<Pos>, &Vec<Pos>)| p.iter().zip(t).map(|(a, b)| geodesic_km(a, b)).sum::<f64>() / t.len().max(1) as f64;
    preds.iter().zip(truths).map(per_window).sum::<f64>() / preds.len().max(1) as f64
}

/// All metric rows of one model and seed. `preds[w]` holds the K samples of window `w`.
pub fn evaluate(model: &str, sampling_steps: i64, seed: u64, preds: &[Vec<Vec<Pos>>], truths: &[Vec<Pos>], step_s: i64) -> Vec<MetricRow> {
    assert_eq!(preds.len(), truths.len());
    let mut rows = Vec::new();
    if truths.is_empty() {
        return rows;
    }
    let future = truths[0].len();
    let k = preds[0].len() as i64;
    for aggregate in ["mean_of_k", "best_of_k"] {
        let chosen: Vec<Vec<Pos>> = preds
            .iter()
            .zip(truths)
            .map(|(p, t)| if aggregate == "mean_of_k" { mean_sample(p) } else { best_sample(p, t).clone() })
            .collect();
        let row = |metric: &str, feature: &str, horizon_min: f64, value: f64| MetricRow {
            keys: Default::default(),
            model: model.to_string(),
            sampling_steps,
            seed,
            aggregate: aggregate.to_string(),
            k,
            metric: metric.to_string(),
            feature: feature.to_string(),
            horizon_min,
            value,
        };
        for (idx, minutes) in horizons(step_s, future) {
            for (f, name, scale) in FEATURES {
                let errs: Vec<f64> = chosen.iter().zip(truths).map(|(p, t)| (p[idx][f] - t[idx][f]) * scale).collect();
                rows.push(row("mae", name, minutes, mae(&errs)));
                rows.push(row("rmse", name, minutes, rmse(&errs)));
            }
        }
        let n = chosen.len() as f64;
        let ade = ade_km(&chosen, truths);
        let fde = chosen.iter().zip(truths).map(|(p, t)| geodesic_km(&p[future - 1], &t[future - 1])).sum::<f64>() / n;
        let horizon = (future as i64 * step_s) as f64 / 60.0;
        rows.push(row("ade_km", "pos", horizon, ade));
        rows.push(row("fde_km", "pos", horizon, fde));
    }
    rows
}

/// The flight envelope of the training flights: the 99.9th percentiles of the ground speed
/// (m/s), vertical rate (m/s) and turn rate (deg/s) of their grid steps. A sampled step beyond
/// any of them is implausible (see [`implausible_share`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Envelope {
    pub speed_ms: f64,
    pub vertical_ms: f64,
    pub turn_deg_s: f64,
}

/// Below this ground speed (m/s) a step's track is noise: turn rates are not judged there.
const TURN_MIN_SPEED_MS: f64 = 5.0;

/// Per step of a trajectory (its first point the last history point): ground speed, |vertical
/// rate| and, from the second step on where both steps move, |turn rate|.
fn step_kinematics(points: impl Iterator<Item = Pos>, step_s: f64) -> Vec<(f64, f64, Option<f64>)> {
    use geo::Bearing;
    let pts: Vec<Pos> = points.collect();
    let mut out = Vec::with_capacity(pts.len().saturating_sub(1));
    let mut prev_track: Option<f64> = None;
    for w in pts.windows(2) {
        let speed = geodesic_km(&w[0], &w[1]) * 1000.0 / step_s;
        let vertical = (w[1][2] - w[0][2]).abs() / step_s;
        let track = (speed >= TURN_MIN_SPEED_MS).then(|| Geodesic.bearing(Point::new(w[0][0], w[0][1]), Point::new(w[1][0], w[1][1])));
        let turn = match (prev_track, track) {
            (Some(a), Some(b)) => Some(((b - a + 540.0).rem_euclid(360.0) - 180.0).abs() / step_s),
            _ => None,
        };
        out.push((speed, vertical, turn));
        prev_track = track;
    }
    out
}

impl Envelope {
    /// From trajectories on the grid (each starting at its last history point).
    pub fn fit<'a>(trajectories: impl Iterator<Item = &'a [Pos]>, step_s: f64) -> Self {
        let (mut sp, mut vr, mut tr) = (Vec::new(), Vec::new(), Vec::new());
        for t in trajectories {
            for (s, v, turn) in step_kinematics(t.iter().copied(), step_s) {
                sp.push(s);
                vr.push(v);
                tr.extend(turn);
            }
        }
        let q = |v: &mut Vec<f64>| quantile(v, 0.999);
        Self { speed_ms: q(&mut sp), vertical_ms: q(&mut vr), turn_deg_s: q(&mut tr) }
    }

    /// Implausible steps of one trajectory, as [`IMPLAUSIBLE`] counts them, and all its steps.
    fn count(&self, last: &Pos, traj: &[Pos], step_s: f64) -> ([u64; 4], u64) {
        let k = step_kinematics(std::iter::once(*last).chain(traj.iter().copied()), step_s);
        let mut bad = [0u64; 4];
        for (s, v, t) in &k {
            let out = [*s > self.speed_ms, *v > self.vertical_ms, t.is_some_and(|t| t > self.turn_deg_s)];
            bad[0] += out.iter().any(|&o| o) as u64;
            for (b, o) in bad[1..].iter_mut().zip(out) {
                *b += o as u64;
            }
        }
        (bad, k.len() as u64)
    }
}

/// The `feature` of each `implausible_share` row: beyond any limit (`pos`), and beyond each one.
pub const IMPLAUSIBLE: [&str; 4] = ["pos", "ground_speed", "vertical_rate", "turn_rate"];

/// The share of individual sampled grid steps (from the last history point on) outside the envelope.
pub fn implausible_share(preds: &[Vec<Vec<Pos>>], lasts: &[Pos], env: &Envelope, step_s: f64) -> f64 {
    implausible_shares(preds, lasts, env, step_s)[0]
}

/// [`implausible_share`] and the shares beyond each limit alone, in [`IMPLAUSIBLE`]'s order
/// (a step can break several, so the three need not add up to the first).
pub fn implausible_shares(preds: &[Vec<Vec<Pos>>], lasts: &[Pos], env: &Envelope, step_s: f64) -> [f64; 4] {
    let (mut bad, mut all) = ([0u64; 4], 0);
    for (samples, last) in preds.iter().zip(lasts) {
        for s in samples {
            let (b, a) = env.count(last, s, step_s);
            bad.iter_mut().zip(b).for_each(|(x, y)| *x += y);
            all += a;
        }
    }
    bad.map(|b| b as f64 / all.max(1) as f64)
}

pub use crate::engine::metrics::COVERAGE_LEVELS;

/// One window's cell (future index `idx`, feature `f`, in the reported units): the CRPS of its
/// samples and, per band of [`COVERAGE_LEVELS`], whether the samples' central band holds the
/// truth. `x` is scratch space. The one definition behind the metric rows and the per-window
/// scores (`evaluate/window_errors.parquet`).
pub fn cell_score(x: &mut Vec<f64>, samples: &[Vec<Pos>], truth: &[Pos], idx: usize, f: usize) -> (f64, [bool; COVERAGE_LEVELS.len()]) {
    let scale = FEATURES[f].2;
    x.clear();
    x.extend(samples.iter().map(|s| s[idx][f] * scale));
    let y = truth[idx][f] * scale;
    let c = crps(x, y); // sorts x for the bands below
    (c, central_bands_hold(x, y))
}

/// The distribution rows of one model and seed (aggregate `ensemble`): `crps` per feature and
/// horizon, `coverage_<p>` for each of [`COVERAGE_LEVELS`] for models that sample, and
/// `implausible_share` when an envelope is given.
#[allow(clippy::too_many_arguments)]
pub fn distribution_rows(
    model: &str,
    sampling_steps: i64,
    seed: u64,
    preds: &[Vec<Vec<Pos>>],
    truths: &[Vec<Pos>],
    lasts: &[Pos],
    step_s: i64,
    env: Option<&Envelope>,
    samples: bool,
) -> Vec<MetricRow> {
    let mut rows = Vec::new();
    if truths.is_empty() {
        return rows;
    }
    let future = truths[0].len();
    let row = |metric: &str, feature: &str, horizon_min: f64, value: f64| MetricRow {
        keys: Default::default(),
        model: model.to_string(),
        sampling_steps,
        seed,
        aggregate: "ensemble".into(),
        k: preds[0].len() as i64,
        metric: metric.into(),
        feature: feature.into(),
        horizon_min,
        value,
    };
    let mut x = Vec::new();
    for (idx, minutes) in horizons(step_s, future) {
        for (f, name, _) in FEATURES {
            let (mut c, mut inside) = (0.0, [0usize; COVERAGE_LEVELS.len()]);
            for (p, t) in preds.iter().zip(truths) {
                let (one, held) = cell_score(&mut x, p, t, idx, f);
                c += one;
                for (n, h) in inside.iter_mut().zip(held) {
                    *n += h as usize;
                }
            }
            let n = truths.len() as f64;
            rows.push(row("crps", name, minutes, c / n));
            if samples {
                for (hits, level) in inside.iter().zip(COVERAGE_LEVELS) {
                    rows.push(row(&format!("coverage_{level}"), name, minutes, *hits as f64 / n));
                }
            }
        }
    }
    if let Some(env) = env.filter(|_| samples) {
        for (feature, share) in IMPLAUSIBLE.into_iter().zip(implausible_shares(preds, lasts, env, step_s as f64)) {
            rows.push(row("implausible_share", feature, (future as i64 * step_s) as f64 / 60.0, share));
        }
    }
    rows
}

/// The envelope of the training flights' grid steps (each window's last history point and future).
pub fn training_envelope(train: &[crate::domains::forecast::data::Window], step_s: i64) -> Envelope {
    let trajs: Vec<Vec<[f64; 3]>> = train.iter().map(|w| w.history.last().into_iter().chain(&w.future).copied().collect()).collect();
    Envelope::fit(trajs.iter().map(|t| t.as_slice()), step_s as f64)
}

/// The unit of a forecast metric row's value (`metrics.parquet`'s `unit` column).
pub fn unit(r: &MetricRow) -> &'static str {
    match r.metric.as_str() {
        "ade_km" | "fde_km" => "km",
        "implausible_share" | "last_reported_share" => "share",
        m if m.starts_with("coverage_") => "share",
        _ => match r.feature.as_str() {
            "lon" | "lat" => "deg",
            "alt_ft" => "ft",
            "pos" => "km",
            _ => "",
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::metrics::mean_std;

    #[test]
    fn crps_matches_its_definition_and_is_the_error_for_a_point_forecast() {
        let mut x = vec![1.0, 4.0, 2.0];
        let y = 2.5;
        let e1 = (1.5 + 1.5 + 0.5) / 3.0;
        let e2 = (3.0 + 1.0 + 2.0) * 2.0 / 9.0;
        assert!((crps(&mut x, y) - (e1 - 0.5 * e2)).abs() < 1e-12);
        assert!((crps(&mut [3.0; 5], 1.0) - 2.0).abs() < 1e-12);
        // A spread that brackets the truth scores better than the same mean error with none.
        assert!(crps(&mut [0.0, 2.0], 1.0) < crps(&mut [1.5, 1.5], 1.0) + 0.5);
    }

    #[test]
    fn envelope_flags_a_zigzag_but_not_the_flights_it_came_from() {
        // A straight flight east at ~130 m/s on a 30-s grid, climbing 5 m/s, with a gentle turn.
        let flight: Vec<Pos> = (0..200)
            .map(|i| {
                let t = i as f64;
                [7.0 + 0.0528 * t + 1e-5 * t * t, 47.0 + 1e-4 * t * t / 50.0, 1000.0 + 150.0 * t]
            })
            .collect();
        let env = Envelope::fit(std::iter::once(&flight[..]), 30.0);
        assert!((env.speed_ms - 130.0).abs() < 25.0 && (env.vertical_ms - 5.0).abs() < 0.01, "{env:?}");
        let last = flight[99];
        let truth = flight[100..160].to_vec();
        assert!(implausible_share(&[vec![truth.clone()]], &[last], &env, 30.0) < 0.05);
        // The same path with every other point thrown 3 km north: 300+ m/s steps and U-turns.
        let zig: Vec<Pos> = truth.iter().enumerate().map(|(j, p)| [p[0], p[1] + if j % 2 == 0 { 0.027 } else { 0.0 }, p[2]]).collect();
        assert!(implausible_share(&[vec![zig.clone()]], &[last], &env, 30.0) > 0.9);
        // Thrown north and back, the zigzag breaks the speed limit and turns, but never climbs.
        let [any, speed, vertical, turn] = implausible_shares(&[vec![zig]], &[last], &env, 30.0);
        assert!(speed > 0.9 && turn > 0.9 && vertical == 0.0 && any >= speed.max(turn), "{any} {speed} {vertical} {turn}");
        // A climb five times the envelope's on the true path breaks the vertical limit only.
        let steep: Vec<Pos> = truth.iter().enumerate().map(|(j, p)| [p[0], p[1], p[2] + 750.0 * (j + 1) as f64]).collect();
        let [any, speed, vertical, turn] = implausible_shares(&[vec![steep]], &[last], &env, 30.0);
        assert!(vertical > 0.95 && speed < 0.05 && turn < 0.05 && any >= vertical, "{any} {speed} {vertical} {turn}");
    }

    #[test]
    fn mae_rmse_mean_std_by_hand() {
        let e = [1.0, -2.0, 3.0, -4.0];
        assert_eq!(mae(&e), 2.5);
        assert!((rmse(&e) - (30.0f64 / 4.0).sqrt()).abs() < 1e-12);
        let (m, s) = mean_std(&[2.0, 4.0, 6.0]);
        assert_eq!((m, s), (4.0, 2.0));
    }

    #[test]
    fn horizons_are_indices_0_29_59_at_30_s() {
        assert_eq!(horizons(30, 60), vec![(0, 0.0), (29, 15.0), (59, 30.0)]);
        assert_eq!(horizons(60, 30), vec![(0, 0.0), (14, 15.0), (29, 30.0)]);
    }

    #[test]
    fn geodesic_distance_of_one_degree_of_latitude() {
        // 1° of latitude at the equator on WGS84 is 110.574 km.
        let d = geodesic_km(&[0.0, 0.0, 0.0], &[0.0, 1.0, 0.0]);
        assert!((d - 110.574).abs() < 0.01, "{d}");
    }

    #[test]
    fn evaluate_hand_computed_case() {
        // Two windows, two samples each, three future steps on a 300-s grid (horizons 0 and 15 min).
        let truth = vec![vec![[0.0, 0.0, 0.0]; 3], vec![[1.0, 1.0, 304.8]; 3]];
        let preds =
            vec![vec![vec![[0.1, 0.0, 0.0]; 3], vec![[0.3, 0.0, 0.0]; 3]], vec![vec![[1.0, 1.2, 304.8]; 3], vec![[1.0, 1.0, 0.0]; 3]]];
        let rows = evaluate("m", 0, 1, &preds, &truth, 300);
        let get = |agg: &str, metric: &str, feature: &str, h: f64| {
            rows.iter().find(|r| r.aggregate == agg && r.metric == metric && r.feature == feature && r.horizon_min == h).unwrap().value
        };
        // mean of K: window 1 lon error 0.2, window 2 lon error 0 → MAE 0.1, RMSE sqrt(0.02).
        assert!((get("mean_of_k", "mae", "lon", 0.0) - 0.1).abs() < 1e-12);
        assert!((get("mean_of_k", "rmse", "lon", 0.0) - 0.02f64.sqrt()).abs() < 1e-12);
        // window 2's mean altitude is 152.4 m off = 500 ft; window 1 exact → MAE 250 ft.
        assert!((get("mean_of_k", "mae", "alt_ft", 15.0) - 250.0).abs() < 1e-9);
        // best of K: window 1 takes sample 0 (0.1° off), window 2 sample 1 (lat exact, alt 1000 ft off).
        assert!((get("best_of_k", "mae", "lon", 0.0) - 0.05).abs() < 1e-12);
        assert!((get("best_of_k", "mae", "lat", 0.0) - 0.0).abs() < 1e-12);
        assert!((get("best_of_k", "mae", "alt_ft", 0.0) - 500.0).abs() < 1e-9);
        let fde = get("best_of_k", "fde_km", "pos", 15.0);
        assert!((fde - geodesic_km(&[0.1, 0.0, 0.0], &[0.0, 0.0, 0.0]) / 2.0).abs() < 1e-9, "{fde}");
    }
}
