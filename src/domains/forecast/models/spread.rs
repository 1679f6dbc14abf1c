//! The samples' spread, fitted on validation flights (`models.spread = "fitted"`): each future
//! step and feature gets the factor by which the samples' distances from their mean are scaled.
//! The factor minimises CRPS over the validation windows, so the bands it gives are as wide as
//! the errors made on flights the network did not train on (a network trained to a plateau on
//! few flights is sure of itself: its 80 % band covered about half the truth).

use super::Pos;
use crate::domains::forecast::data::wrap_lon;

/// `models.spread` of the aircraft pipeline.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Spread {
    /// As sampled (the reference).
    #[default]
    None,
    /// Scaled per step and feature by the CRPS-best factor on the validation windows.
    Fitted,
    /// Scaled per step and feature so that the central 80 % band holds 80 % of the validation
    /// windows' truth (split-conformal calibration of the ensemble's width).
    Coverage,
    /// As `coverage`, after a floor: before scaling, every window's samples are moved apart by
    /// a·z, z evenly spaced in (−1, 1) by their rank, with a at each step a multiple of the
    /// validation errors' median there, one multiple per feature (the CRPS-best of a few). Where
    /// the network is sure (level flight: samples nearly one altitude) no factor widens its
    /// samples, so a band wide enough for 80 % of all windows overwidens the rest; the floor
    /// spreads the sure ones.
    CoverageAndFloor,
}

/// `models.spread_by`: which windows are calibrated apart.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SpreadBy {
    /// One calibration for every window.
    #[default]
    All,
    /// Windows whose history holds its altitude (it spans under [`LEVEL_SPAN_FT`]) get an
    /// altitude calibration of their own, fitted on the validation windows of that kind, the
    /// others one fitted on the rest (longitude and latitude keep one for all, [`fit_apart`]):
    /// level and climbing windows need different altitude widths, and the share of level ones
    /// differs between flights (a third of the validation windows, half the test windows of
    /// the quick reference), so one width fitted on their mix misses both.
    AltitudeLevel,
}

/// `models.mean_toward`: whether each window's samples move toward constant velocity before
/// the spread is fitted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MeanToward {
    /// As sampled.
    #[default]
    None,
    /// Per step, the samples' mean m of longitude and latitude moves to c + λ·(m − c), c the
    /// constant-velocity forecast, every sample moved with it (the spread about the mean
    /// unchanged); λ in [0, 1] is the least-squares weight over the validation windows, fitted
    /// apart per class of history ([`steady_class`]: straight, steady, manoeuvring). A network
    /// that learnt on manoeuvring light aircraft departs from a straight history by about the
    /// turns it saw (on the savan and ga test windows whose last steps fly straight, its first
    /// step was 4–9× constant velocity's); where its departures carry nothing, the fit keeps
    /// constant velocity's.
    ConstantVelocity,
}

/// The steadiness classes [`MeanToward::ConstantVelocity`] fits apart: a history whose last
/// [`STEADY_STEPS`] steps change (RMS) by less than the first share of its last step flies
/// straight at one speed (a jet cruising: half of n202ga's windows, 8 % of savan + ga's
/// validation ones), under the second it is steady, above it manoeuvres.
pub const STEADY_CLASSES: [f64; 2] = [0.03, 0.1];

/// The steps a history's steadiness is judged on (2 minutes on the 30-s grid).
pub const STEADY_STEPS: usize = 4;

/// How much a history (lon, lat, altitude in metres) departs from straight, steady flight: its
/// last steps' changes, RMS, over its last step (at least 100 m); infinite for fewer than three points.
pub fn steadiness(history: &[Pos]) -> f64 {
    let n = history.len();
    if n < 3 {
        return f64::INFINITY;
    }
    let k = (n - 2).min(STEADY_STEPS);
    let lat = history[n - 1][1].to_radians().cos();
    let step = |i: usize| {
        let (a, b) = (history[i - 1], history[i]);
        [wrap_lon(b[0] - a[0]) * lat * 111.32, (b[1] - a[1]) * 110.57]
    };
    let last = step(n - 1);
    let sq: f64 = (n - k..n)
        .map(|i| {
            let (a, b) = (step(i - 1), step(i));
            (b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)
        })
        .sum();
    (sq / k as f64).sqrt() / last[0].hypot(last[1]).max(0.1)
}

/// A history's class of [`STEADY_CLASSES`]: 0 straight, 1 steady, 2 the others.
pub fn steady_class(history: &[Pos]) -> usize {
    let r = steadiness(history);
    STEADY_CLASSES.iter().position(|&c| r < c).unwrap_or(STEADY_CLASSES.len())
}

