//! What the forecast U-Net generates and is conditioned on: the target transform (positions,
//! displacements or increments, scaled per step; the altitude's knee), the history channels,
//! the optional pinned clock, and the aircraft windows as the trainer's [`WindowSet`].

use anyhow::Result;
use serde::{Deserialize, Serialize};

use crate::domains::forecast::data::{Normalisation, Window};
use crate::engine::models::train::{clock_value, quantile99, WindowSet};
use crate::engine::models::unet::UnetConfig;

/// `models.target` of the aircraft pipeline (serde names as in the config files; an unknown
/// name is an error): see [`TargetTransform`].
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum TargetKind {
    /// The reference: normalised positions.
    Absolute,
    /// Displacement from the last history point, scaled per step.
    Relative,
    /// Displacement from the constant-velocity extrapolation of the last history points.
    Residual,
    /// Each step's displacement from the step before (the first from the last history point),
    /// scaled per step: a sample's positions are the running sum, so the network's per-step
    /// error lands on the velocity instead of on the position.
    Increments,
    /// `increments` for longitude and latitude, `relative` for the altitude (where the
    /// samples' steps never left the envelope and increments cost accuracy): the quick and
    /// standard profiles' (README).
    #[default]
    IncrementsPosition,
    /// `increments_position` anchored to constant velocity for the first minutes: step j of
    /// longitude and latitude is measured from step j − 1 moved on by w_j times the last
    /// history step's velocity, the altitude from the last point moved on by Σ w_i times its
    /// vertical step, with w_j = 1 − j/A falling to 0 at A = [`KINEMATIC_STEPS`] (altitude:
    /// [`KINEMATIC_ALTITUDE_STEPS`]). A sample that outputs zeros flies constant velocity at
    /// first, so the near steps' scale (the 99th percentile of how far flights depart from it)
    /// is a small fraction of a step and the network's error there a small fraction of constant
    /// velocity's; far steps are plain increments, whose scale an anchor kept to 30 minutes
    /// doubled (a turn's step departs from the old velocity by up to twice a step).
    Kinematic,
}

/// `kinematic`: the horizontal anchor fades out over the first 10 minutes ...
pub const KINEMATIC_STEPS: usize = 20;
/// ... the vertical one over the first 2 (climbs and descents end).
pub const KINEMATIC_ALTITUDE_STEPS: usize = 4;

/// What the history encoder sees per history point (`models.history`).
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum HistoryKind {
    /// Normalised positions (the reference), and with a relative target each point's
    /// displacement from the last one beside them.
    #[default]
    Positions,
    /// No longitude or latitude: each point's displacement from the last one, its step's
    /// velocity (over the train windows' 99th percentile of a step) and the normalised
    /// altitude. The network cannot read a route off where the aircraft is, only how it moves.
    Motion,
}

/// A known channel beside the future's features, pinned at every step (`models.clock`): with
/// `step`, each future step carries τ = 2j/(H − 1) − 1. At t = 0 the U-Net's input is pure noise
/// and its conditioning (FiLM) is the same at every step, so without it the network tells step
/// j from step j′ only through the zero padding at the window's edges (planning measured what
/// that costs, ARCHITECTURE.md).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FutureClock {
    /// The reference: the future's features only.
    #[default]
    None,
    Step,
}

/// The horizontal axes the target and the history are measured in (`models.frame`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Frame {
    /// Normalised longitude and latitude.
    #[default]
    Map,
    /// Along and across the last history step's track, in lengths of that step (at least
    /// [`HEADING_FLOOR_MS`] of speed); the altitude as in `map`. A window flown the same way
    /// in another direction or at another speed is the same window, so a model can neither
    /// read a route off the heading nor meet a speed it never learnt: a jet at 270 m/s and
    /// a light aircraft at 60 m/s flying straight both look like (−1, 0), (−2, 0), …
    Heading,
    /// `heading`, and the history carries the speed (see [`HeadingFrame::speed_scale`]).
    HeadingAndSpeed,
}

/// `heading`: slower than this the step's length is not the unit (its direction is noise).
pub const HEADING_FLOOR_MS: f64 = 10.0;

/// `frame = "heading"`: what turns normalised lon/lat into kilometres (the normalisation's
/// ranges) and the unit's floor.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct HeadingFrame {
    pub lon: crate::domains::forecast::data::Range,
    pub lat: crate::domains::forecast::data::Range,
    /// [`HEADING_FLOOR_MS`] times the grid step, in km.
    pub floor_km: f64,
    /// `heading_and_speed`: the 99th percentile of the unit (km) over the train windows; the
    /// history's speed channel is the unit over this, at most 1 (0: no speed channel). The
    /// frame hides the speed, and how fast an aircraft flies says what it is about to do (a
    /// slow one near the ground lands); capped, a jet faster than every training flight reads
    /// as the fastest of them.
    #[serde(default)]
    pub speed_scale: f64,
}

/// One window's heading frame: its origin (the last history point, normalised), kilometres per
/// normalised unit of lon and lat there, the track's direction and the unit length (km).
#[derive(Debug, Clone, Copy)]
struct WindowFrame {
    origin: [f64; 2],
    km: [f64; 2],
    cos: f64,
    sin: f64,
    unit: f64,
}

