//! Constant-velocity and constant-velocity-Kalman extrapolation.

use geo::{Bearing, Destination, Distance, Geodesic, Point};
use serde::{Deserialize, Serialize};

use super::{Forecaster, Pos};

/// Straight line from the last point along its last track (geodesic), at the ground speed and
/// vertical rate of the last step (traffic's `StraightLinePredict` averages the last 20 s;
/// on a 30-s grid the last step is the closest match).
pub struct ConstantVelocity;

impl Forecaster for ConstantVelocity {
    fn name(&self) -> String {
        "constant_velocity".into()
    }
    fn deterministic(&self) -> bool {
        true
    }

    fn forecast(&self, h: &[Pos], future: usize, step_s: f64, _k: usize, _seed: u64) -> anyhow::Result<Vec<Vec<Pos>>> {
        let n = h.len();
        if n < 2 {
            return Ok(vec![vec![h.last().copied().unwrap_or([0.0; 3]); future]]);
        }
        let (a, b) = (Point::new(h[n - 2][0], h[n - 2][1]), Point::new(h[n - 1][0], h[n - 1][1]));
        let speed = Geodesic.distance(a, b) / step_s;
        let track = Geodesic.bearing(a, b);
        let vr = (h[n - 1][2] - h[n - 2][2]) / step_s;
        let out = (1..=future)
            .map(|j| {
                let dt = j as f64 * step_s;
                let p = Geodesic.destination(b, track, speed * dt);
                [p.x(), p.y(), h[n - 1][2] + vr * dt]
            })
            .collect();
        Ok(vec![out])
    }
}

/// Noise of the constant-velocity Kalman filter (white-noise acceleration model).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct KalmanConfig {
    /// Horizontal acceleration noise, m/s².
    pub accel_h: f64,
    /// Vertical acceleration noise, m/s².
    pub accel_v: f64,
    /// Position measurement noise, m (horizontal / vertical).
    pub meas_h: f64,
    pub meas_v: f64,
}

impl Default for KalmanConfig {
    fn default() -> Self {
        Self { accel_h: 0.3, accel_v: 0.1, meas_h: 30.0, meas_v: 15.0 }
    }
}

/// Constant-velocity Kalman filter run over the history in an azimuthal equidistant plane
/// centred on the last history point (geodesic distance and bearing from it are exact, so a
/// straight forecast from the centre is a geodesic, like the constant-velocity baseline),
/// then predicted forward without updates. The three axes are independent under this model,
/// so each is a 2-state (position, velocity) filter.
pub struct KalmanCv(pub KalmanConfig);

/// (position, velocity) mean and 2×2 covariance [pp, pv, vv].
#[derive(Clone, Copy)]
struct Axis {
    x: [f64; 2],
    p: [f64; 3],
}

impl Axis {
    fn new(z: f64, r: f64) -> Self {
        Self { x: [z, 0.0], p: [r * r, 0.0, 1e4] }
    }
    fn predict(&mut self, dt: f64, q: f64) {
        let [pp, pv, vv] = self.p;
        self.x = [self.x[0] + dt * self.x[1], self.x[1]];
        self.p = [pp + 2.0 * dt * pv + dt * dt * vv + q * dt.powi(3) / 3.0, pv + dt * vv + q * dt * dt / 2.0, vv + q * dt];
    }
    fn update(&mut self, z: f64, r: f64) {
        let [pp, pv, vv] = self.p;
        let s = pp + r * r;
        let (k0, k1) = (pp / s, pv / s);
        let y = z - self.x[0];
        self.x = [self.x[0] + k0 * y, self.x[1] + k1 * y];
        self.p = [(1.0 - k0) * pp, (1.0 - k0) * pv, vv - k1 * pv];
    }
}

impl Forecaster for KalmanCv {
    fn name(&self) -> String {
        "kalman_cv".into()
    }
    fn deterministic(&self) -> bool {
        true
    }