/// Per future step, the least-squares λ of [`MeanToward::ConstantVelocity`] for longitude and
/// latitude over the windows' K samples (windows × K × steps), truths and constant-velocity
/// forecasts (windows × steps), pooled over `POOL` neighbouring steps, clamped to [0, 1] (1
/// where the samples' mean never departs). The altitude keeps 1: constant velocity's altitude
/// extrapolates the last vertical rate for half an hour, and on the standard models a λ fitted
/// by squares on the climbs cost the altitude's CRPS 4–6 points (measured 2026-12-25); its
/// first step is within 1.02× of constant velocity's already (the knee).
pub fn fit_toward(samples: &[Vec<Vec<Pos>>], truth: &[Vec<Pos>], cv: &[Vec<Pos>]) -> Vec<[f64; 3]> {
    let h = truth.first().map_or(0, |t| t.len());
    // Per step and feature: Σ(m − c)(y − c) and Σ(m − c)².
    let mut sums = vec![[(0.0f64, 0.0f64); 3]; h];
    for ((ks, y), c) in samples.iter().zip(truth).zip(cv) {
        if ks.is_empty() {
            continue;
        }
        for j in 0..h {
            for f in 0..3 {
                let d = |v: f64| if f == 0 { wrap_lon(v - c[j][f]) } else { v - c[j][f] };
                let m = ks.iter().map(|s| d(s[j][f])).sum::<f64>() / ks.len() as f64;
                sums[j][f].0 += m * d(y[j][f]);
                sums[j][f].1 += m * m;
            }
        }
    }
    (0..h)
        .map(|j| {
            [0, 1, 2].map(|f| {
                let (num, den) =
                    (j.saturating_sub(POOL)..(j + POOL + 1).min(h)).fold((0.0, 0.0), |(a, b), i| (a + sums[i][f].0, b + sums[i][f].1));
                if f < 2 && den > 0.0 {
                    (num / den).clamp(0.0, 1.0)
                } else {
                    1.0
                }
            })
        })
        .collect()
}

/// Moves one window's samples (K × steps) so that their mean is c + λ·(m − c) per step and
/// feature (`lambda` empty: unchanged).
pub fn move_toward(samples: &mut [Vec<Pos>], cv: &[Pos], lambda: &[[f64; 3]]) {
    if lambda.is_empty() || samples.is_empty() {
        return;
    }
    let k = samples.len() as f64;
    for (j, (l, c)) in lambda.iter().zip(cv).enumerate() {
        for f in 0..3 {
            let d = |v: f64| if f == 0 { wrap_lon(v - c[f]) } else { v - c[f] };
            let m = samples.iter().map(|s| d(s[j][f])).sum::<f64>() / k;
            let shift = (l[f] - 1.0) * m;
            for s in samples.iter_mut() {
                s[j][f] += shift;
            }
        }
    }
}

/// The constant-velocity forecast of a history, `future` steps (the samples' reference for
/// [`MeanToward::ConstantVelocity`]).
pub fn constant_velocity(history: &[Pos], future: usize) -> Vec<Pos> {
    use super::Forecaster;
    // The grid step cancels out of a straight line drawn step by step.
    super::baselines::ConstantVelocity.forecast(history, future, 1.0, 1, 0).ok().and_then(|mut v| v.pop()).unwrap_or_default()
}

/// [`fit_toward`] per class of [`steady_class`] (straight, steady, the others); a class with
/// fewer than [`MIN_GROUP_WINDOWS`] windows takes the fit over all.
pub fn fit_toward_by_class(samples: &[Vec<Vec<Pos>>], truth: &[Vec<Pos>], histories: &[Vec<Pos>]) -> Vec<Vec<[f64; 3]>> {
    let h = truth.first().map_or(0, |t| t.len());
    let cv: Vec<Vec<Pos>> = histories.iter().map(|x| constant_velocity(x, h)).collect();
    let pooled = fit_toward(samples, truth, &cv);
    let class: Vec<usize> = histories.iter().map(|x| steady_class(x)).collect();
    (0..=STEADY_CLASSES.len())
        .map(|c| {
            let idx: Vec<usize> = (0..samples.len()).filter(|&i| class[i] == c).collect();
            if idx.len() < MIN_GROUP_WINDOWS {
                return pooled.clone();
            }
            fit_toward(&pick(samples, &idx), &pick(truth, &idx), &pick(&cv, &idx))
        })
        .collect()
}

/// The windows' items at `idx` (one kind of window, fitted apart).
fn pick<T: Clone>(v: &[T], idx: &[usize]) -> Vec<T> {
    idx.iter().map(|&i| v[i].clone()).collect()
}

/// The altitude span (ft) under which a history counts as level: ADS-B's barometric altitude
/// is quantised to 25 ft, so two steps of it.
pub const LEVEL_SPAN_FT: f64 = 50.0;

/// Fewer validation windows of one kind than this and that kind keeps the pooled calibration.
pub const MIN_GROUP_WINDOWS: usize = 30;

/// Whether a history (lon, lat, altitude in metres) holds its altitude.
pub fn is_level(history: &[Pos]) -> bool {
    let (lo, hi) = history.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p[2]), hi.max(p[2])));
    !history.is_empty() && (hi - lo) * crate::domains::forecast::metrics::FT_PER_M < LEVEL_SPAN_FT
}

/// The fitted calibration per future step and feature: the floor added before the factor
/// (empty: none).
pub type Fit = (Vec<[f64; 3]>, Vec<[f64; 3]>);

