//! Conflict probabilities from sample fans: the Monte Carlo use of generative forecasts.
//!
//! Sample s of aircraft a and sample s of aircraft b are independent draws of the two futures,
//! so the pair (a_s, b_s) is one draw of the joint future; the share of the K pairs that lose
//! separation at some common time is the probability of a loss of separation within the horizon.

use geo::{Distance, Haversine, Point};
use serde::Serialize;

use crate::domains::forecast::metrics::FT_PER_M;
use crate::domains::forecast::models::Pos;

pub const M_PER_NM: f64 = 1852.0;

/// The separation minima: a pair loses separation when both are broken at once.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Separation {
    pub horizontal_nm: f64,
    pub vertical_ft: f64,
}

impl Default for Separation {
    /// En-route radar separation: 5 NM horizontally, 1,000 ft vertically.
    fn default() -> Self {
        Self { horizontal_nm: 5.0, vertical_ft: 1000.0 }
    }
}

/// One aircraft's fan: its last observed grid point (at `issue_time`) and K sampled futures on the
/// grid (`samples[s][j]` at `issue_time + (j + 1) * step_s`).
#[derive(Clone, Copy)]
pub struct Fan<'a> {
    pub issue_time: i64,
    pub last: Pos,
    pub samples: &'a [Vec<Pos>],
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Conflict {
    /// Indices into the fans given to [`conflicts`].
    pub a: usize,
    pub b: usize,
    /// Share of the K joint draws that lose separation within the horizon.
    pub probability: f64,
    /// Seconds after `now` of the earliest loss in any draw, and the median over the draws that lose.
    pub first_s: i64,
    pub median_s: i64,
}

/// Lat/lon/alt box of a fan (its last point and every sample).
fn bbox(f: &Fan) -> [f64; 6] {
    let mut b = [f.last[0], f.last[0], f.last[1], f.last[1], f.last[2], f.last[2]];
    for p in f.samples.iter().flatten() {
        b = [b[0].min(p[0]), b[1].max(p[0]), b[2].min(p[1]), b[3].max(p[1]), b[4].min(p[2]), b[5].max(p[2])];
    }
    b
}

/// Every pair whose probability is above zero, most likely first. `now` is the cycle's time.
/// Pairs whose boxes (grown by the minima) do not touch are skipped without a distance computed.
pub fn conflicts(fans: &[Fan], step_s: i64, sep: Separation, now: i64) -> Vec<Conflict> {
    let h_m = sep.horizontal_nm * M_PER_NM;
    let v_m = sep.vertical_ft / FT_PER_M;
    let boxes: Vec<[f64; 6]> = fans.iter().map(bbox).collect();
    let dlat = h_m / 111_000.0;
    // Pairs by their first aircraft, on every core.
    use rayon::prelude::*;
    let mut out: Vec<Conflict> = (0..fans.len())
        .into_par_iter()
        .flat_map_iter(|a| {
            let boxes = &boxes;
            (a + 1..fans.len()).filter_map(move |b| {
                let (ba, bb) = (&boxes[a], &boxes[b]);
                let coslat = ba[2].abs().max(ba[3].abs()).max(bb[2].abs()).max(bb[3].abs()).to_radians().cos().max(0.01);
                let dlon = dlat / coslat;
                if ba[0] > bb[1] + dlon
                    || bb[0] > ba[1] + dlon
                    || ba[2] > bb[3] + dlat
                    || bb[2] > ba[3] + dlat
                    || ba[4] > bb[5] + v_m
                    || bb[4] > ba[5] + v_m
                {
                    return None;
                }
                pair(&fans[a], &fans[b], step_s, h_m, v_m, now).map(|c| Conflict { a, b, ..c })
            })
        })
        .collect();
    out.sort_by(|x, y| y.probability.total_cmp(&x.probability).then(x.first_s.cmp(&y.first_s)));
    out
}

/// A fan's position at grid time t: its last point at `issue_time`, sample s after it.
fn at(f: &Fan, s: usize, t: i64, step_s: i64) -> Option<Pos> {
    if t == f.issue_time {
        return Some(f.last);
    }
    let j = (t - f.issue_time) / step_s - 1;
    (j >= 0 && (t - f.issue_time) % step_s == 0).then(|| f.samples[s].get(j as usize).copied()).flatten()
}

