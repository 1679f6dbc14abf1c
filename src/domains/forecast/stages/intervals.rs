//! Intervals over the test flights for the report's goals. A goal is read on few flights (the
//! quick profile's test split: 10) and a flight's windows are far from independent (they
//! overlap), so the seeds' spread says nothing of how far the numbers would move on other
//! flights. Beside each goal cell the report prints the 90 % interval of the same statistic
//! when the test flights are drawn again with replacement (a flight bootstrap), from the
//! per-window scores of `evaluate/window_errors.parquet`.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Result;
use arrow_array::{BooleanArray, Float64Array, StringArray};
use rand::{Rng, SeedableRng};

use super::evaluate::WINDOW_FEATURES;

/// One model's sums over one flight's windows and seeds at one horizon: (rows, CRPS per
/// feature, 80 % band hits per feature).
type Sums = (f64, [f64; 3], [f64; 3]);

/// Per-window scores summed per (model, horizon in whole seconds, flight).
pub struct PerFlight {
    flights: Vec<String>,
    sums: BTreeMap<(String, i64), Vec<Sums>>,
}

/// A cell's 90 % interval: (5th, 95th percentile over the draws).
pub type Interval = (f64, f64);

/// The goal statistics' intervals, per (feature index, horizon in minutes).
pub struct FlightIntervals {
    pub flights: usize,
    pub draws: usize,
    /// T-CFM's 80 % band coverage (a share).
    pub coverage: BTreeMap<(usize, i64), Interval>,
    /// T-CFM's CRPS against the named baseline's, in % (negative: T-CFM better).
    pub crps_gain: BTreeMap<(usize, i64), Interval>,
    /// Per cell, the flights behind its CRPS gain (with two flights or more).
    pub costliest: BTreeMap<(usize, i64), FlightCost>,
}

/// Which flights a cell's CRPS gain rests on: a verdict that one flight carries reads
/// differently from one every flight shares (on the savan + ga validation flights one
/// recurring route turned T-CFM's longitude CRPS at 30 min from −26 % to +27 %: docs/log.md,
/// 2026-12-24).
#[derive(Debug, Clone, PartialEq)]
pub struct FlightCost {
    /// Flights on which T-CFM's mean CRPS is above the baseline's, of `flights`.
    pub behind: usize,
    pub flights: usize,
    /// The flight whose removal moves the gain most in T-CFM's favour ...
    pub flight: String,
    /// ... its share of T-CFM's scored windows ...
    pub share: f64,
    /// ... and the gain (%) without it.
    pub without: f64,
}

fn key(minutes: f64) -> i64 {
    (minutes * 60.0).round() as i64
}

impl PerFlight {
    /// The sums of `path`; None when it is absent or predates the per-window scores.
    pub fn read(path: &Path) -> Result<Option<Self>> {
        if !path.exists() {
            return Ok(None);
        }
        use crate::engine::parquet::column;
        let (mut index, mut flights) = (BTreeMap::<String, usize>::new(), Vec::<String>::new());
        // A cell's vector grows to the flights seen so far; a flight it lacks weighs nothing.
        let mut sums: BTreeMap<(String, i64), Vec<Sums>> = BTreeMap::new();
        for b in crate::engine::parquet::read_batches(path)? {
            let b = b?;
            if b.column_by_name("crps_lon").is_none() {
                return Ok(None);
            }
            let (model, flight, horizon) =
                (column::<StringArray>(&b, "model")?, column::<StringArray>(&b, "flight_id")?, column::<Float64Array>(&b, "horizon_min")?);
            let crps: Vec<&Float64Array> =
                WINDOW_FEATURES.iter().map(|f| column::<Float64Array>(&b, &format!("crps_{f}"))).collect::<Result<_>>()?;
            let inside: Vec<&BooleanArray> =
                WINDOW_FEATURES.iter().map(|f| column::<BooleanArray>(&b, &format!("in_band_80_{f}"))).collect::<Result<_>>()?;
            for i in 0..b.num_rows() {
                let fi = *index.entry(flight.value(i).to_string()).or_insert_with(|| {
                    flights.push(flight.value(i).to_string());
                    flights.len() - 1
                });
                let cell = sums.entry((model.value(i).to_string(), key(horizon.value(i)))).or_default();
                if cell.len() <= fi {
                    cell.resize(fi + 1, (0.0, [0.0; 3], [0.0; 3]));
                }
                let s = &mut cell[fi];
                s.0 += 1.0;
                for f in 0..3 {
                    s.1[f] += crps[f].value(i);
                    s.2[f] += inside[f].value(i) as u8 as f64;
                }
            }
        }
        Ok(Some(Self { flights, sums }))
    }