/// One window's cell (a step and feature): the samples' distances from their mean, the
/// truth's, and the samples' mean pairwise distance.
type Cell = (Vec<f64>, f64, f64);

/// The same before a floor moves the samples: their sorted distances from their mean and the
/// truth's.
type RawCell = (Vec<f64>, f64);

/// The factors tried: 1/4 … 16, 4 % apart.
fn grid() -> impl Iterator<Item = f64> {
    (-35..=70).map(|i| 1.04f64.powi(i))
}

/// The floors tried, as fractions of the median absolute validation error of the step and
/// feature (0: `coverage` alone).
const FLOORS: [f64; 6] = [0.0, 0.125, 0.25, 0.5, 1.0, 1.5];

/// The share of a feature's validation CRPS (summed over the steps) a floor must save to be kept.
const FLOOR_GAIN: f64 = 0.01;

/// The floor's offset of the sample of rank `r` of `k`: evenly spaced in (−1, 1).
fn floor_offset(r: usize, k: usize) -> f64 {
    (2 * r + 1) as f64 / k as f64 - 1.0
}

/// Steps pooled on each side of a step when fitting its factor (its neighbours' errors are
/// nearly the same draw; pooling halves the factor's noise on a few hundred windows).
const POOL: usize = 2;

/// Per future step and feature, the factor minimising the validation CRPS of `samples` (or,
/// `coverage`, the smallest whose central 80 % band holds 80 % of the truth; with a floor, per
/// feature the floor multiple whose factors holding 80 % give the least CRPS summed over the
/// steps) (windows × K × steps) against `truth` (windows × steps). Windows with fewer than two
/// samples say nothing about spread and are skipped; none at all: factors of 1.
pub fn fit(samples: &[Vec<Vec<Pos>>], truth: &[Vec<Pos>], how: Spread) -> Fit {
    let h = truth.first().map_or(0, |t| t.len());
    // Per step and feature: for each window, the samples' sorted distances from their mean and
    // the truth's (CRPS(s) = E|s·d − e| − s·E|d − d'|/2).
    let mut cells: Vec<[Vec<RawCell>; 3]> = (0..h).map(|_| [vec![], vec![], vec![]]).collect();
    for (ks, y) in samples.iter().zip(truth) {
        if ks.len() < 2 {
            continue;
        }
        for j in 0..h {
            for f in 0..3 {
                let x: Vec<f64> = ks.iter().map(|s| s[j][f]).collect();
                let m = x.iter().sum::<f64>() / x.len() as f64;
                let mut d: Vec<f64> = x.iter().map(|v| v - m).collect();
                d.sort_by(f64::total_cmp);
                cells[j][f].push((d, y[j][f] - m));
            }
        }
    }
    let floors: &[f64] = if how == Spread::CoverageAndFloor { &FLOORS } else { &[0.0] };
    // Per step and feature, for each floor tried: the validation CRPS at its factor, the floor
    // and the factor.
    let tried: Vec<[Vec<(f64, f64, f64)>; 3]> = (0..h)
        .map(|j| {
            [0, 1, 2].map(|f| {
                let pooled: Vec<&RawCell> = (j.saturating_sub(POOL)..(j + POOL + 1).min(h)).flat_map(|i| cells[i][f].iter()).collect();
                if pooled.is_empty() {
                    return vec![(0.0, 0.0, 1.0); floors.len()];
                }
                let mut errors: Vec<f64> = pooled.iter().map(|(_, e)| e.abs()).collect();
                errors.sort_by(f64::total_cmp);
                let unit = crate::engine::metrics::ensemble_quantile_sorted(&errors, 0.5);
                floors
                    .iter()
                    .map(|c| {
                        let a = c * unit;
                        let floored: Vec<Cell> = pooled
                            .iter()
                            .map(|(d, e)| {
                                let d: Vec<f64> = d.iter().enumerate().map(|(r, v)| v + a * floor_offset(r, d.len())).collect();
                                let pair = crate::engine::metrics::mean_pair_distance_sorted(&d);
                                (d, *e, pair)
                            })
                            .collect();
                        let crps = |s: f64| {
                            floored
                                .iter()
                                .map(|(d, e, pair)| d.iter().map(|v| (s * v - e).abs()).sum::<f64>() / d.len() as f64 - 0.5 * s * pair)
                                .sum::<f64>()
                        };
                        let s = match how {
                            Spread::Coverage | Spread::CoverageAndFloor => coverage_factor(&floored),
                            _ => grid().map(|s| (crps(s), s)).min_by(|a, b| a.0.total_cmp(&b.0)).map_or(1.0, |(_, s)| s),
                        };
                        (crps(s), a, s)
                    })
                    .collect()
            })
        })
        .collect();
    // One floor multiple per feature, on the CRPS summed over the steps: chosen step by step it
    // followed the noise of one validation draw (scattered steps; a floor starting at a step
    // makes the samples jump there). And a floor must pay for itself: one that saves under
    // FLOOR_GAIN of that sum is fitting noise, so the factor alone is kept.
    let chosen: [usize; 3] = [0, 1, 2].map(|f| {
        let total = |c: usize| tried.iter().map(|t| t[f][c].0).sum::<f64>();
        let best = (0..floors.len()).min_by(|&x, &y| total(x).total_cmp(&total(y))).unwrap_or(0);
        if total(best) < (1.0 - FLOOR_GAIN) * total(0) {
            best
        } else {
            0
        }
    });
    let factors = tried.iter().map(|t| [0, 1, 2].map(|f| t[f][chosen[f]].2)).collect();
    let floors =
        if how == Spread::CoverageAndFloor { tried.iter().map(|t| [0, 1, 2].map(|f| t[f][chosen[f]].1)).collect() } else { vec![] };
    (factors, floors)
}