impl HeadingFrame {
    pub fn new(norm: &Normalisation, step_s: f64) -> Self {
        Self { lon: norm.lon, lat: norm.lat, floor_km: HEADING_FLOOR_MS * step_s / 1000.0, speed_scale: 0.0 }
    }

    /// `models.frame` on this data (none for `map`): with `heading_and_speed`, the speed
    /// channel's scale fitted on `windows`.
    pub fn of_config(frame: Frame, norm: &Normalisation, step_s: f64, windows: &[Window]) -> Option<Self> {
        match frame {
            Frame::Map => None,
            Frame::Heading => Some(Self::new(norm, step_s)),
            Frame::HeadingAndSpeed => Some(Self::new(norm, step_s).with_speed(windows, norm)),
        }
    }

    /// With the speed channel, its scale fitted on `windows`.
    fn with_speed(self, windows: &[Window], norm: &Normalisation) -> Self {
        let mut units: Vec<f64> = windows.iter().map(|w| self.of(&normalised(&w.history, norm)).unit).collect();
        Self { speed_scale: quantile99(&mut units).max(self.floor_km), ..self }
    }

    fn of(&self, hist_n: &[[f64; 3]]) -> WindowFrame {
        let n = hist_n.len();
        let last = hist_n[n - 1];
        let lat_deg = self.lat.denormalise(last[1]);
        // Degrees per normalised unit times km per degree (lon shrinks with the latitude): a
        // local equirectangular plane, not geodesic, because the map must invert exactly; it is
        // a representation, so its ~1 % distortion 100 km north or south only blurs the
        // invariance, never a decoded position.
        let km = [111.32 * lat_deg.to_radians().cos() / self.lon.normalise_length(1.0), 110.57 / self.lat.normalise_length(1.0)];
        let (dx, dy) = if n >= 2 { ((last[0] - hist_n[n - 2][0]) * km[0], (last[1] - hist_n[n - 2][1]) * km[1]) } else { (0.0, 0.0) };
        let len = dx.hypot(dy);
        let (cos, sin) = if len > 0.0 { (dx / len, dy / len) } else { (1.0, 0.0) };
        WindowFrame { origin: [last[0], last[1]], km, cos, sin, unit: len.max(self.floor_km) }
    }
}

impl WindowFrame {
    /// Normalised point → (along, across, altitude).
    fn to(&self, p: &[f64; 3]) -> [f64; 3] {
        let (x, y) = ((p[0] - self.origin[0]) * self.km[0], (p[1] - self.origin[1]) * self.km[1]);
        [(x * self.cos + y * self.sin) / self.unit, (y * self.cos - x * self.sin) / self.unit, p[2]]
    }

    /// The inverse of [`Self::to`].
    fn back(&self, q: &[f64; 3]) -> [f64; 3] {
        let (a, c) = (q[0] * self.unit, q[1] * self.unit);
        let (x, y) = (a * self.cos - c * self.sin, a * self.sin + c * self.cos);
        [self.origin[0] + x / self.km[0], self.origin[1] + y / self.km[1], q[2]]
    }

    fn all(&self, pts: &[[f64; 3]]) -> Vec<[f64; 3]> {
        pts.iter().map(|p| self.to(p)).collect()
    }
}

/// What the generative models learn to produce from the normalised future.
/// `absolute` is the reference (normalised positions); `relative` is the displacement from the
/// last history point, divided per future step and feature by `scale` (the 99th percentile of
/// the displacement seen in train at that step), which leaves the network only the motion to learn
/// and gives the near steps the same resolution as the far ones.
///
/// With `relative`, the history encoder also sees each history point's displacement from the
/// last one (divided by `history_scale`, the 99th percentile of the oldest point's) beside its
/// normalised position: in positions normalised over the whole region, 30 s of flight is
/// ~0.01, so the speed and heading the forecast hinges on would otherwise be a faint signal.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TargetTransform {
    pub relative: bool,
    /// scale[j][f]; empty for `absolute`.
    pub scale: Vec<[f64; 3]>,
    /// Per feature; empty: the history is given as normalised positions only (the reference).
    #[serde(default)]
    pub history_scale: Vec<f64>,
    /// 0: displacements are from the last history point. n > 0 (`residual`): from its
    /// constant-velocity extrapolation, the velocity taken over the last n history steps, so the
    /// network learns only how the flight departs from straight, steady motion.
    #[serde(default)]
    pub velocity_steps: usize,
    /// Targets written before the clock existed have none.
    #[serde(default)]
    pub clock: FutureClock,
    /// `increments`: step j is measured from step j − 1 (from the last history point for j = 0).
    #[serde(default)]
    pub increments: bool,
    /// With `increments`: the altitude is measured from the last history point (`increments_position`).
    #[serde(default)]
    pub altitude_relative: bool,
    /// `models.altitude_knee_ft` in normalised units (0: linear). With a knee c the altitude's
    /// displacement d is stored as asinh(d/c)/asinh(s/c) (s its per-step scale): linear within
    /// ±c, logarithmic beyond, so the network's error in model space costs feet in proportion
    /// to how far the aircraft climbs: level flight (d = 0) gets the finest resolution.
    #[serde(default)]
    pub altitude_knee: f64,
    /// With a knee: the largest |model-space altitude| of the train windows; samples are
    /// clamped to it (sinh grows fast, so an out-of-range sample must not fly to space).
    #[serde(default)]
    pub altitude_knee_max: f64,
    /// Per feature A, over how many future steps the last history velocity's weight falls from
    /// 1 to 0 (w_j = 1 − j/A; with `velocity_steps` > 0); empty or A = 0: weight 1 at every
    /// step (`residual`, which came first).
    #[serde(default)]
    pub anchor_steps: Vec<usize>,
    /// What the encoder sees (targets written before the choice existed: `positions`).
    #[serde(default)]
    pub history: HistoryKind,
    /// With `motion` histories: per feature, the 99th percentile of one history step's
    /// displacement in the train windows.
    #[serde(default)]
    pub velocity_scale: Vec<f64>,
    /// `frame = "heading"`: every window's history and future are measured in its heading
    /// frame (targets written before the choice existed: the map's axes).
    #[serde(default)]
    pub heading: Option<HeadingFrame>,
}