fn pair(a: &Fan, b: &Fan, step_s: i64, h_m: f64, v_m: f64, now: i64) -> Option<Conflict> {
    let k = a.samples.len().min(b.samples.len());
    let end = |f: &Fan| f.issue_time + f.samples.first().map_or(0, |s| s.len() as i64) * step_s;
    let (t0, t1) = (a.issue_time.max(b.issue_time), end(a).min(end(b)));
    if k == 0 || t0 > t1 {
        return None;
    }
    let mut firsts = Vec::new();
    for s in 0..k {
        let mut t = t0;
        while t <= t1 {
            if let (Some(p), Some(q)) = (at(a, s, t, step_s), at(b, s, t, step_s)) {
                if (p[2] - q[2]).abs() < v_m && Haversine.distance(Point::new(p[0], p[1]), Point::new(q[0], q[1])) < h_m {
                    firsts.push(t - now);
                    break;
                }
            }
            t += step_s;
        }
    }
    if firsts.is_empty() {
        return None;
    }
    firsts.sort_unstable();
    Some(Conflict { a: 0, b: 0, probability: firsts.len() as f64 / k as f64, first_s: firsts[0], median_s: firsts[firsts.len() / 2] })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// K samples of a straight flight from `start` at `v` (deg/step lon, lat), with a cross-track
    /// spread growing with the step (the shape of a forecast fan), at altitude `alt`.
    fn fan(start: [f64; 2], v: [f64; 2], alt: f64, k: usize, future: usize, seed: u64) -> (Pos, Vec<Vec<Pos>>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let samples = (0..k)
            .map(|_| {
                let drift: f64 = rng.random_range(-1.0..1.0) * 0.002;
                (1..=future).map(|j| [start[0] + v[0] * j as f64, start[1] + v[1] * j as f64 + drift * j as f64, alt]).collect()
            })
            .collect();
        ([start[0], start[1], alt], samples)
    }

    /// Two aircraft flying head-on along one parallel: the closer they start, the likelier they
    /// meet within the horizon (rising to 1); the same pair 10 NM apart across track never does.
    #[test]
    fn converging_tracks_rise_to_certainty_and_tracks_ten_nm_apart_stay_at_zero() {
        let (k, future, step_s) = (50, 60, 30);
        // 0.05 deg of longitude per 30 s step at 50° N: about 120 m/s.
        let v = 0.05;
        let mut probs = Vec::new();
        for gap_deg in [12.0, 8.0, 5.0, 2.0, 0.5] {
            let (la, sa) = fan([0.0, 50.0], [v, 0.0], 10_000.0, k, future, 1);
            let (lb, sb) = fan([gap_deg, 50.0], [-v, 0.0], 10_000.0, k, future, 2);
            let fans = [Fan { issue_time: 0, last: la, samples: &sa }, Fan { issue_time: 0, last: lb, samples: &sb }];
            let c = conflicts(&fans, step_s, Separation::default(), 0);
            probs.push(c.first().map_or(0.0, |c| c.probability));
            if let Some(c) = c.first() {
                // They meet in the middle, so the loss comes before (gap / 2v) steps.
                assert!(c.first_s <= ((gap_deg / (2.0 * v)).ceil() as i64 + 1) * step_s, "{c:?}");
            }
        }
        assert_eq!(probs[0], 0.0, "12 deg apart at 120 m/s each: they cannot meet in 30 min: {probs:?}");
        assert!(probs.windows(2).all(|w| w[1] >= w[0]), "probability rises as they close: {probs:?}");
        assert!(probs[2] > 0.0 && probs[2] < 1.0, "a near miss is uncertain: {probs:?}");
        assert_eq!(*probs.last().unwrap(), 1.0, "{probs:?}");
        // Parallel tracks 10 NM apart (lat 10/60 deg), flying the same way: never.
        let apart = 10.0 / 60.0;
        let (la, sa) = fan([0.0, 50.0], [v, 0.0], 10_000.0, k, future, 1);
        let (lb, sb) = fan([0.0, 50.0 + apart], [v, 0.0], 10_000.0, k, future, 1);
        let fans = [Fan { issue_time: 0, last: la, samples: &sa }, Fan { issue_time: 0, last: lb, samples: &sb }];
        assert!(conflicts(&fans, step_s, Separation::default(), 0).is_empty());
        // Head-on but 2,000 ft apart vertically: separated too.
        let (la, sa) = fan([0.0, 50.0], [v, 0.0], 10_000.0, k, future, 1);
        let (lb, sb) = fan([0.5, 50.0], [-v, 0.0], 10_000.0 + 2000.0 / FT_PER_M, k, future, 2);
        let fans = [Fan { issue_time: 0, last: la, samples: &sa }, Fan { issue_time: 0, last: lb, samples: &sb }];
        assert!(conflicts(&fans, step_s, Separation::default(), 0).is_empty());
    }

    #[test]
    fn fans_issued_at_different_times_are_compared_at_common_times() {
        // b's history ends one step later than a's; both sit still at the same point.
        let sa = vec![vec![[0.0, 50.0, 1000.0]; 4]];
        let sb = vec![vec![[0.0, 50.0, 1000.0]; 4]];
        let fans = [
            Fan { issue_time: 0, last: [0.0, 50.0, 1000.0], samples: &sa },
            Fan { issue_time: 30, last: [1.0, 50.0, 1000.0], samples: &sb },
        ];
        let c = conflicts(&fans, 30, Separation::default(), 30);
        // At t = 30 b is still at its last point (1 deg away); from t = 60 both are at (0, 50).
        assert_eq!((c.len(), c[0].probability, c[0].first_s), (1, 1.0, 30));
    }
}