/// As [`fit`], with the altitude's calibration fitted for the two kinds of window apart
/// (`level[i]`: window i's history holds its altitude): (the other windows' fit, the level
/// windows' fit). Longitude and latitude keep the fit over all windows in both: a level
/// history says how sure the altitude can be, not the track (measured 2026-12-24: grouped on
/// every feature, the level jets of n202ga got longitude and latitude bands too narrow). A
/// kind with fewer than [`MIN_GROUP_WINDOWS`] windows takes the pooled altitude too.
pub fn fit_apart(samples: &[Vec<Vec<Pos>>], truth: &[Vec<Pos>], level: &[bool], how: Spread) -> (Fit, Fit) {
    let pooled = fit(samples, truth, how);
    let group = |want: bool| {
        let idx: Vec<usize> = (0..samples.len()).filter(|&i| level.get(i) == Some(&want)).collect();
        let Some(own) = (idx.len() >= MIN_GROUP_WINDOWS).then(|| fit(&pick(samples, &idx), &pick(truth, &idx), how)) else {
            return pooled.clone();
        };
        // The pooled fit with this kind's altitude column (a floor on one side only: zeros on the other).
        let column = |all: &[[f64; 3]], mine: &[[f64; 3]]| -> Vec<[f64; 3]> {
            let h = all.len().max(mine.len());
            (0..h)
                .map(|j| {
                    let a = all.get(j).copied().unwrap_or([0.0; 3]);
                    [a[0], a[1], mine.get(j).map_or(0.0, |m| m[2])]
                })
                .collect()
        };
        let floors = if pooled.1.is_empty() && own.1.is_empty() { vec![] } else { column(&pooled.1, &own.1) };
        (column(&pooled.0, &own.0), floors)
    };
    (group(false), group(true))
}

/// The smallest factor of the grid whose scaled central 80 % band (the band's edges move with
/// the samples) holds at least 80 % of the truths; the largest when none does.
fn coverage_factor(cells: &[Cell]) -> f64 {
    // Per window, the band's edges as distances from the mean (sorted), before scaling.
    let edges: Vec<(f64, f64, f64)> = cells
        .iter()
        .map(|(d, e, _)| {
            let q = |p| crate::engine::metrics::ensemble_quantile_sorted(d, p);
            (q(0.1), q(0.9), *e)
        })
        .collect();
    let mut last = 1.0;
    for s in grid() {
        last = s;
        let inside = edges.iter().filter(|(lo, hi, e)| (s * lo..=s * hi).contains(e)).count();
        if inside as f64 >= 0.8 * edges.len() as f64 {
            break;
        }
    }
    last
}

/// A model's fitted spread, as its card keeps it: the factors and floors per future step and
/// feature, and those of windows whose history holds its altitude (`spread_by =
/// "altitude_level"`). Empty: as sampled (cards written before the option); no level ones:
/// every window takes the first two.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Calibration {
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub spread: Vec<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub spread_floor: Vec<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub spread_level: Vec<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub spread_floor_level: Vec<[f64; 3]>,
    /// [`MeanToward::ConstantVelocity`]'s λ per class of [`steady_class`], step and feature
    /// (empty: the samples' mean as drawn).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub toward: Vec<Vec<[f64; 3]>>,
}

impl Calibration {
    /// From the fit over all windows (or the other windows') and the level windows' (empty: none).
    pub fn new((spread, spread_floor): Fit, (spread_level, spread_floor_level): Fit) -> Self {
        Self { spread, spread_floor, spread_level, spread_floor_level, ..Self::default() }
    }

    /// Moves one window's samples toward constant velocity by the λ its `history` takes (none
    /// fitted: unchanged).
    pub fn move_mean(&self, samples: &mut [Vec<Pos>], history: &[Pos]) {
        let Some(lambda) = self.toward.get(steady_class(history)) else { return };
        // Where λ is 1 at every step (most manoeuvring windows) nothing moves: no forecast to draw.
        if samples.is_empty() || lambda.iter().all(|l| *l == [1.0; 3]) {
            return;
        }
        move_toward(samples, &constant_velocity(history, samples[0].len()), lambda);
    }