/// Per feature, the 99th percentile over `windows` of how far the oldest history point lies from
/// the last (normalised, in `target`'s frame): the scale of the history's displacement channels.
fn oldest_scale(target: &TargetTransform, windows: &[Window], norm: &Normalisation) -> Vec<f64> {
    let mut oldest: Vec<Vec<f64>> = vec![Vec::with_capacity(windows.len()); 3];
    for w in windows {
        let hist_n = target.framed(&normalised(&w.history, norm));
        let (first, last) = (hist_n[0], hist_n[hist_n.len() - 1]);
        for (f, v) in oldest.iter_mut().enumerate() {
            v.push((first[f] - last[f]).abs());
        }
    }
    oldest.iter_mut().map(|v| quantile99(v).max(1e-4)).collect()
}

impl TargetTransform {
    pub fn absolute() -> Self {
        Self {
            relative: false,
            scale: vec![],
            history_scale: vec![],
            velocity_steps: 0,
            clock: FutureClock::None,
            increments: false,
            altitude_relative: false,
            altitude_knee: 0.0,
            altitude_knee_max: 0.0,
            anchor_steps: vec![],
            history: HistoryKind::Positions,
            velocity_scale: vec![],
            heading: None,
        }
    }

    /// With `kind` histories; `motion` fits its velocity scales (and the displacement scales,
    /// which only relative targets had) on `windows`.
    pub fn with_history(self, kind: HistoryKind, windows: &[Window], norm: &Normalisation) -> Self {
        if kind == HistoryKind::Positions {
            return self;
        }
        let mut step: Vec<Vec<f64>> = vec![vec![]; 3];
        for w in windows {
            let hist_n = self.framed(&normalised(&w.history, norm));
            for (f, v) in step.iter_mut().enumerate() {
                v.extend(hist_n.windows(2).map(|p| (p[1][f] - p[0][f]).abs()));
            }
        }
        let history_scale = if self.history_scale.is_empty() { oldest_scale(&self, windows, norm) } else { self.history_scale.clone() };
        Self { history: kind, velocity_scale: step.iter_mut().map(|v| quantile99(v).max(1e-4)).collect(), history_scale, ..self }
    }

    /// With the altitude's displacements compressed above `knee_m` metres (0: unchanged; only
    /// relative targets have displacements). Call after fitting: the scales must be known.
    pub fn with_altitude_knee(self, knee_m: f64, windows: &[Window], norm: &Normalisation) -> Self {
        if knee_m <= 0.0 || !self.relative {
            return self;
        }
        let mut t = Self { altitude_knee: norm.alt_m.normalise_length(knee_m), altitude_knee_max: f64::INFINITY, ..self };
        let mut max = 0f64;
        for w in windows {
            for v in t.encode_future(&normalised(&w.history, norm), &normalised(&w.future, norm)) {
                max = max.max(v[2].abs());
            }
        }
        t.altitude_knee_max = max.max(1.0);
        t
    }

    /// Scaled displacement → model space (feature f of step j).
    fn compress(&self, j: usize, f: usize, d: f64) -> f64 {
        let s = self.scale[j][f];
        if f == 2 && self.altitude_knee > 0.0 {
            let c = self.altitude_knee;
            (d / c).asinh() / (s / c).asinh()
        } else {
            d / s
        }
    }

    /// Model space → displacement; the inverse of [`Self::compress`].
    fn expand(&self, j: usize, f: usize, y: f64) -> f64 {
        let s = self.scale[j][f];
        if f == 2 && self.altitude_knee > 0.0 {
            let c = self.altitude_knee;
            let y = y.clamp(-self.altitude_knee_max, self.altitude_knee_max);
            c * (y * (s / c).asinh()).sinh()
        } else {
            y * s
        }
    }

    /// The target of `models.target`, fitted on `windows`.
    pub fn of(kind: TargetKind, windows: &[Window], norm: &Normalisation) -> Self {
        Self::anchored(kind, KINEMATIC_STEPS, windows, norm)
    }