    /// Mean CRPS and coverage of `model` at `minutes` over flights weighted by `w` (times drawn).
    fn stats(&self, model: &str, minutes: f64, w: &[f64]) -> Option<([f64; 3], [f64; 3])> {
        let cell = self.sums.get(&(model.to_string(), key(minutes)))?;
        let (mut n, mut c, mut held) = (0.0, [0.0; 3], [0.0; 3]);
        for (s, wi) in cell.iter().zip(w) {
            n += wi * s.0;
            for f in 0..3 {
                c[f] += wi * s.1[f];
                held[f] += wi * s.2[f];
            }
        }
        (n > 0.0).then(|| (c.map(|v| v / n), held.map(|v| v / n)))
    }

    /// T-CFM's coverage and CRPS gain over `best(feature, minutes)` (the baseline the report
    /// names in that cell) at 15 and 30 min, over `draws` resamples of the flights seeded by
    /// `seed`; None with no T-CFM rows or no draws.
    pub fn intervals(&self, draws: usize, seed: u64, best: impl Fn(usize, f64) -> Option<String>) -> Option<FlightIntervals> {
        let n = self.flights.len();
        if draws == 0 || n == 0 || !self.sums.keys().any(|(m, _)| m == "tcfm") {
            return None;
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let cells: Vec<(usize, f64, Option<String>)> =
            [15.0, 30.0].iter().flat_map(|&h| (0..3).map(move |f| (f, h))).map(|(f, h)| (f, h, best(f, h))).collect();
        let mut cover: Vec<Vec<f64>> = vec![Vec::with_capacity(draws); cells.len()];
        let mut gain: Vec<Vec<f64>> = vec![Vec::with_capacity(draws); cells.len()];
        let mut w = vec![0.0; n];
        for _ in 0..draws {
            w.iter_mut().for_each(|v| *v = 0.0);
            for _ in 0..n {
                w[rng.random_range(0..n)] += 1.0;
            }
            // T-CFM's means once per horizon; the cells read their feature of them.
            let tcfm = [15.0, 30.0].map(|h| self.stats("tcfm", h, &w));
            for (i, (f, h, b)) in cells.iter().enumerate() {
                let Some((c, held)) = tcfm[(*h == 30.0) as usize] else { continue };
                cover[i].push(held[*f]);
                if let Some((cb, _)) = b.as_deref().and_then(|b| self.stats(b, *h, &w)) {
                    gain[i].push(100.0 * (c[*f] - cb[*f]) / cb[*f].abs().max(1e-12));
                }
            }
        }
        let band = |v: &mut Vec<f64>| {
            (!v.is_empty()).then(|| {
                v.sort_by(f64::total_cmp);
                (crate::engine::metrics::quantile_sorted(v, 0.05), crate::engine::metrics::quantile_sorted(v, 0.95))
            })
        };
        let mut out =
            FlightIntervals { flights: n, draws, coverage: BTreeMap::new(), crps_gain: BTreeMap::new(), costliest: BTreeMap::new() };
        for (i, (f, h, b)) in cells.iter().enumerate() {
            if let Some(iv) = band(&mut cover[i]) {
                out.coverage.insert((*f, *h as i64), iv);
            }
            if let Some(iv) = band(&mut gain[i]) {
                out.crps_gain.insert((*f, *h as i64), iv);
            }
            if let Some(c) = b.as_deref().and_then(|b| self.costliest("tcfm", b, *f, *h)) {
                out.costliest.insert((*f, *h as i64), c);
            }
        }
        Some(out)
    }

    /// `a`'s CRPS on feature `f` at `minutes` against `b`'s, flight by flight, and the flight
    /// without which `a`'s gain over `b` would be the largest (None below two flights both
    /// models scored).
    pub fn costliest(&self, a: &str, b: &str, f: usize, minutes: f64) -> Option<FlightCost> {
        let (ca, cb) = (self.sums.get(&(a.to_string(), key(minutes)))?, self.sums.get(&(b.to_string(), key(minutes)))?);
        let both: Vec<usize> = (0..ca.len().min(cb.len())).filter(|&i| ca[i].0 > 0.0 && cb[i].0 > 0.0).collect();
        if both.len() < 2 {
            return None;
        }
        let behind = both.iter().filter(|&&i| ca[i].1[f] / ca[i].0 > cb[i].1[f] / cb[i].0).count();
        let gain = |w: &[f64]| -> Option<f64> {
            let (sa, sb) = (self.stats(a, minutes, w)?, self.stats(b, minutes, w)?);
            Some(100.0 * (sa.0[f] - sb.0[f]) / sb.0[f].abs().max(1e-12))
        };
        let rows: f64 = both.iter().map(|&i| ca[i].0).sum();
        let mut w: Vec<f64> = (0..self.flights.len()).map(|i| both.contains(&i) as u8 as f64).collect();
        let mut best: Option<(usize, f64)> = None;
        for &i in &both {
            w[i] = 0.0;
            if let Some(g) = gain(&w) {
                if best.is_none_or(|(_, bg)| g < bg) {
                    best = Some((i, g));
                }
            }
            w[i] = 1.0;
        }
        let (i, without) = best?;
        Some(FlightCost { behind, flights: both.len(), flight: self.flights[i].clone(), share: ca[i].0 / rows, without })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Ten flights, each with its own coverage: the interval holds the pooled share, is inside
    /// the flights' range, and narrows with more flights of the same kind.
    #[test]
    fn the_interval_follows_the_spread_between_flights() {
        let mk = |flights: usize| {
            let names: Vec<String> = (0..flights).map(|i| format!("f{i}")).collect();
            let mut sums = BTreeMap::new();
            for model in ["tcfm", "constant_velocity"] {
                for h in [15.0, 30.0] {
                    // Flight i: 10 windows, i % 10 of them inside; T-CFM's CRPS half the baseline's.
                    let cells: Vec<Sums> = (0..flights)
                        .map(|i| {
                            let crps = if model == "tcfm" { 5.0 } else { 10.0 } * (1 + i % 3) as f64;
                            (10.0, [crps; 3], [(i % 10) as f64; 3])
                        })
                        .collect();
                    sums.insert((model.to_string(), key(h)), cells);
                }
            }
            PerFlight { flights: names, sums }
        };
        let best = |_: usize, _: f64| Some("constant_velocity".to_string());
        let few = mk(10).intervals(1000, 0, best).expect("T-CFM rows");
        let many = mk(160).intervals(1000, 0, best).expect("T-CFM rows");
        assert_eq!((few.flights, few.draws), (10, 1000));
        let (lo, hi) = few.coverage[&(2, 15)];
        assert!(lo < 0.45 && 0.45 < hi && 0.0 <= lo && hi <= 0.9, "{lo}..{hi} around the pooled 0.45");
        let (mlo, mhi) = many.coverage[&(2, 15)];
        assert!(mhi - mlo < 0.5 * (hi - lo), "160 flights {mlo}..{mhi} against 10 flights {lo}..{hi}");
        // The CRPS gain is paired (the same draws for both models): exactly −50 % in every draw.
        let (glo, ghi) = few.crps_gain[&(0, 30)];
        assert!((glo + 50.0).abs() < 1e-9 && (ghi + 50.0).abs() < 1e-9, "{glo}..{ghi}");
        // Seeded: the same draws again.
        assert_eq!(mk(10).intervals(1000, 0, best).unwrap().coverage, few.coverage);
        assert!(mk(10).intervals(0, 0, best).is_none());
        // T-CFM half the baseline's CRPS on every flight: behind on none, and without any one
        // flight still −50 %.
        let c = &few.costliest[&(0, 30)];
        assert_eq!((c.behind, c.flights), (0, 10));
        assert!((c.without + 50.0).abs() < 1e-9, "{c:?}");
    }

    /// One flight where T-CFM is far behind carries a cell: it is the one named, and without it
    /// the gain is the other flights'.
    #[test]
    fn the_flight_that_carries_a_loss_is_named_with_the_gain_without_it() {
        let names: Vec<String> = ["a", "b", "c", "d"].map(String::from).to_vec();
        let mut sums = BTreeMap::new();
        // Flights a–c: T-CFM 1 against 2 (−50 %); flight d (twice their windows): 10 against 2.
        let tcfm: Vec<Sums> =
            vec![(10.0, [10.0; 3], [8.0; 3]), (10.0, [10.0; 3], [8.0; 3]), (10.0, [10.0; 3], [8.0; 3]), (20.0, [200.0; 3], [16.0; 3])];
        let base: Vec<Sums> =
            vec![(10.0, [20.0; 3], [0.0; 3]), (10.0, [20.0; 3], [0.0; 3]), (10.0, [20.0; 3], [0.0; 3]), (20.0, [40.0; 3], [0.0; 3])];
        for h in [15.0, 30.0] {
            sums.insert(("tcfm".to_string(), key(h)), tcfm.clone());
            sums.insert(("flightbert".to_string(), key(h)), base.clone());
        }
        let per = PerFlight { flights: names, sums };
        let c = per.costliest("tcfm", "flightbert", 1, 15.0).expect("four flights");
        assert_eq!((c.behind, c.flights, c.flight.as_str()), (1, 4, "d"));
        assert!((c.share - 0.4).abs() < 1e-12 && (c.without + 50.0).abs() < 1e-9, "{c:?}");
        // Pooled the cell is a loss: (230 / 50) against (100 / 50) CRPS per window, +130 %.
        let iv = per.intervals(200, 0, |_, _| Some("flightbert".to_string())).unwrap();
        assert_eq!(iv.costliest[&(1, 15)], c);
        assert!(per.costliest("tcfm", "constant_velocity", 1, 15.0).is_none(), "a model without rows names no flight");
    }
}