    fn forecast(&self, h: &[Pos], future: usize, step_s: f64, _k: usize, _seed: u64) -> anyhow::Result<Vec<Vec<Pos>>> {
        let c = self.0;
        let Some(last) = h.last() else { return Ok(vec![vec![[0.0; 3]; future]]) };
        let centre = Point::new(last[0], last[1]);
        let enu = |p: &Pos| {
            let q = Point::new(p[0], p[1]);
            let d = Geodesic.distance(centre, q);
            let az = if d > 0.0 { Geodesic.bearing(centre, q).to_radians() } else { 0.0 };
            [d * az.sin(), d * az.cos(), p[2]]
        };
        let q = [c.accel_h * c.accel_h, c.accel_h * c.accel_h, c.accel_v * c.accel_v];
        let r = [c.meas_h, c.meas_h, c.meas_v];
        let first = enu(&h[0]);
        let mut ax: Vec<Axis> = (0..3).map(|i| Axis::new(first[i], r[i])).collect();
        for p in &h[1..] {
            let z = enu(p);
            for i in 0..3 {
                ax[i].predict(step_s, q[i]);
                ax[i].update(z[i], r[i]);
            }
        }
        let out = (0..future)
            .map(|_| {
                for (i, a) in ax.iter_mut().enumerate() {
                    a.predict(step_s, q[i]);
                }
                let (x, y) = (ax[0].x[0], ax[1].x[0]);
                let p = Geodesic.destination(centre, x.atan2(y).to_degrees().rem_euclid(360.0), x.hypot(y));
                [p.x(), p.y(), ax[2].x[0]]
            })
            .collect();
        Ok(vec![out])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A straight, steady climb sampled every 30 s (east-north-east at 120 m/s, +5 m/s).
    fn straight(n: usize) -> Vec<Pos> {
        let start = Point::new(6.77, 43.21);
        (0..n)
            .map(|i| {
                let p = Geodesic.destination(start, 70.0, 120.0 * 30.0 * i as f64);
                [p.x(), p.y(), 3000.0 + 5.0 * 30.0 * i as f64]
            })
            .collect()
    }

    #[test]
    fn both_baselines_continue_a_straight_steady_track() {
        let all = straight(70);
        let (h, truth) = (&all[..10], &all[10..]);
        for m in [&ConstantVelocity as &dyn Forecaster, &KalmanCv(KalmanConfig::default())] {
            let f = &m.forecast(h, 60, 30.0, 1, 0).unwrap()[0];
            assert_eq!(f.len(), 60);
            let end = Geodesic.distance(Point::new(f[59][0], f[59][1]), Point::new(truth[59][0], truth[59][1]));
            assert!(end < 500.0, "{}: 30-min error {end} m on a straight line", m.name());
            assert!((f[59][2] - truth[59][2]).abs() < 30.0, "{}: alt {} vs {}", m.name(), f[59][2], truth[59][2]);
            let first = Geodesic.distance(Point::new(f[0][0], f[0][1]), Point::new(truth[0][0], truth[0][1]));
            assert!(first < 50.0, "{}: first step {first} m", m.name());
        }
    }

    #[test]
    fn baselines_cross_the_antimeridian() {
        let wrap = |x: f64| (x + 180.0).rem_euclid(360.0) - 180.0;
        let h: Vec<Pos> = (0..10).map(|i| [wrap(179.95 + 0.01 * i as f64), 0.0, 1000.0]).collect();
        for m in [&ConstantVelocity as &dyn Forecaster, &KalmanCv(KalmanConfig::default())] {
            let f = &m.forecast(&h, 5, 30.0, 1, 0).unwrap()[0];
            assert!(f.iter().all(|p| p[0] > -180.0 && p[0] < -179.8), "{}: {f:?}", m.name());
            assert!(f.windows(2).all(|w| w[1][0] > w[0][0]), "{}: still heading east: {f:?}", m.name());
            assert!((f[0][0] - wrap(180.05)).abs() < 1e-3, "{}: {f:?}", m.name());
        }
    }
}
