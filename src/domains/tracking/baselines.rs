//! The tracking baselines: constant velocity from the last two detections, and a particle
//! filter that uses the same detections, the map (the mountain blocks particles) and the known
//! hideout (a share of the particles head for it). Both return positions in map cells.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::dataset::{denormalise, TrackWindow, HORIZON};
use super::world::{in_mountain, MAX_STEPS, SIZE};

/// The window's detections as (minutes before the start, x, y) in cells, oldest first.
fn detections(w: &TrackWindow) -> Vec<(f64, f64, f64)> {
    w.detections.iter().map(|d| ((d[0] as f64 * MAX_STEPS as f64).round(), denormalise(d[1] as f64), denormalise(d[2] as f64))).collect()
}

fn clip(v: f64) -> f64 {
    v.clamp(0.0, (SIZE - 1) as f64)
}

/// Constant velocity: the displacement between the last two detections per minute, carried on
/// from the last one (standing still with a single detection).
pub fn constant_velocity(w: &TrackWindow) -> Vec<[f64; 2]> {
    let d = detections(w);
    let (ago, x, y) = *d.last().expect("the start is always a detection");
    let (vx, vy) = match d.len() {
        0 | 1 => (0.0, 0.0),
        n => {
            let (ago0, x0, y0) = d[n - 2];
            let dt = (ago0 - ago).max(1.0);
            ((x - x0) / dt, (y - y0) / dt)
        }
    };
    (0..HORIZON).map(|j| [clip(x + vx * (ago + j as f64)), clip(y + vy * (ago + j as f64))]).collect()
}

#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ParticleFilterConfig {
    pub particles: usize,
    /// Std of the heading change per minute (rad).
    pub heading_noise: f64,
    /// Std of the speed change per minute (cells/min).
    pub speed_noise: f64,
    /// Share of particles that head for the known hideout.
    pub hideout_share: f64,
    /// Std of the detection likelihood (cells): detections are exact, this only keeps weights finite.
    pub detection_sigma: f64,
}

impl Default for ParticleFilterConfig {
    fn default() -> Self {
        Self { particles: 300, heading_noise: 0.08, speed_noise: 0.3, hideout_share: 0.25, detection_sigma: 25.0 }
    }
}

#[derive(Clone, Copy)]
struct Particle {
    x: f64,
    y: f64,
    heading: f64,
    speed: f64,
    to_hideout: bool,
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

impl Particle {
    fn step(&mut self, cfg: &ParticleFilterConfig, hideout: (f64, f64), rng: &mut ChaCha8Rng) {
        self.heading += cfg.heading_noise * normal(rng);
        if self.to_hideout {
            let want = (hideout.1 - self.y).atan2(hideout.0 - self.x);
            let diff = (want - self.heading).sin().atan2((want - self.heading).cos());
            self.heading += 0.2 * diff;
        }
        self.speed = (self.speed + cfg.speed_noise * normal(rng)).clamp(0.0, super::sim::FUGITIVE_MAX_SPEED);
        let (nx, ny) = (clip(self.x + self.speed * self.heading.cos()), clip(self.y + self.speed * self.heading.sin()));
        if in_mountain(nx.round() as i32, ny.round() as i32) {
            self.heading += std::f64::consts::FRAC_PI_2 * if rng.random::<bool>() { 1.0 } else { -1.0 };
        } else {
            self.x = nx;
            self.y = ny;
        }
    }
}

/// K particle trajectories over the horizon (index 0 = the start), filtered through the window's
/// detections from the oldest one.
pub fn particle_filter(w: &TrackWindow, k: usize, cfg: &ParticleFilterConfig, seed: u64) -> Vec<Vec<[f64; 2]>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let d = detections(w);
    let [hx, hy] = w.known_hideout();
    let hideout = (hx, hy);
    let (ago0, x0, y0) = d[0];
    let n = cfg.particles.max(k).max(1);
    let mut ps: Vec<Particle> = (0..n)
        .map(|_| Particle {
            x: x0,
            y: y0,
            heading: rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
            speed: rng.random_range(0.0..super::sim::FUGITIVE_MAX_SPEED),
            to_hideout: rng.random::<f64>() < cfg.hideout_share,
        })
        .collect();
    let mut next = 1;
    let mut ago = ago0;
    while ago > 0.0 {
        ago -= 1.0;
        for p in ps.iter_mut() {
            p.step(cfg, hideout, &mut rng);
        }
        while next < d.len() && d[next].0 >= ago {
            let (_, dx, dy) = d[next];
            let w: Vec<f64> = ps
                .iter()
                .map(|p| (-((p.x - dx).powi(2) + (p.y - dy).powi(2)) / (2.0 * cfg.detection_sigma.powi(2))).exp() + 1e-300)
                .collect();
            ps = resample(&ps, &w, &mut rng);
            for p in ps.iter_mut() {
                // The detection is exact: particles keep their motion and move onto it.
                p.x = dx;
                p.y = dy;
            }
            next += 1;
        }
    }
    let chosen: Vec<Particle> = (0..k).map(|i| ps[i * ps.len() / k.max(1)]).collect();
    chosen
        .into_iter()
        .map(|mut p| {
            let mut traj = Vec::with_capacity(HORIZON);
            for j in 0..HORIZON {
                if j > 0 {
                    p.step(cfg, hideout, &mut rng);
                }
                traj.push([p.x, p.y]);
            }
            traj
        })
        .collect()
}