    /// [`Self::of`] with `kinematic`'s horizontal anchor fading over `anchor` future steps
    /// (`models.kinematic_anchor_steps`; 0: it never fades, so a zero sample flies constant
    /// velocity to the horizon). Other kinds ignore it.
    pub fn anchored(kind: TargetKind, anchor: usize, windows: &[Window], norm: &Normalisation) -> Self {
        Self::built(kind, anchor, None, windows, norm)
    }

    /// [`Self::anchored`], measured in each window's heading frame with `heading` (the
    /// absolute target has no frame: it ignores it).
    pub fn built(kind: TargetKind, anchor: usize, heading: Option<HeadingFrame>, windows: &[Window], norm: &Normalisation) -> Self {
        let base = match kind {
            TargetKind::Absolute => return Self::absolute(),
            TargetKind::Relative => Self::absolute(),
            TargetKind::Residual => Self { velocity_steps: 2, ..Self::absolute() },
            TargetKind::Increments => Self { increments: true, ..Self::absolute() },
            TargetKind::IncrementsPosition => Self { increments: true, altitude_relative: true, ..Self::absolute() },
            TargetKind::Kinematic => Self {
                increments: true,
                altitude_relative: true,
                velocity_steps: 1,
                anchor_steps: vec![anchor, anchor, KINEMATIC_ALTITUDE_STEPS],
                ..Self::absolute()
            },
        };
        Self { heading, ..base }.fitted(windows, norm)
    }

    /// This window's heading frame (none on the map's axes).
    fn window_frame(&self, hist_n: &[[f64; 3]]) -> Option<WindowFrame> {
        self.heading.as_ref().filter(|_| !hist_n.is_empty()).map(|h| h.of(hist_n))
    }

    /// A normalised history and its future in the history's frame (unchanged on the map's axes).
    fn framed_pair(&self, hist_n: &[[f64; 3]], fut_n: &[[f64; 3]]) -> (Vec<[f64; 3]>, Vec<[f64; 3]>) {
        match self.window_frame(hist_n) {
            Some(wf) => (wf.all(hist_n), wf.all(fut_n)),
            None => (hist_n.to_vec(), fut_n.to_vec()),
        }
    }

    /// The normalised history in its own frame (unchanged on the map's axes).
    fn framed(&self, hist_n: &[[f64; 3]]) -> Vec<[f64; 3]> {
        match self.window_frame(hist_n) {
            Some(wf) => wf.all(hist_n),
            None => hist_n.to_vec(),
        }
    }

    /// [`TargetTransform::of`] from a name; an unknown one is an error naming the known ones.
    pub fn from_name(name: &str, windows: &[Window], norm: &Normalisation) -> Result<Self> {
        let kind = crate::engine::util::parse_serde_name::<TargetKind>("models.target", name)?;
        Ok(Self::of(kind, windows, norm))
    }

    /// Where step j's target is measured from (normalised), given the normalised history,
    /// when it is not measured from step j − 1: the last point moved on by the velocity's
    /// weights of steps 0..=j.
    pub fn origin(&self, hist_n: &[[f64; 3]], j: usize, f: usize) -> f64 {
        let last = hist_n[hist_n.len() - 1][f];
        let v = self.velocity(hist_n, f);
        if v == 0.0 {
            return last;
        }
        last + (0..=j).map(|i| self.weight(f, i)).sum::<f64>() * v
    }

    /// The last history velocity of feature f per step (0 without `velocity_steps`).
    fn velocity(&self, hist_n: &[[f64; 3]], f: usize) -> f64 {
        let (n, k) = (hist_n.len(), self.velocity_steps);
        if k == 0 || n <= k {
            return 0.0;
        }
        (hist_n[n - 1][f] - hist_n[n - 1 - k][f]) / k as f64
    }

    /// The velocity's weight at future step j of feature f.
    fn weight(&self, f: usize, j: usize) -> f64 {
        match self.anchor_steps.get(f) {
            None | Some(0) => 1.0,
            Some(&a) => (1.0 - j as f64 / a as f64).max(0.0),
        }
    }

    /// Where step j (> 0) of a feature measured step to step starts: the step before, moved
    /// on by the velocity's weight at j.
    fn after_previous(&self, hist_n: &[[f64; 3]], prev: f64, j: usize, f: usize) -> f64 {
        prev + self.weight(f, j) * self.velocity(hist_n, f)
    }

    /// This kind of relative target (`velocity_steps`, `increments`) with its scales fitted on
    /// the train windows.
    fn fitted(self, windows: &[Window], norm: &Normalisation) -> Self {
        let h = windows.first().map_or(0, |w| w.future.len());
        // A high quantile, not the maximum: one glitchy window must not shrink every other
        // window's targets (a maximum made T-CFM's near-term altitude noisy).
        let mut abs: Vec<Vec<Vec<f64>>> = vec![vec![Vec::with_capacity(windows.len()); 3]; h];
        for w in windows {
            let (hist_f, fut_f) = self.framed_pair(&normalised(&w.history, norm), &normalised(&w.future, norm));
            for (j, d) in self.displacements(&hist_f, &fut_f).into_iter().enumerate() {
                for f in 0..3 {
                    abs[j][f].push(d[f].abs());
                }
            }
        }
        let scale: Vec<[f64; 3]> = abs.into_iter().map(|mut per| [0, 1, 2].map(|f| quantile99(&mut per[f]).max(1e-4))).collect();
        let history_scale = oldest_scale(&self, windows, norm);
        Self { relative: true, scale, history_scale, clock: FutureClock::None, ..self }
    }

