//! The samples' spread, fitted on validation flights (`models.spread = "fitted"`): each future
//! step and feature gets the factor by which the samples' distances from their mean are scaled.
//! The factor minimises CRPS over the validation windows, so the bands it gives are as wide as
//! the errors made on flights the network did not train on (a network trained to a plateau on
//! few flights is sure of itself: its 80 % band covered about half the truth).

use super::Pos;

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
}

/// One window's cell (a step and feature): the samples' distances from their mean, the
/// truth's, and the samples' mean pairwise distance.
type Cell = (Vec<f64>, f64, f64);

/// The factors tried: 1/4 … 16, 4 % apart.
fn grid() -> impl Iterator<Item = f64> {
    (-35..=70).map(|i| 1.04f64.powi(i))
}

/// Steps pooled on each side of a step when fitting its factor (its neighbours' errors are
/// nearly the same draw; pooling halves the factor's noise on a few hundred windows).
const POOL: usize = 2;

/// Per future step and feature, the factor minimising the validation CRPS of `samples` (or,
/// `coverage`, the smallest whose central 80 % band holds 80 % of the truth)
/// (windows × K × steps) against `truth` (windows × steps). Windows with fewer than two
/// samples say nothing about spread and are skipped; none at all: factors of 1.
pub fn fit(samples: &[Vec<Vec<Pos>>], truth: &[Vec<Pos>], how: Spread) -> Vec<[f64; 3]> {
    let h = truth.first().map_or(0, |t| t.len());
    // Per step and feature: for each window, the samples' distances from their mean, the
    // truth's, and the mean pairwise distance (CRPS(s) = E|s·d − e| − s·E|d − d'|/2).
    let mut cells: Vec<[Vec<Cell>; 3]> = (0..h).map(|_| [vec![], vec![], vec![]]).collect();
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
                let pair = crate::engine::metrics::mean_pair_distance_sorted(&d);
                cells[j][f].push((d, y[j][f] - m, pair));
            }
        }
    }
    (0..h)
        .map(|j| {
            [0, 1, 2].map(|f| {
                let pooled: Vec<&Cell> = (j.saturating_sub(POOL)..(j + POOL + 1).min(h)).flat_map(|i| cells[i][f].iter()).collect();
                if pooled.is_empty() {
                    return 1.0;
                }
                if how == Spread::Coverage {
                    return coverage_factor(&pooled);
                }
                let crps = |s: f64| {
                    pooled
                        .iter()
                        .map(|(d, e, pair)| d.iter().map(|v| (s * v - e).abs()).sum::<f64>() / d.len() as f64 - 0.5 * s * pair)
                        .sum::<f64>()
                };
                grid().map(|s| (crps(s), s)).min_by(|a, b| a.0.total_cmp(&b.0)).map_or(1.0, |(_, s)| s)
            })
        })
        .collect()
}

/// The smallest factor of the grid whose scaled central 80 % band (the band's edges move with
/// the samples) holds at least 80 % of the truths; the largest when none does.
fn coverage_factor(cells: &[&Cell]) -> f64 {
    // Per window, the band's edges as distances from the mean, before scaling.
    let edges: Vec<(f64, f64, f64)> = cells
        .iter()
        .map(|(d, e, _)| {
            let mut x = d.clone();
            x.sort_by(f64::total_cmp);
            let q = |p| crate::engine::metrics::ensemble_quantile_sorted(&x, p);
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

/// Scales one window's samples (K × steps) about their mean by `factors` (per step and
/// feature; empty: unchanged).
pub fn apply(samples: &mut [Vec<Pos>], factors: &[[f64; 3]]) {
    if factors.is_empty() || samples.len() < 2 {
        return;
    }
    let k = samples.len() as f64;
    for (j, fac) in factors.iter().enumerate() {
        for f in 0..3 {
            let m = samples.iter().map(|s| s[j][f]).sum::<f64>() / k;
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

    /// Samples drawn 3× too narrow around a centre that errs like the truth's spread: the fitted
    /// factor widens them back to about 3, and the scaled samples' 80 % band covers about 80 %.
    #[test]
    fn a_too_narrow_ensemble_is_widened_to_its_errors() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut normal = move || {
            let (u, v): (f64, f64) = (rng.random_range(1e-12..1.0), rng.random_range(0.0..1.0));
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        };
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
        let fac = fit(&samples, &truth, Spread::Fitted);
        let conformal = fit(&samples, &truth, Spread::Coverage);
        assert!(conformal.iter().flatten().all(|v| (2.3..4.0).contains(v)), "{conformal:?}");
        assert_eq!(fac.len(), h);
        for (j, f) in fac.iter().enumerate() {
            for v in f {
                assert!((2.3..4.0).contains(v), "step {j}: factor {v} (3 expected)");
            }
        }
        let mut inside = 0usize;
        for (ks, y) in samples.iter_mut().zip(&truth) {
            apply(ks, &fac);
            let mut x: Vec<f64> = ks.iter().map(|s| s[3][1]).collect();
            x.sort_by(f64::total_cmp);
            let (lo, hi) =
                (crate::engine::metrics::ensemble_quantile_sorted(&x, 0.1), crate::engine::metrics::ensemble_quantile_sorted(&x, 0.9));
            inside += (lo..=hi).contains(&y[3][1]) as usize;
        }
        let cover = inside as f64 / n as f64;
        assert!((0.68..0.86).contains(&cover), "80 % band covers {cover}");
        // Already calibrated samples keep a factor near 1.
        let fac1 = fit(&samples, &truth, Spread::Fitted);
        assert!(fac1.iter().flatten().all(|v| (0.8..1.25).contains(v)), "{fac1:?}");
    }

    #[test]
    fn one_sample_or_no_factors_leave_samples_as_they_are() {
        let mut one = vec![vec![[1.0, 2.0, 3.0]]];
        apply(&mut one, &[[5.0; 3]]);
        assert_eq!(one, vec![vec![[1.0, 2.0, 3.0]]]);
        let mut two = vec![vec![[0.0; 3]], vec![[2.0; 3]]];
        apply(&mut two, &[]);
        assert_eq!(two[1], vec![[2.0; 3]]);
        apply(&mut two, &[[2.0, 1.0, 0.0]]);
        assert_eq!((two[0][0], two[1][0]), ([-1.0, 0.0, 1.0], [3.0, 2.0, 1.0]));
        assert_eq!(fit(&[one], &[vec![[0.0; 3]]], Spread::Fitted), vec![[1.0; 3]]);
    }
}