/// Systematic resampling.
fn resample(ps: &[Particle], w: &[f64], rng: &mut ChaCha8Rng) -> Vec<Particle> {
    let total: f64 = w.iter().sum();
    let n = ps.len();
    let u0: f64 = rng.random::<f64>() / n as f64;
    let mut out = Vec::with_capacity(n);
    let (mut acc, mut i) = (w[0] / total, 0);
    for m in 0..n {
        let u = u0 + m as f64 / n as f64;
        while u > acc && i + 1 < n {
            i += 1;
            acc += w[i] / total;
        }
        out.push(ps[i]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::super::dataset::normalise;
    use super::*;

    fn window(dets: &[(f64, f64, f64)]) -> TrackWindow {
        TrackWindow {
            window_id: "w".into(),
            split: "test".into(),
            seed: 0,
            start: 100,
            future: vec![[0.0; 2]; HORIZON],
            detections: dets
                .iter()
                .map(|&(ago, x, y)| [(ago / MAX_STEPS as f64) as f32, normalise(x) as f32, normalise(y) as f32])
                .collect(),
            global: [0.1, 0.1, 0.02],
        }
    }

    #[test]
    fn constant_velocity_carries_the_last_two_detections_on() {
        let w = window(&[(20.0, 1000.0, 1000.0), (10.0, 950.0, 1000.0)]);
        let p = constant_velocity(&w);
        // 5 cells/min west; index 0 is 10 minutes after the last detection.
        assert!((p[0][0] - 900.0).abs() < 0.5 && (p[0][1] - 1000.0).abs() < 0.5, "{:?}", p[0]);
        assert!((p[119][0] - (950.0 - 5.0 * 129.0)).abs() < 0.5);
    }

    #[test]
    fn particle_filter_follows_consistent_detections() {
        // A fugitive walking 6 cells/min east, seen every 10 minutes.
        let dets: Vec<(f64, f64, f64)> = (0..8).map(|i| (70.0 - 10.0 * i as f64, 400.0 + 60.0 * i as f64, 700.0)).collect();
        let w = window(&dets);
        let samples = particle_filter(&w, 30, &ParticleFilterConfig::default(), 1);
        assert_eq!(samples.len(), 30);
        let mean = |j: usize| samples.iter().map(|s| s[j][0]).sum::<f64>() / 30.0;
        // At the start (index 0) the truth is at x = 820; after 30 min near 1000.
        assert!((mean(0) - 820.0).abs() < 40.0, "{}", mean(0));
        assert!(mean(30) > mean(0) + 60.0, "particles keep moving east: {} → {}", mean(0), mean(30));
    }
}