    /// The unscaled targets of one window: each normalised future step minus where it is
    /// measured from.
    fn displacements(&self, hist_n: &[[f64; 3]], fut_n: &[[f64; 3]]) -> Vec<[f64; 3]> {
        (0..fut_n.len())
            .map(|j| {
                [0, 1, 2].map(|f| {
                    let from = if self.steps_from_previous(f) && j > 0 {
                        self.after_previous(hist_n, fut_n[j - 1][f], j, f)
                    } else {
                        self.origin(hist_n, j, f)
                    };
                    fut_n[j][f] - from
                })
            })
            .collect()
    }

    /// Whether feature f's step j is measured from step j − 1.
    fn steps_from_previous(&self, f: usize) -> bool {
        self.increments && !(f == 2 && self.altitude_relative)
    }

    /// One window's normalised future → model space (per step, the 3 features).
    pub fn encode_future(&self, hist_n: &[[f64; 3]], fut_n: &[[f64; 3]]) -> Vec<[f64; 3]> {
        if !self.relative {
            return fut_n.to_vec();
        }
        let (hist_f, fut_f) = self.framed_pair(hist_n, fut_n);
        let mut d = self.displacements(&hist_f, &fut_f);
        for (j, v) in d.iter_mut().enumerate() {
            for f in 0..3 {
                v[f] = self.compress(j, f, v[f]);
            }
        }
        d
    }

    /// Model space → the normalised future; `y(j, f)` is step j's feature f. With
    /// `increments` the positions are the running sum of the decoded steps.
    pub fn decode_future(&self, hist_n: &[[f64; 3]], h: usize, y: impl Fn(usize, usize) -> f64) -> Vec<[f64; 3]> {
        match self.window_frame(hist_n).filter(|_| self.relative) {
            Some(wf) => self.decode_framed(&wf.all(hist_n), h, y).iter().map(|q| wf.back(q)).collect(),
            None => self.decode_framed(hist_n, h, y),
        }
    }

    /// [`Self::decode_future`] into the history's frame.
    fn decode_framed(&self, hist_n: &[[f64; 3]], h: usize, y: impl Fn(usize, usize) -> f64) -> Vec<[f64; 3]> {
        let mut out: Vec<[f64; 3]> = Vec::with_capacity(h);
        for j in 0..h {
            let step = [0, 1, 2].map(|f| {
                if !self.relative {
                    return y(j, f);
                }
                let from = match out.last() {
                    Some(prev) if self.steps_from_previous(f) => self.after_previous(hist_n, prev[f], j, f),
                    _ => self.origin(hist_n, j, f),
                };
                from + self.expand(j, f, y(j, f))
            });
            out.push(step);
        }
        out
    }

    /// With `clock` beside the target.
    pub fn with_clock(self, clock: FutureClock) -> Self {
        Self { clock, ..self }
    }

    /// Channels per future step the U-Net generates: the 3 features, and the clock.
    pub fn channels(&self) -> usize {
        3 + usize::from(self.clock == FutureClock::Step)
    }

    /// Appends the clock of step `j` of `h` (nothing without one).
    pub fn push_clock(&self, j: usize, h: usize, out: &mut Vec<f32>) {
        if self.clock == FutureClock::Step {
            out.push(clock_value(j, h));
        }
    }

    /// The pin of the known channels over `h` steps, (H·F) mask and the values of one window
    /// (the same for every window); `None` without a clock.
    pub fn clock_pin(&self, h: usize) -> Option<(Vec<f32>, Vec<f32>)> {
        (self.clock == FutureClock::Step).then(|| {
            let f = self.channels();
            let (mut mask, mut values) = (vec![0f32; h * f], vec![0f32; h * f]);
            for j in 0..h {
                mask[j * f + 3] = 1.0;
                values[j * f + 3] = clock_value(j, h);
            }
            (mask, values)
        })
    }

    /// Features per history step the encoder sees: 3 (positions), 6 (displacement |
    /// position) or, with `motion`, 7 (displacement | velocity | altitude);
    /// `heading_and_speed` adds the speed channel.
    pub fn history_features(&self) -> usize {
        let framed = match (self.history, self.history_scale.is_empty()) {
            (HistoryKind::Motion, _) => 7,
            (HistoryKind::Positions, true) => 3,
            (HistoryKind::Positions, false) => 6,
        };
        // `heading_and_speed`: and the speed channel.
        framed + usize::from(self.speed_channel().is_some())
    }

    /// Appends one window's encoder input: `hist_n` normalised positions, oldest first.
    pub fn encode_history(&self, hist_n: &[[f64; 3]], out: &mut Vec<f32>) {
        match self.window_frame(hist_n) {
            Some(wf) => {
                let speed = self.speed_channel().map(|scale| (wf.unit / scale).min(1.0) as f32);
                self.encode_history_framed(&wf.all(hist_n), speed, out)
            }
            None => self.encode_history_framed(hist_n, None, out),
        }
    }