    /// Moves one window's samples (K × steps) toward constant velocity, then scales them, by the
    /// calibration its `history` takes.
    pub fn apply(&self, samples: &mut [Vec<Pos>], history: &[Pos]) {
        self.move_mean(samples, history);
        if !self.spread_level.is_empty() && is_level(history) {
            apply(samples, &self.spread_level, &self.spread_floor_level);
        } else {
            apply(samples, &self.spread, &self.spread_floor);
        }
    }
}

/// Scales one window's samples (K × steps) about their mean by `factors` (per step and
/// feature; empty: unchanged), after moving them apart by `floors` (empty: none).
pub fn apply(samples: &mut [Vec<Pos>], factors: &[[f64; 3]], floors: &[[f64; 3]]) {
    if factors.is_empty() || samples.len() < 2 {
        return;
    }
    let k = samples.len();
    let mut order: Vec<usize> = (0..k).collect();
    for (j, fac) in factors.iter().enumerate() {
        for f in 0..3 {
            let m = samples.iter().map(|s| s[j][f]).sum::<f64>() / k as f64;
            let a = floors.get(j).map_or(0.0, |fl| fl[f]);
            if a != 0.0 {
                // The floor follows the samples' order, so it never swaps two of them.
                order.sort_by(|&x, &y| samples[x][j][f].total_cmp(&samples[y][j][f]));
                for (r, &i) in order.iter().enumerate() {
                    samples[i][j][f] += a * floor_offset(r, k);
                }
            }
            for s in samples.iter_mut() {
                s[j][f] = m + fac[f] * (s[j][f] - m);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Standard normal draws (Box–Muller) from a seeded stream.
    fn normals(seed: u64) -> impl FnMut() -> f64 {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        move || {
            let (u, v): (f64, f64) = (rng.random_range(1e-12..1.0), rng.random_range(0.0..1.0));
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        }
    }

    /// Two kinds of window, one whose samples are twice too wide (level flight) and one five
    /// times too narrow (a climb), in altitude: one factor for both misses each kind's 80 % band by far;
    /// fitted apart, each kind's band holds about 80 % of its truth.
    #[test]
    fn level_and_climbing_windows_fitted_apart_are_each_calibrated() {
        let mut normal = normals(11);
        let (n, k, h) = (300, 10, 4);
        let (mut samples, mut truth, mut level) = (vec![], vec![], vec![]);
        for i in 0..n {
            let flat = i % 2 == 0;
            let (err, width) = if flat { (20.0, 40.0) } else { (500.0, 100.0) };
            truth.push((0..h).map(|_| [0.0, 0.0, 1000.0 + err * normal()]).collect::<Vec<Pos>>());
            samples.push((0..k).map(|_| (0..h).map(|_| [0.0, 0.0, 1000.0 + width * normal()]).collect()).collect::<Vec<Vec<Pos>>>());
            level.push(flat);
        }
        let coverage = |fit: &Fit, want: bool| {
            let mut inside = 0usize;
            let mut count = 0usize;
            for ((ks, y), &l) in samples.iter().zip(&truth).zip(&level) {
                if l != want {
                    continue;
                }
                let mut ks = ks.clone();
                apply(&mut ks, &fit.0, &fit.1);
                let mut x: Vec<f64> = ks.iter().map(|s| s[1][2]).collect();
                x.sort_by(f64::total_cmp);
                let q = |p| crate::engine::metrics::ensemble_quantile_sorted(&x, p);
                inside += usize::from((q(0.1)..=q(0.9)).contains(&y[1][2]));
                count += 1;
            }
            inside as f64 / count as f64
        };
        let pooled = fit(&samples, &truth, Spread::Coverage);
        let (other, flat) = fit_apart(&samples, &truth, &level, Spread::Coverage);
        // Longitude and latitude keep the pooled factors.
        assert!(other.0.iter().zip(&flat.0).zip(&pooled.0).all(|((o, f), p)| o[..2] == p[..2] && f[..2] == p[..2]));
        assert!(coverage(&pooled, true) > 0.95, "one factor overwidens the level windows: {}", coverage(&pooled, true));
        assert!(coverage(&pooled, false) < 0.70, "and leaves the climbs too narrow: {}", coverage(&pooled, false));
        for (f, want) in [(&flat, true), (&other, false)] {
            let c = coverage(f, want);
            assert!((0.72..0.9).contains(&c), "fitted apart, level = {want}: coverage {c}");
        }
        // Too few windows of a kind: it keeps the pooled fit.
        let few: Vec<bool> = (0..n).map(|i| i < MIN_GROUP_WINDOWS - 1).collect();
        assert_eq!(fit_apart(&samples, &truth, &few, Spread::Coverage).1, pooled);
        // A history is level when its altitude spans under 50 ft.
        assert!(is_level(&[[0.0, 0.0, 1000.0], [0.1, 0.0, 1000.0 + 45.0 / crate::domains::forecast::metrics::FT_PER_M]]));
        assert!(!is_level(&[[0.0, 0.0, 1000.0], [0.1, 0.0, 1000.0 + 55.0 / crate::domains::forecast::metrics::FT_PER_M]]));
    }

    /// Samples drawn 3× too narrow around a centre that errs like the truth's spread: the fitted
    /// factor widens them back to about 3, and the scaled samples' 80 % band covers about 80 %.
    #[test]
    fn a_too_narrow_ensemble_is_widened_to_its_errors() {
        let mut normal = normals(7);
        let (n, k, h) = (400, 10, 6);
        let (mut samples, mut truth) = (vec![], vec![]);
        for _ in 0..n {
            let centre: Vec<Pos> = (0..h).map(|j| [j as f64, 0.0, 100.0]).collect();
            truth.push(centre.iter().map(|c| [c[0] + normal(), c[1] + 2.0 * normal(), c[2] + 50.0 * normal()]).collect::<Vec<Pos>>());
            samples.push(
                (0..k)
                    .map(|_| {
                        centre.iter().map(|c| [c[0] + normal() / 3.0, c[1] + 2.0 * normal() / 3.0, c[2] + 50.0 * normal() / 3.0]).collect()
                    })
                    .collect::<Vec<Vec<Pos>>>(),
            );
        }
        let fac = fit(&samples, &truth, Spread::Fitted).0;
        let conformal = fit(&samples, &truth, Spread::Coverage).0;
        assert!(conformal.iter().flatten().all(|v| (2.3..4.0).contains(v)), "{conformal:?}");
        assert_eq!(fac.len(), h);
        for (j, f) in fac.iter().enumerate() {
            for v in f {
                assert!((2.3..4.0).contains(v), "step {j}: factor {v} (3 expected)");
            }
        }
        let mut inside = 0usize;
        for (ks, y) in samples.iter_mut().zip(&truth) {
            apply(ks, &fac, &[]);
            let mut x: Vec<f64> = ks.iter().map(|s| s[3][1]).collect();
            x.sort_by(f64::total_cmp);
            let (lo, hi) =
                (crate::engine::metrics::ensemble_quantile_sorted(&x, 0.1), crate::engine::metrics::ensemble_quantile_sorted(&x, 0.9));
            inside += (lo..=hi).contains(&y[3][1]) as usize;
        }
        let cover = inside as f64 / n as f64;
        assert!((0.68..0.86).contains(&cover), "80 % band covers {cover}");
        // Already calibrated samples keep a factor near 1.
        let fac1 = fit(&samples, &truth, Spread::Fitted).0;
        assert!(fac1.iter().flatten().all(|v| (0.8..1.25).contains(v)), "{fac1:?}");
    }

    /// Half the windows sure of themselves (samples a fifth as wide) yet erring like the rest,
    /// as level flight before a climb: the floor spreads them, so on fresh windows of the same
    /// kind the band still holds about 80 % and the CRPS is lower than with the factor alone.
    #[test]
    fn a_floor_spreads_the_windows_a_factor_cannot() {
        let mut normal = normals(11);
        let (k, h) = (10, 3);
        let mut draw = |n: usize| {
            let (mut samples, mut truth) = (vec![], vec![]);
            for w in 0..n {
                let width = if w % 2 == 0 { 0.2 } else { 1.0 };
                truth.push((0..h).map(|_| [normal(), normal(), normal()]).collect::<Vec<Pos>>());
                samples.push((0..k).map(|_| (0..h).map(|_| [0.0; 3].map(|_| width * normal())).collect()).collect::<Vec<Vec<Pos>>>());
            }
            (samples, truth)
        };
        let (fit_s, fit_t) = draw(600);
        let (mut test_a, test_t) = draw(600);
        let mut test_b = test_a.clone();
        let (fac, floors) = fit(&fit_s, &fit_t, Spread::CoverageAndFloor);
        assert_eq!(floors.len(), h);
        assert!(floors.iter().flatten().all(|a| *a > 0.0), "a floor is fitted: {floors:?}");
        let (fac0, none) = fit(&fit_s, &fit_t, Spread::Coverage);
        assert!(none.is_empty());
        let score = |samples: &mut [Vec<Vec<Pos>>], factors: &[[f64; 3]], floors: &[[f64; 3]]| {
            let (mut crps, mut inside, mut n) = (0.0, 0usize, 0usize);
            for (ks, y) in samples.iter_mut().zip(&test_t) {
                apply(ks, factors, floors);
                for j in 0..h {
                    for f in 0..3 {
                        let mut x: Vec<f64> = ks.iter().map(|s| s[j][f]).collect();
                        crps += crate::engine::metrics::crps(&mut x, y[j][f]);
                        let q = |p| crate::engine::metrics::ensemble_quantile_sorted(&x, p);
                        inside += (q(0.1)..=q(0.9)).contains(&y[j][f]) as usize;
                        n += 1;
                    }
                }
            }
            (crps / n as f64, inside as f64 / n as f64)
        };
        let (crps_floor, cover_floor) = score(&mut test_a, &fac, &floors);
        let (crps_factor, cover_factor) = score(&mut test_b, &fac0, &[]);
        assert!((0.74..0.86).contains(&cover_floor), "80 % band with the floor covers {cover_floor}");
        assert!((0.74..0.86).contains(&cover_factor), "80 % band with the factor covers {cover_factor}");
        assert!(crps_floor < 0.95 * crps_factor, "CRPS {crps_floor} with the floor against {crps_factor}");
        // The floor keeps each window's samples in their order.
        let mut one = vec![vec![[0.0, 0.0, 3.0]], vec![[1.0, 0.0, 2.0]], vec![[2.0, 0.0, 1.0]]];
        apply(&mut one, &[[1.0; 3]], &[[3.0; 3]]);
        assert!(one[0][0][0] < one[1][0][0] && one[1][0][0] < one[2][0][0]);
        assert!(one[0][0][2] > one[1][0][2] && one[1][0][2] > one[2][0][2]);
        assert_eq!(one.iter().map(|s| s[0][1]).sum::<f64>(), 0.0, "the mean stays: {one:?}");
    }

    /// The floor is one decision per feature over all steps: a feature whose sure windows it
    /// spreads gets it at every step, as one share of each step's errors; features whose
    /// samples are already the truth's quantiles get none at any step (chosen step by step,
    /// one validation draw's noise put floors on scattered steps, and a sample's offset jumped
    /// where one started).
    #[test]
    fn one_floor_decision_per_feature_over_all_steps() {
        let mut normal = normals(5);
        let (n, k, h) = (400, 10, 12);
        // The standard normal's quantiles at (2r + 1)/2K, read off a large sorted sample.
        let mut big: Vec<f64> = (0..200_000).map(|_| normal()).collect();
        big.sort_by(f64::total_cmp);
        let q: Vec<f64> = (0..k).map(|r| big[(2 * r + 1) * big.len() / (2 * k)]).collect();
        let scale = |j: usize| 1.0 + j as f64 / 4.0;
        let (mut samples, mut truth) = (vec![], vec![]);
        for w in 0..n {
            // Longitude: half the windows five times too sure; latitude and altitude: the
            // samples are the truth's quantiles.
            let width = if w % 2 == 0 { 0.2 } else { 1.0 };
            truth.push((0..h).map(|j| [0.0; 3].map(|_| scale(j) * normal())).collect::<Vec<Pos>>());
            samples.push(
                (0..k).map(|r| (0..h).map(|j| [width, 1.0, 1.0].map(|wf| wf * scale(j) * q[r])).collect()).collect::<Vec<Vec<Pos>>>(),
            );
        }
        let (_, floors) = fit(&samples, &truth, Spread::CoverageAndFloor);
        assert_eq!(floors.len(), h);
        assert!(floors.iter().all(|a| a[0] > 0.0), "the longitude floor at every step: {floors:?}");
        assert!(floors.iter().all(|a| a[1] == 0.0 && a[2] == 0.0), "no floor on calibrated features: {floors:?}");
        // One multiple: the floor grows with the step's errors as one share of them.
        let ratio: Vec<f64> = floors.iter().enumerate().map(|(j, a)| a[0] / scale(j)).collect();
        let (lo, hi) = ratio.iter().fold((f64::MAX, 0.0f64), |(l, u), r| (l.min(*r), u.max(*r)));
        assert!(hi < 1.5 * lo, "one share of the errors at every step: {ratio:?}");
    }

    #[test]
    fn one_sample_or_no_factors_leave_samples_as_they_are() {
        let mut one = vec![vec![[1.0, 2.0, 3.0]]];
        apply(&mut one, &[[5.0; 3]], &[[1.0; 3]]);
        assert_eq!(one, vec![vec![[1.0, 2.0, 3.0]]]);
        let mut two = vec![vec![[0.0; 3]], vec![[2.0; 3]]];
        apply(&mut two, &[], &[]);
        assert_eq!(two[1], vec![[2.0; 3]]);
        apply(&mut two, &[[2.0, 1.0, 0.0]], &[]);
        assert_eq!((two[0][0], two[1][0]), ([-1.0, 0.0, 1.0], [3.0, 2.0, 1.0]));
        assert_eq!(fit(&[one], &[vec![[0.0; 3]]], Spread::Fitted), (vec![[1.0; 3]], vec![]));
    }

    /// A history flown at `speed` (degrees of latitude per step) with a turn of `turn` radians
    /// per step, going north from 50° N.
    fn flown(speed: f64, turn: f64, n: usize) -> Vec<Pos> {
        let (mut p, mut heading) = ([5.0, 50.0, 3000.0], 0.0f64);
        (0..n)
            .map(|_| {
                heading += turn;
                p = [p[0] + speed * heading.sin() / 50f64.to_radians().cos(), p[1] + speed * heading.cos(), p[2]];
                p
            })
            .collect()
    }

    #[test]
    fn straight_steady_and_turning_histories_fall_in_their_classes() {
        assert_eq!(steady_class(&flown(0.02, 0.0, 10)), 0, "straight at one speed");
        assert_eq!(steady_class(&flown(0.06, 0.0, 10)), 0, "a jet's speed is no matter");
        assert!(steadiness(&flown(0.02, 0.05, 10)) > 0.03 && steady_class(&flown(0.02, 0.05, 10)) == 1, "a gentle turn");
        assert_eq!(steady_class(&flown(0.02, 0.3, 10)), 2, "a tight turn");
        assert_eq!(steady_class(&flown(0.02, 0.0, 2)), 2, "too short to tell");
        // Flying east across the antimeridian is as straight.
        let wrapped: Vec<Pos> = (0..10).map(|i| [(179.93 + 0.02 * i as f64 + 180.0).rem_euclid(360.0) - 180.0, 50.0, 3000.0]).collect();
        assert!(wrapped[0][0] > 179.0 && wrapped[9][0] < -179.0);
        assert_eq!(steady_class(&wrapped), 0);
    }

    /// Truths that fly constant velocity and samples whose mean departs by noise: λ near 0, and
    /// moved, the samples' mean is constant velocity's with the samples' spread kept. Samples
    /// whose mean departs as the truth does: λ near 1, nothing moves.
    #[test]
    fn the_mean_moves_toward_constant_velocity_by_what_its_departures_are_worth() {
        let mut normal = normals(5);
        let (n, k, h) = (200, 6, 3);
        let cv: Vec<Vec<Pos>> = (0..n).map(|i| (0..h).map(|j| [i as f64 * 0.01, 40.0 + j as f64 * 0.1, 1000.0]).collect()).collect();
        let noisy: Vec<Vec<Vec<Pos>>> = cv
            .iter()
            .map(|c| {
                let shift = [0.05 * normal(), 0.05 * normal(), 30.0 * normal()];
                (0..k).map(|_| c.iter().map(|p| [p[0] + shift[0] + 0.01 * normal(), p[1] + shift[1], p[2] + shift[2]]).collect()).collect()
            })
            .collect();
        let lambda = fit_toward(&noisy, &cv, &cv);
        assert!(lambda.iter().all(|l| l[0] < 0.05 && l[1] < 0.05 && l[2] == 1.0), "the altitude is left as drawn: {lambda:?}");
        let mut moved = noisy[0].clone();
        move_toward(&mut moved, &cv[0], &lambda);
        let mean = |ks: &[Vec<Pos>], j: usize, f: usize| ks.iter().map(|s| s[j][f]).sum::<f64>() / ks.len() as f64;
        for j in 0..h {
            for f in 0..3 {
                let (before, after) = (mean(&noisy[0], j, f) - cv[0][j][f], mean(&moved, j, f) - cv[0][j][f]);
                assert!((after - lambda[j][f] * before).abs() < 1e-9, "the mean moves to c + λ(m − c)");
            }
            let spread = |ks: &[Vec<Pos>]| ks[0][j][0] - ks[1][j][0];
            assert!((spread(&moved) - spread(&noisy[0])).abs() < 1e-12, "every sample moves with the mean");
        }
        // The truth departs from constant velocity, and the samples' mean knows how.
        let truth: Vec<Vec<Pos>> = noisy.iter().map(|ks| (0..h).map(|j| [0, 1, 2].map(|f| mean(ks, j, f))).collect()).collect();
        let lambda = fit_toward(&noisy, &truth, &cv);
        assert!(lambda.iter().flatten().all(|l| *l > 0.99), "{lambda:?}");
        // By class: the straight histories' samples are noise, the others' departures real.
        let straight = flown(0.02, 0.0, 10);
        let turning = flown(0.02, 0.3, 10);
        let hist: Vec<Vec<Pos>> = (0..n).map(|i| if i % 2 == 0 { straight.clone() } else { turning.clone() }).collect();
        let cvs: Vec<Vec<Pos>> = hist.iter().map(|x| constant_velocity(x, h)).collect();
        let samples: Vec<Vec<Vec<Pos>>> = cvs
            .iter()
            .map(|c| {
                let shift = [0.05 * normal(), 0.05 * normal(), 0.0];
                (0..k).map(|_| c.iter().map(|p| [p[0] + shift[0], p[1] + shift[1], p[2]]).collect()).collect()
            })
            .collect();
        let truth: Vec<Vec<Pos>> =
            samples.iter().zip(&cvs).enumerate().map(|(i, (ks, c))| if i % 2 == 0 { c.clone() } else { ks[0].clone() }).collect();
        let by = fit_toward_by_class(&samples, &truth, &hist);
        assert_eq!(by.len(), STEADY_CLASSES.len() + 1);
        assert!(by[0].iter().all(|l| l[0] < 0.05 && l[1] < 0.05) && by[2].iter().all(|l| l[0] > 0.99 && l[1] > 0.99), "{by:?}");
        assert_eq!(by[1], fit_toward(&samples, &truth, &cvs), "a class without windows takes the fit over all");
        let cal = Calibration { toward: by, ..Calibration::default() };
        let mut one = samples[0].clone();
        cal.move_mean(&mut one, &hist[0]);
        for j in 0..h {
            let (before, after) = (mean(&samples[0], j, 1) - cvs[0][j][1], mean(&one, j, 1) - cvs[0][j][1]);
            assert!(after.abs() <= 0.05 * before.abs() + 1e-12, "a straight history's samples fly constant velocity: {after} of {before}");
        }
    }
}