    /// `heading_and_speed`: the speed channel's scale.
    fn speed_channel(&self) -> Option<f64> {
        self.heading.as_ref().map(|h| h.speed_scale).filter(|&s| s > 0.0)
    }

    /// [`Self::encode_history`] of a history already in its frame; `speed`, the speed channel
    /// after each point's others.
    fn encode_history_framed(&self, hist_n: &[[f64; 3]], speed: Option<f32>, out: &mut Vec<f32>) {
        let Some(last) = hist_n.last() else { return };
        for (i, p) in hist_n.iter().enumerate() {
            if !self.history_scale.is_empty() {
                out.extend((0..3).map(|f| ((p[f] - last[f]) / self.history_scale[f]) as f32));
            }
            match self.history {
                HistoryKind::Positions => out.extend(p.iter().map(|&v| v as f32)),
                HistoryKind::Motion => {
                    // The oldest point has no step before it: it repeats the next one's.
                    let (a, b) = if i == 0 { (0, 1.min(hist_n.len() - 1)) } else { (i - 1, i) };
                    out.extend((0..3).map(|f| ((hist_n[b][f] - hist_n[a][f]) / self.velocity_scale[f]) as f32));
                    out.push(p[2] as f32);
                }
            }
            out.extend(speed);
        }
    }
}

/// Positions → normalised positions.
pub fn normalised(points: &[[f64; 3]], norm: &Normalisation) -> Vec<[f64; 3]> {
    let r = norm.ranges();
    points.iter().map(|p| [r[0].normalise(p[0]), r[1].normalise(p[1]), r[2].normalise(p[2])]).collect()
}

/// The U-Net configuration a model with this target is built with: the history encoder's input
/// width follows the target's history features.
pub fn unet_for(base: &UnetConfig, target: &TargetTransform) -> UnetConfig {
    UnetConfig { history_dim: target.history_features(), transition_dim: target.channels(), ..base.clone() }
}

/// The train stage's windows as the trainer's [`WindowSet`], through `target`.
pub fn window_set(windows: &[Window], norm: &Normalisation, target: &TargetTransform) -> WindowSet {
    let mut history = Vec::new();
    let mut future = Vec::new();
    for w in windows {
        let hist_n = normalised(&w.history, norm);
        target.encode_history(&hist_n, &mut history);
        for (j, y) in target.encode_future(&hist_n, &normalised(&w.future, norm)).into_iter().enumerate() {
            future.extend(y.map(|v| v as f32));
            target.push_clock(j, w.future.len(), &mut future);
        }
    }
    let h = windows.first().map_or(0, |w| w.future.len());
    WindowSet {
        n: windows.len(),
        t: windows.first().map_or(0, |w| w.history.len()),
        h,
        hf: target.history_features(),
        f: target.channels(),
        history,
        future,
        pin_mask: target.clock_pin(h).map(|(mask, _)| mask),
        ..WindowSet::default()
    }
}

/// The reference's target: normalised positions, nothing else.
pub fn absolute_window_set(windows: &[Window], norm: &Normalisation) -> WindowSet {
    window_set(windows, norm, &TargetTransform::absolute())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domains::forecast::data::Range;

    /// Turning, climbing aircraft at different speeds: 10 history points, 60 future ones.
    fn windows() -> (Vec<Window>, Normalisation) {
        let mut out = Vec::new();
        for i in 0..40 {
            let (v, turn, climb) = (0.01 + 0.0005 * i as f64, 0.002 * (i % 7) as f64 - 0.006, 5.0 * (i % 5) as f64 - 10.0);
            let mut p = [10.0 + 0.1 * i as f64, 50.0 - 0.05 * i as f64, 3000.0 + 100.0 * i as f64];
            let mut heading = 0.3 * i as f64;
            let pts: Vec<[f64; 3]> = (0..70)
                .map(|j| {
                    if j >= 10 {
                        heading += turn;
                    }
                    p = [p[0] + v * heading.cos(), p[1] + v * heading.sin(), p[2] + if j < 40 { climb * 30.0 } else { 0.0 }];
                    p
                })
                .collect();
            out.push(Window {
                window_id: i,
                flight_id: format!("f{i}"),
                start_time: 0,
                history: pts[..10].to_vec(),
                future: pts[10..].to_vec(),
            });
        }
        let norm = Normalisation {
            lon: Range { min: 9.0, max: 16.0 },
            lat: Range { min: 46.0, max: 52.0 },
            alt_m: Range { min: 0.0, max: 12_000.0 },
        };
        (out, norm)
    }

    /// `kinematic`: a zero sample is the constant-velocity forecast at the first step and then
    /// slows down to a stop at the anchor's end (lon/lat 10 min, the altitude 2), the futures
    /// come back exactly, and the first step's scale is a small fraction of `increments_position`'s.
    #[test]
    fn the_kinematic_target_is_zero_on_constant_velocity_and_inverts_exactly() {
        let (ws, norm) = windows();
        let kin = TargetTransform::of(TargetKind::Kinematic, &ws, &norm);
        let inc = TargetTransform::of(TargetKind::IncrementsPosition, &ws, &norm);
        let h = ws[0].future.len();
        for w in &ws {
            let hist_n = normalised(&w.history, &norm);
            let n = hist_n.len();
            let v = [0, 1, 2].map(|f| hist_n[n - 1][f] - hist_n[n - 2][f]);
            let zero = kin.decode_future(&hist_n, h, |_, _| 0.0);
            // Σ_{i ≤ j} (1 − i/A)⁺ steps of velocity.
            let travelled = |j: usize, a: usize| (0..=j.min(a)).map(|i| 1.0 - i as f64 / a as f64).sum::<f64>();
            for (j, p) in zero.iter().enumerate() {
                for f in 0..2 {
                    let want = hist_n[n - 1][f] + travelled(j, KINEMATIC_STEPS) * v[f];
                    assert!((p[f] - want).abs() < 1e-12, "step {j} feature {f}");
                }
                let alt = hist_n[n - 1][2] + travelled(j, KINEMATIC_ALTITUDE_STEPS) * v[2];
                assert!((p[2] - alt).abs() < 1e-12, "step {j} altitude");
            }
            assert!((zero[0][0] - (hist_n[n - 1][0] + v[0])).abs() < 1e-12, "step 0 is constant velocity");
            let fut_n = normalised(&w.future, &norm);
            let enc = kin.encode_future(&hist_n, &fut_n);
            let back = kin.decode_future(&hist_n, h, |j, f| enc[j][f]);
            for j in 0..h {
                for f in 0..3 {
                    assert!((back[j][f] - fut_n[j][f]).abs() < 1e-9, "round trip step {j} feature {f}");
                }
            }
        }
        for f in 0..2 {
            assert!(kin.scale[0][f] < 0.2 * inc.scale[0][f], "feature {f}: step-0 scale {} vs {}", kin.scale[0][f], inc.scale[0][f]);
        }
        assert_eq!(kin.history_features(), 6);
    }

    /// `kinematic_anchor_steps = 0`: a zero sample flies constant velocity to the horizon in
    /// longitude and latitude (the altitude's anchor is unchanged), the futures still come back
    /// exactly, and a window that flies straight and steady is all zeros there.
    #[test]
    fn an_anchor_that_never_fades_flies_constant_velocity_to_the_horizon() {
        let (ws, norm) = windows();
        let kin = TargetTransform::anchored(TargetKind::Kinematic, 0, &ws, &norm);
        assert_eq!(kin, TargetTransform::anchored(TargetKind::Kinematic, 0, &ws, &norm));
        assert_eq!(
            TargetTransform::anchored(TargetKind::Kinematic, KINEMATIC_STEPS, &ws, &norm),
            TargetTransform::of(TargetKind::Kinematic, &ws, &norm)
        );
        let h = ws[0].future.len();
        for w in &ws {
            let hist_n = normalised(&w.history, &norm);
            let n = hist_n.len();
            let zero = kin.decode_future(&hist_n, h, |_, _| 0.0);
            for (j, p) in zero.iter().enumerate() {
                for f in 0..2 {
                    let want = hist_n[n - 1][f] + (j + 1) as f64 * (hist_n[n - 1][f] - hist_n[n - 2][f]);
                    assert!((p[f] - want).abs() < 1e-9, "step {j} feature {f}: {} against {want}", p[f]);
                }
            }
            let fut_n = normalised(&w.future, &norm);
            let back = kin.decode_future(&hist_n, h, |j, f| kin.encode_future(&hist_n, &fut_n)[j][f]);
            assert!(back.iter().zip(&fut_n).all(|(a, b)| (0..3).all(|f| (a[f] - b[f]).abs() < 1e-9)), "round trip");
            // Straight and steady: what constant velocity predicts is all zeros in model space.
            let straight: Vec<[f64; 3]> = zero.iter().map(|p| [p[0], p[1], fut_n[0][2]]).collect();
            let enc = kin.encode_future(&hist_n, &straight);
            assert!(enc.iter().all(|y| y[0].abs() < 1e-9 && y[1].abs() < 1e-9), "a straight flight leaves a residual");
        }
    }

    /// `motion` histories: no longitude or latitude among the encoder's inputs, so two windows
    /// flown the same way in different places look the same; 7 features per point.
    #[test]
    fn motion_histories_hide_where_the_aircraft_is() {
        let (ws, norm) = windows();
        let t = TargetTransform::of(TargetKind::Kinematic, &ws, &norm).with_history(HistoryKind::Motion, &ws, &norm);
        assert_eq!(t.history_features(), 7);
        let mut moved = ws[3].clone();
        for p in moved.history.iter_mut() {
            p[0] += 2.0;
            p[1] -= 1.5;
        }
        let (mut a, mut b) = (vec![], vec![]);
        t.encode_history(&normalised(&ws[3].history, &norm), &mut a);
        t.encode_history(&normalised(&moved.history, &norm), &mut b);
        assert_eq!(a.len(), 10 * 7);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-4, "{x} vs {y}");
        }
        // The velocity channels are O(1) (the 99th percentile of a step), not 1/100 of the region.
        let vmax = a.chunks(7).map(|c| c[3].abs().max(c[4].abs())).fold(0f32, f32::max);
        assert!((0.2..=1.5).contains(&vmax), "velocity channel amplitude {vmax}");
        let pos = TargetTransform::of(TargetKind::Kinematic, &ws, &norm);
        let mut c = vec![];
        pos.encode_history(&normalised(&moved.history, &norm), &mut c);
        assert_eq!(c.len(), 10 * 6);
        assert_eq!(pos.with_history(HistoryKind::Positions, &ws, &norm), TargetTransform::of(TargetKind::Kinematic, &ws, &norm));
    }

    /// `frame = "heading"`: a window turned to another heading and flown 3× faster (in
    /// kilometres about its last point) has the same history channels but its speed and the
    /// same targets, a zero sample with a never-fading anchor flies constant velocity, and
    /// futures come back exactly.
    #[test]
    fn the_heading_frame_hides_direction_and_speed() {
        let (ws, norm) = windows();
        let heading = HeadingFrame::new(&norm, 30.0);
        let with_speed = HeadingFrame::of_config(Frame::HeadingAndSpeed, &norm, 30.0, &ws);
        let t = TargetTransform::built(TargetKind::Kinematic, 0, with_speed, &ws, &norm).with_history(HistoryKind::Motion, &ws, &norm);
        let plain = TargetTransform::built(TargetKind::Kinematic, 0, Some(heading.clone()), &ws, &norm).with_history(
            HistoryKind::Motion,
            &ws,
            &norm,
        );
        assert_eq!(plain.history_features(), 7);
        let h = ws[0].future.len();
        for w in ws.iter().step_by(7) {
            let hist_n = normalised(&w.history, &norm);
            let fut_n = normalised(&w.future, &norm);
            // The same window turned by 2 rad and flown 3× faster, about its last point.
            let wf = heading.of(&hist_n);
            let (c, s) = (2f64.cos(), 2f64.sin());
            let turn = |p: &[f64; 3]| {
                let (x, y) = ((p[0] - wf.origin[0]) * wf.km[0], (p[1] - wf.origin[1]) * wf.km[1]);
                let (x, y) = (3.0 * (x * c - y * s), 3.0 * (x * s + y * c));
                [wf.origin[0] + x / wf.km[0], wf.origin[1] + y / wf.km[1], p[2]]
            };
            let (hist_t, fut_t): (Vec<_>, Vec<_>) = (hist_n.iter().map(turn).collect(), fut_n.iter().map(turn).collect());
            let (mut a, mut b) = (vec![], vec![]);
            t.encode_history(&hist_n, &mut a);
            t.encode_history(&hist_t, &mut b);
            assert_eq!(a.len(), 10 * 8);
            // Without the speed channel the two histories are the same.
            let (mut pa, mut pb) = (vec![], vec![]);
            plain.encode_history(&hist_n, &mut pa);
            plain.encode_history(&hist_t, &mut pb);
            assert!(pa.iter().zip(&pb).all(|(x, y)| (x - y).abs() < 1e-4) && pa.len() == 70);
            for (x, y) in a.chunks(8).zip(b.chunks(8)) {
                assert!(x[..7].iter().zip(&y[..7]).all(|(x, y)| (x - y).abs() < 1e-4), "history channels differ");
                // The speed channel: the unit over the train windows' 99th percentile, capped at 1.
                let scale = t.heading.as_ref().unwrap().speed_scale;
                assert!((x[7] as f64 - (wf.unit / scale).min(1.0)).abs() < 1e-6);
                assert!((y[7] as f64 - (3.0 * wf.unit / scale).min(1.0)).abs() < 1e-6);
            }
            let (ea, eb) = (t.encode_future(&hist_n, &fut_n), t.encode_future(&hist_t, &fut_t));
            assert!(ea.iter().zip(&eb).all(|(x, y)| (0..3).all(|f| (x[f] - y[f]).abs() < 1e-6)), "targets differ");
            let back = t.decode_future(&hist_t, h, |j, f| eb[j][f]);
            assert!(back.iter().zip(&fut_t).all(|(x, y)| (0..3).all(|f| (x[f] - y[f]).abs() < 1e-9)), "round trip");
            let n = hist_n.len();
            let zero = t.decode_future(&hist_n, h, |_, _| 0.0);
            for (j, p) in zero.iter().enumerate() {
                for f in 0..2 {
                    let want = hist_n[n - 1][f] + (j + 1) as f64 * (hist_n[n - 1][f] - hist_n[n - 2][f]);
                    assert!((p[f] - want).abs() < 1e-9, "step {j} feature {f}: {} against {want}", p[f]);
                }
            }
        }
        // On the map's axes the turned copy is another window.
        let map = TargetTransform::of(TargetKind::Kinematic, &ws, &norm).with_history(HistoryKind::Motion, &ws, &norm);
        let hist_n = normalised(&ws[0].history, &norm);
        let moved: Vec<[f64; 3]> = hist_n.iter().map(|p| [2.0 * p[0], 2.0 * p[1], p[2]]).collect();
        let (mut a, mut b) = (vec![], vec![]);
        map.encode_history(&hist_n, &mut a);
        map.encode_history(&moved, &mut b);
        assert!(a.iter().zip(&b).any(|(x, y)| (x - y).abs() > 1e-3));
        // The absolute target has no frame.
        assert_eq!(TargetTransform::built(TargetKind::Absolute, 0, Some(heading), &ws, &norm), TargetTransform::absolute());
        assert_eq!(map.history_features(), 7);
    }
}
