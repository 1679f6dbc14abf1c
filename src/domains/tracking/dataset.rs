//! Episodes and learning windows of the Prisoner Escape datasets as parquet (B5, B6).
//!
//! `episodes.parquet`: one row per episode and minute. `windows.parquet`: one row per window
//! start (every `stride`-th minute of an episode): the next H positions normalised to [−1, 1],
//! the last ≤ 32 detections at or before the start as [Δt/4320, x', y'] (the start forced as the
//! first detection, as the reference's `global_lstm_include_start`), and the global vector
//! [known hideout x/2428, y/2428, start/4320].

use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};
use arrow_array::builder::{Float32Builder, ListBuilder};
use arrow_array::{
    Array, ArrayRef, BooleanArray, Float32Array, Float64Array, Int32Array, Int64Array, ListArray, RecordBatch, StringArray, UInt64Array,
};
use arrow_schema::{DataType, Field, Schema};
use serde::{Deserialize, Serialize};

use super::sim::Episode;
use super::world::{MAX_STEPS, SIZE};

/// Prisoner-Low / Medium / High: detection factor 3 / 4 / 7 in the reference (see
/// [`DetectionRanges`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum Dataset {
    Low,
    Medium,
    High,
}

impl Dataset {
    pub const ALL: [Dataset; 3] = [Dataset::Low, Dataset::Medium, Dataset::High];
    pub fn name(self) -> &'static str {
        match self {
            Dataset::Low => "low",
            Dataset::Medium => "medium",
            Dataset::High => "high",
        }
    }
    /// The detection rate the GrAMMI paper gives for its dataset (unverified, see the reference).
    pub fn paper_detection_rate(self) -> f64 {
        match self {
            Dataset::Low => 0.129,
            Dataset::Medium => 0.440,
            Dataset::High => 0.631,
        }
    }
}

/// How large each dataset's detection ranges are: the factor of r = factor · ρ · c_type · s
/// ([`super::sim::detection_radius`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DetectionRanges {
    /// Each dataset's factor scaled until its detection rate over the train episodes (seeds
    /// 0–299) is GrAMMI's: 2.7 / 4.35 / 5.5, rates 12.6 / 42.8 / 61.5 % over the kept train
    /// episodes against 12.9 / 44.0 / 63.1 % (a scan in steps of 0.05–0.5, docs/log
    /// 2026-12-24). In this world the reference's factors give rates that rise too slowly from
    /// Low to Medium and too fast from Medium to High, and no tracker setting measured bends
    /// that curve (docs/log 2026-12-22); the ranges are the mechanism left.
    #[default]
    Matched,
    /// The reference's factors 3 / 4 / 7 (rates 18.8 / 38.8 / 75.4 % over seeds 0–299).
    Reference,
}

impl DetectionRanges {
    pub fn factor(self, d: Dataset) -> f64 {
        match (self, d) {
            (DetectionRanges::Matched, Dataset::Low) => 2.7,
            (DetectionRanges::Matched, Dataset::Medium) => 4.35,
            (DetectionRanges::Matched, Dataset::High) => 5.5,
            (DetectionRanges::Reference, Dataset::Low) => 3.0,
            (DetectionRanges::Reference, Dataset::Medium) => 4.0,
            (DetectionRanges::Reference, Dataset::High) => 7.0,
        }
    }
}

pub const HORIZON: usize = 120;
pub const MAX_DETECTIONS: usize = 32;
pub const TOKEN: usize = 3;
pub const GLOBAL: usize = 3;

pub fn normalise(v: f64) -> f64 {
    2.0 * v / SIZE as f64 - 1.0
}
pub fn denormalise(v: f64) -> f64 {
    (v + 1.0) * SIZE as f64 / 2.0
}

/// One learning window.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackWindow {
    pub window_id: String,
    pub split: String,
    pub seed: u64,
    pub start: usize,
    /// H × [x', y'] normalised.
    pub future: Vec<[f32; 2]>,
    /// ≤ 32 × [Δt/4320, x', y'], oldest first.
    pub detections: Vec<[f32; 3]>,
    pub global: [f32; 3],
}

impl TrackWindow {
    /// The known hideout in map cells (from the global vector).
    pub fn known_hideout(&self) -> [f64; 2] {
        [self.global[0] as f64 * SIZE as f64, self.global[1] as f64 * SIZE as f64]
    }

    /// The true future in map cells.
    pub fn truth(&self) -> Vec<[f64; 2]> {
        self.future.iter().map(|p| [denormalise(p[0] as f64), denormalise(p[1] as f64)]).collect()
    }
}

/// The windows of an episode, every `stride`-th start (B6: starts 0 … len − 2, the path
/// edge-padded with its last position).
pub fn windows_of(e: &Episode, dataset: Dataset, split: &str, stride: usize) -> Vec<TrackWindow> {
    let n = e.steps.len();
    let pos = |t: usize| {
        let s = &e.steps[t.min(n - 1)];
        [normalise(s.x as f64) as f32, normalise(s.y as f64) as f32]
    };
    let mut dets: Vec<(usize, [f32; 2])> = vec![(0, pos(0))];
    dets.extend(e.steps.iter().filter(|s| s.t > 0 && s.detected_by.is_some()).map(|s| (s.t, pos(s.t))));
    let mut out = Vec::new();
    for start in (0..n.saturating_sub(1)).step_by(stride.max(1)) {
        let upto = dets.partition_point(|d| d.0 <= start);
        let from = upto.saturating_sub(MAX_DETECTIONS);
        let detections = dets[from..upto].iter().map(|&(t, p)| [((start - t) as f64 / MAX_STEPS as f64) as f32, p[0], p[1]]).collect();
        out.push(TrackWindow {
            window_id: format!("{}/{split}/{}/{start}", dataset.name(), e.seed),
            split: split.to_string(),
            seed: e.seed,
            start,
            future: (start..start + HORIZON).map(pos).collect(),
            detections,
            global: [
                (e.known_hideout.0 as f64 / SIZE as f64) as f32,
                (e.known_hideout.1 as f64 / SIZE as f64) as f32,
                (start as f64 / MAX_STEPS as f64) as f32,
            ],
        });
    }
    out
}

pub fn episodes_batch(dataset: Dataset, split: &str, episodes: &[Episode]) -> Result<RecordBatch> {
    let rows: Vec<(&Episode, &super::sim::Step)> = episodes.iter().flat_map(|e| e.steps.iter().map(move |s| (e, s))).collect();
    let schema = Arc::new(Schema::new(vec![
        Field::new("dataset", DataType::Utf8, false),
        Field::new("split", DataType::Utf8, false),
        Field::new("seed", DataType::UInt64, false),
        Field::new("t_min", DataType::Int64, false),
        Field::new("x", DataType::Int32, false),
        Field::new("y", DataType::Int32, false),
        Field::new("speed", DataType::Float64, false),
        Field::new("detected", DataType::Boolean, false),
        Field::new("detected_by", DataType::Utf8, true),
        Field::new("reported_x", DataType::Int32, true),
        Field::new("reported_y", DataType::Int32, true),
        Field::new("known_hideout_x", DataType::Int32, false),
        Field::new("known_hideout_y", DataType::Int32, false),
        Field::new("unknown_hideout_1_x", DataType::Int32, false),
        Field::new("unknown_hideout_1_y", DataType::Int32, false),
        Field::new("unknown_hideout_2_x", DataType::Int32, false),
        Field::new("unknown_hideout_2_y", DataType::Int32, false),
        Field::new("helicopter_x", DataType::Int32, false),
        Field::new("helicopter_y", DataType::Int32, false),
    ]));
    let i32s = |f: &dyn Fn(&Episode, &super::sim::Step) -> i32| -> ArrayRef {
        Arc::new(Int32Array::from_iter_values(rows.iter().map(|(e, s)| f(e, s))))
    };
    let opt = |f: &dyn Fn(&super::sim::Step) -> i32| -> ArrayRef {
        Arc::new(Int32Array::from(rows.iter().map(|(_, s)| s.detected_by.map(|_| f(s))).collect::<Vec<_>>()))
    };
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(rows.iter().map(|_| dataset.name()))),
        Arc::new(StringArray::from_iter_values(rows.iter().map(|_| split))),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|(e, _)| e.seed))),
        Arc::new(Int64Array::from_iter_values(rows.iter().map(|(_, s)| s.t as i64))),
        i32s(&|_, s| s.x),
        i32s(&|_, s| s.y),
        Arc::new(Float64Array::from_iter_values(rows.iter().map(|(_, s)| s.speed))),
        Arc::new(BooleanArray::from(rows.iter().map(|(_, s)| s.detected_by.is_some()).collect::<Vec<_>>())),
        Arc::new(StringArray::from(rows.iter().map(|(_, s)| s.detected_by.map(|d| d.name())).collect::<Vec<_>>())),
        opt(&|s| s.x),
        opt(&|s| s.y),
        i32s(&|e, _| e.known_hideout.0),
        i32s(&|e, _| e.known_hideout.1),
        i32s(&|e, _| e.unknown_hideouts[0].0),
        i32s(&|e, _| e.unknown_hideouts[0].1),
        i32s(&|e, _| e.unknown_hideouts[1].0),
        i32s(&|e, _| e.unknown_hideouts[1].1),
        i32s(&|_, s| s.helicopter.0),
        i32s(&|_, s| s.helicopter.1),
    ];
    Ok(RecordBatch::try_new(schema, cols)?)
}

/// Episodes of `dataset` back from its `episodes.parquet`, with their split, in file order.
/// The episodes of `path`, simulated with detection factor `detection_factor`.
pub fn read_episodes(path: &Path, detection_factor: f64) -> Result<Vec<(String, Episode)>> {
    use super::sim::{Detector, Step};
    let file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .with_context(|| format!("reading {}", path.display()))?
        .build()?;
    let mut out: Vec<(String, Episode)> = Vec::new();
    for b in reader {
        let b = b.with_context(|| format!("reading {}", path.display()))?;
        let col = |n: &str| b.column_by_name(n).with_context(|| format!("{}: no column {n}", path.display()));
        let i32c = |n: &str| -> Result<Int32Array> {
            Ok(col(n)?.as_any().downcast_ref::<Int32Array>().with_context(|| format!("{}: {n} is not int32", path.display()))?.clone())
        };
        let split = col("split")?.as_any().downcast_ref::<StringArray>().context("split")?.clone();
        let by = col("detected_by")?.as_any().downcast_ref::<StringArray>().context("detected_by")?.clone();
        let seed = col("seed")?.as_any().downcast_ref::<UInt64Array>().context("seed")?.clone();
        let t = col("t_min")?.as_any().downcast_ref::<Int64Array>().context("t_min")?.clone();
        let speed = col("speed")?.as_any().downcast_ref::<Float64Array>().context("speed")?.clone();
        let [x, y, kx, ky, u1x, u1y, u2x, u2y, hx, hy] = [
            "x",
            "y",
            "known_hideout_x",
            "known_hideout_y",
            "unknown_hideout_1_x",
            "unknown_hideout_1_y",
            "unknown_hideout_2_x",
            "unknown_hideout_2_y",
            "helicopter_x",
            "helicopter_y",
        ]
        .map(i32c);
        let (x, y, kx, ky, u1x, u1y, u2x, u2y, hx, hy) = (x?, y?, kx?, ky?, u1x?, u1y?, u2x?, u2y?, hx?, hy?);
        for i in 0..b.num_rows() {
            let detected_by = if by.is_null(i) {
                None
            } else {
                Some(match by.value(i) {
                    "camera" => Detector::Camera,
                    "helicopter" => Detector::Helicopter,
                    "search_party" => Detector::SearchParty,
                    other => anyhow::bail!("{}: row {i}: unknown detector {other:?}", path.display()),
                })
            };
            let step = Step {
                t: t.value(i) as usize,
                x: x.value(i),
                y: y.value(i),
                speed: speed.value(i),
                detected_by,
                helicopter: (hx.value(i), hy.value(i)),
            };
            let new_episode = out.last().is_none_or(|(sp, e)| sp != split.value(i) || e.seed != seed.value(i));
            if new_episode {
                anyhow::ensure!(step.t == 0, "{}: row {i}: episode {} does not start at minute 0", path.display(), seed.value(i));
                out.push((
                    split.value(i).to_string(),
                    Episode {
                        seed: seed.value(i),
                        detection_factor,
                        start: (step.x, step.y),
                        known_hideout: (kx.value(i), ky.value(i)),
                        unknown_hideouts: [(u1x.value(i), u1y.value(i)), (u2x.value(i), u2y.value(i))],
                        steps: Vec::new(),
                    },
                ));
            }
            let e = &mut out.last_mut().expect("pushed above").1;
            anyhow::ensure!(
                step.t == e.steps.len(),
                "{}: row {i}: episode {} skips from minute {} to {}",
                path.display(),
                e.seed,
                e.steps.len(),
                step.t
            );
            e.steps.push(step);
        }
    }
    Ok(out)
}

fn windows_schema() -> Arc<Schema> {
    let list32 = |n: &str| Field::new(n, DataType::List(Arc::new(Field::new("item", DataType::Float32, true))), false);
    Arc::new(Schema::new(vec![
        Field::new("window_id", DataType::Utf8, false),
        Field::new("dataset", DataType::Utf8, false),
        Field::new("split", DataType::Utf8, false),
        Field::new("seed", DataType::UInt64, false),
        Field::new("start_min", DataType::Int64, false),
        Field::new("n_detections", DataType::Int32, false),
        list32("future_x"),
        list32("future_y"),
        list32("detection_dt"),
        list32("detection_x"),
        list32("detection_y"),
        list32("global"),
    ]))
}

pub fn windows_batch(dataset: Dataset, windows: &[TrackWindow]) -> Result<RecordBatch> {
    let list = |f: &dyn Fn(&TrackWindow) -> Vec<f32>| -> ArrayRef {
        let mut b = ListBuilder::new(Float32Builder::new());
        for w in windows {
            b.values().append_slice(&f(w));
            b.append(true);
        }
        Arc::new(b.finish())
    };
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(windows.iter().map(|w| w.window_id.as_str()))),
        Arc::new(StringArray::from_iter_values(windows.iter().map(|_| dataset.name()))),
        Arc::new(StringArray::from_iter_values(windows.iter().map(|w| w.split.as_str()))),
        Arc::new(UInt64Array::from_iter_values(windows.iter().map(|w| w.seed))),
        Arc::new(Int64Array::from_iter_values(windows.iter().map(|w| w.start as i64))),
        Arc::new(Int32Array::from_iter_values(windows.iter().map(|w| w.detections.len() as i32))),
        list(&|w| w.future.iter().map(|p| p[0]).collect()),
        list(&|w| w.future.iter().map(|p| p[1]).collect()),
        list(&|w| w.detections.iter().map(|d| d[0]).collect()),
        list(&|w| w.detections.iter().map(|d| d[1]).collect()),
        list(&|w| w.detections.iter().map(|d| d[2]).collect()),
        list(&|w| w.global.to_vec()),
    ];
    Ok(RecordBatch::try_new(windows_schema(), cols)?)
}

pub fn read_windows(path: &Path) -> Result<Vec<TrackWindow>> {
    let mut out = Vec::new();
    for b in crate::engine::parquet::read_batches(path)? {
        let b = b?;
        let at = || format!("{}", path.display());
        let col = |n: &str| crate::engine::parquet::column::<StringArray>(&b, n).with_context(at);
        let (ids, split) = (col("window_id")?, col("split")?);
        let seed = crate::engine::parquet::column::<UInt64Array>(&b, "seed").with_context(at)?;
        let start = crate::engine::parquet::column::<Int64Array>(&b, "start_min").with_context(at)?;
        let lists: Vec<&ListArray> = ["future_x", "future_y", "detection_dt", "detection_x", "detection_y", "global"]
            .iter()
            .map(|n| crate::engine::parquet::column::<ListArray>(&b, n).with_context(at))
            .collect::<Result<_>>()?;
        for i in 0..b.num_rows() {
            let get = |k: usize| -> Vec<f32> {
                lists[k].value(i).as_any().downcast_ref::<Float32Array>().map(|a| a.values().to_vec()).unwrap_or_default()
            };
            let (fx, fy) = (get(0), get(1));
            let (dt, dx, dy) = (get(2), get(3), get(4));
            let g = get(5);
            anyhow::ensure!(
                fx.len() == HORIZON && fy.len() == HORIZON && g.len() == GLOBAL && dt.len() == dx.len() && dx.len() == dy.len(),
                "{}: window {} has malformed lists",
                path.display(),
                ids.value(i)
            );
            out.push(TrackWindow {
                window_id: ids.value(i).to_string(),
                split: split.value(i).to_string(),
                seed: seed.value(i),
                start: start.value(i) as usize,
                future: fx.into_iter().zip(fy).map(|(x, y)| [x, y]).collect(),
                detections: dt.into_iter().zip(dx).zip(dy).map(|((t, x), y)| [t, x, y]).collect(),
                global: [g[0], g[1], g[2]],
            });
        }
    }
    Ok(out)
}

/// Features per detection token: the reference's [Δt, x, y], and with `motion` its Δt in hours
/// and displacement to the last detection (see [`FittedTarget::with_token_motion`]).
pub fn token_features(motion: bool) -> usize {
    if motion {
        TOKEN + 3
    } else {
        TOKEN
    }
}

/// What the U-Net generates from a window's normalised future.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Target {
    /// Normalised positions (B6, the reference).
    Absolute,
    /// Displacement from the last detection, divided per future step and axis by the 99th
    /// percentile of its size in train (as the aircraft `relative` target): the network learns
    /// the motion at unit scale, not where on the map the fugitive was last seen (which the
    /// tokens already say).
    #[default]
    Relative,
    /// Displacement from the constant-velocity extrapolation of the last two detections (the
    /// `constant_velocity` baseline, unclipped), scaled per step and axis as `relative`: the
    /// network learns what the evader does beyond keeping its course, so where the course is
    /// known (dense detections) the target is small and its error with it.
    Residual,
    /// `residual` with a fading course: the displacement from the last detection moved on along
    /// the last two detections' velocity, whose weight falls linearly from 1 at the last
    /// detection to 0 after [`KINEMATIC_ANCHOR_MIN`] minutes (the extrapolation then stops,
    /// (A + 1)/2 minutes of the velocity out): near the detections a zero sample is constant
    /// velocity, far from them it is a point the fugitive was heading for, not a position
    /// `residual`'s straight line carries off the map.
    Kinematic,
    /// `kinematic` with the course at full weight up to the forecast time (at most
    /// [`KINEMATIC_ANCHOR_MIN`] minutes of it) and fading over the future's first A minutes from
    /// there: at the first future step a zero sample is constant velocity's position, however
    /// long ago the last detection was (below A minutes), where `kinematic` has already faded it.
    KinematicNow,
}

/// `kinematic`: the minutes after the last detection over which its course's weight fades to 0.
pub const KINEMATIC_ANCHOR_MIN: f64 = 60.0;

/// Minutes of the last course flown by `m` minutes after the last detection, its weight falling
/// as 1 − i/A over minute i (Σ over i < m, capped at A).
fn faded_minutes(m: f64, a: f64) -> f64 {
    let m = m.min(a);
    m - m * (m - 1.0) / (2.0 * a)
}

/// A target with its fitted scale (`scale[j]` per axis; empty for `absolute`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FittedTarget {
    pub target: Target,
    pub scale: Vec<[f32; 2]>,
    /// Pin the start position (future index 0) by inpainting, in training and sampling, in the
    /// windows whose last detection is at the start: a detection reports the exact location
    /// (B2), so the model is not asked to regenerate what is observed.
    #[serde(default)]
    pub pin_start: bool,
    /// When set, each detection token also carries its motion to the last detection in units
    /// the encoder can read: [Δt in hours, (x − x_last)/s, (y − y_last)/s] with s this scale
    /// (the 99th percentile of |x − x_last| over the train tokens). In the reference's token
    /// alone a minute is 1/4320 and 100 cells 0.08, so the velocity constant velocity reads
    /// off the last two detections is a faint signal. `None`: the reference's three features.
    #[serde(default)]
    pub token_motion: Option<f32>,
}

impl FittedTarget {
    /// Fits the per-step scale on the train windows.
    pub fn fit(target: Target, windows: &[TrackWindow]) -> Self {
        if target == Target::Absolute || windows.is_empty() {
            return Self { target, scale: vec![], pin_start: false, token_motion: None };
        }
        let scale = (0..HORIZON)
            .map(|j| {
                [0, 1].map(|a| {
                    let mut v: Vec<f64> = windows.iter().map(|w| (w.future[j][a] - target.origin(w, j)[a]).abs() as f64).collect();
                    (crate::engine::models::train::quantile99(&mut v) as f32).max(1e-3)
                })
            })
            .collect();
        Self { target, scale, pin_start: false, token_motion: None }
    }

    /// With the motion features of [`FittedTarget::token_motion`], their scale fitted on `windows`.
    pub fn with_token_motion(self, windows: &[TrackWindow]) -> Self {
        let mut v = Vec::new();
        for w in windows {
            if let Some(l) = w.detections.last() {
                v.extend(w.detections.iter().flat_map(|d| [(d[1] - l[1]).abs() as f64, (d[2] - l[2]).abs() as f64]));
            }
        }
        Self { token_motion: Some((crate::engine::models::train::quantile99(&mut v) as f32).max(1e-3)), ..self }
    }

    /// Features per detection token.
    pub fn token_features(&self) -> usize {
        token_features(self.token_motion.is_some())
    }

    /// The window's pinned start (future index 0, both axes) in model space, from its
    /// detections alone; `None` where nothing is pinned.
    pub fn pin(&self, w: &TrackWindow) -> Option<[f32; 2]> {
        let d = w.detections.last().filter(|d| self.pin_start && d[0] == 0.0)?;
        Some([0, 1].map(|a| self.forward(w, 0, a, d[1 + a])))
    }

    /// Per window (H·2 each): 1 at the pinned start where [`FittedTarget::pin`] pins it, else 0.
    pub fn pin_mask(&self, windows: &[TrackWindow]) -> Vec<f32> {
        self.at_pinned_starts(windows, |_| [1.0; 2])
    }

    /// Per window (H·2 each): the pinned start's values in model space, else 0.
    pub fn pin_values(&self, windows: &[TrackWindow]) -> Vec<f32> {
        self.at_pinned_starts(windows, |v| v)
    }

    /// The (n·H·2) layout of the pins: `f` of each window's pinned start at its future index 0.
    fn at_pinned_starts(&self, windows: &[TrackWindow], f: impl Fn([f32; 2]) -> [f32; 2]) -> Vec<f32> {
        let mut out = vec![0f32; windows.len() * HORIZON * 2];
        for (i, w) in windows.iter().enumerate() {
            if let Some(v) = self.pin(w) {
                out[i * HORIZON * 2..i * HORIZON * 2 + 2].copy_from_slice(&f(v));
            }
        }
        out
    }

    /// Model space of step j, axis a, from a normalised position.
    pub fn forward(&self, w: &TrackWindow, j: usize, a: usize, x: f32) -> f32 {
        match self.scale.get(j) {
            Some(s) => (x - self.target.origin(w, j)[a]) / s[a],
            None => x,
        }
    }

    /// Normalised position from model space.
    pub fn inverse(&self, w: &TrackWindow, j: usize, a: usize, y: f32) -> f32 {
        match self.scale.get(j) {
            Some(s) => self.target.origin(w, j)[a] + y * s[a],
            None => y,
        }
    }
}

impl Target {
    /// The position future step j's target is measured from (normalised).
    pub fn origin(self, w: &TrackWindow, j: usize) -> [f32; 2] {
        let n = w.detections.len();
        match (self, w.detections.last()) {
            (Target::Absolute, _) | (_, None) => [0.0, 0.0],
            (Target::Relative, Some(d)) => [d[1], d[2]],
            (Target::Residual | Target::Kinematic | Target::KinematicNow, Some(d)) if n < 2 => [d[1], d[2]],
            (Target::Residual | Target::Kinematic | Target::KinematicNow, Some(d)) => {
                // Minutes as the baseline counts them (Δt is stored over 4320).
                let minutes = |dt: f32| (dt as f64 * super::world::MAX_STEPS as f64).round();
                let p = w.detections[n - 2];
                let (ago, ago0) = (minutes(d[0]), minutes(p[0]));
                let a = KINEMATIC_ANCHOR_MIN;
                let flown = match self {
                    Target::Kinematic => faded_minutes(ago + j as f64, a),
                    Target::KinematicNow => ago.min(a) + faded_minutes(j as f64, a),
                    _ => ago + j as f64,
                };
                let k = (flown / (ago0 - ago).max(1.0)) as f32;
                [d[1] + k * (d[1] - p[1]), d[2] + k * (d[2] - p[2])]
            }
        }
    }
}

/// The windows as the shared trainer's flat arrays (tokens right-padded to 32).
pub fn window_set(windows: &[TrackWindow], target: &FittedTarget) -> crate::engine::models::train::WindowSet {
    let t = MAX_DETECTIONS;
    let hf = target.token_features();
    let mut ws = crate::engine::models::train::WindowSet { n: windows.len(), t, h: HORIZON, hf, f: 2, g: GLOBAL, ..Default::default() };
    for w in windows {
        for k in 0..t {
            let d = w.detections.get(k).copied().unwrap_or([0.0; 3]);
            ws.history.extend_from_slice(&d);
            if let (Some(s), Some(last)) = (target.token_motion, w.detections.last()) {
                // Padding tokens stay zero.
                let motion = if k < w.detections.len() {
                    [d[0] * MAX_STEPS as f32 / 60.0, (d[1] - last[1]) / s, (d[2] - last[2]) / s]
                } else {
                    [0.0; 3]
                };
                ws.history.extend_from_slice(&motion);
            }
        }
        ws.lengths.push(w.detections.len().max(1));
        ws.global.extend_from_slice(&w.global);
        ws.future.extend(w.future.iter().enumerate().flat_map(|(j, p)| [target.forward(w, j, 0, p[0]), target.forward(w, j, 1, p[1])]));
    }
    if target.pin_start {
        ws.pin_mask = Some(target.pin_mask(windows));
    }
    ws
}

#[cfg(test)]
mod tests {
    use super::super::sim::{Detector, Step};
    use super::*;

    fn episode() -> Episode {
        let steps = (0..50)
            .map(|t| Step {
                t,
                x: 2000 - t as i32 * 7,
                y: 2100,
                speed: 7.0,
                detected_by: (t % 10 == 5).then_some(Detector::Camera),
                helicopter: (0, 0),
            })
            .collect();
        Episode {
            seed: 3,
            detection_factor: 4.0,
            start: (2000, 2100),
            known_hideout: (1214, 607),
            unknown_hideouts: [(1, 2), (3, 4)],
            steps,
        }
    }

    #[test]
    fn windows_follow_the_reference_encoding() {
        let w = windows_of(&episode(), Dataset::Medium, "train", 1);
        assert_eq!(w.len(), 49, "starts 0 … len − 2");
        let w20 = &w[20];
        assert_eq!(w20.future.len(), HORIZON);
        assert!((w20.future[0][0] as f64 - normalise(2000.0 - 140.0)).abs() < 1e-6, "index 0 is the position at the start");
        // Edge padding: past the end the last position repeats.
        assert_eq!(w20.future[100], w20.future[119]);
        // Start forced as a detection, then t = 5 and 15 (≤ 20), oldest first.
        assert_eq!(w20.detections.len(), 3);
        assert!((w20.detections[0][0] - 20.0 / 4320.0).abs() < 1e-7 && (w20.detections[2][0] - 5.0 / 4320.0).abs() < 1e-7);
        assert!((w20.global[0] - 0.5).abs() < 1e-6 && (w20.global[1] - 0.25).abs() < 1e-6 && (w20.global[2] - 20.0 / 4320.0).abs() < 1e-7);
        let ws = window_set(&w, &FittedTarget::fit(Target::Absolute, &w));
        assert_eq!(ws.lengths[20], 3);
        let fitted = FittedTarget::fit(Target::Relative, &w);
        let rel = window_set(&w, &fitted);
        let at = 20 * 120 * 2;
        assert!(
            (rel.future[at] * fitted.scale[0][0] - (w20.future[0][0] - w20.detections[2][1])).abs() < 1e-6,
            "relative: from the last detection, scaled"
        );
        assert!((fitted.inverse(w20, 0, 0, rel.future[at]) - w20.future[0][0]).abs() < 1e-6, "and back");
        assert!(
            rel.future.iter().filter(|v| v.abs() <= 1.0).count() as f64 >= 0.98 * rel.future.len() as f64,
            "the 99th percentile scale puts nearly all targets in ±1"
        );
        assert_eq!(ws.future[at], w20.future[0][0]);
        // Residual: from the constant-velocity baseline's own forecast (in cells), scaled.
        let res = FittedTarget::fit(Target::Residual, &w);
        let cv = super::super::baselines::constant_velocity(w20);
        for j in [0, 59, 119] {
            let origin = res.inverse(w20, j, 0, 0.0) as f64;
            assert!(
                (denormalise(origin) - cv[j][0]).abs() < 1e-2,
                "step {j}: origin {} vs the baseline's {}",
                denormalise(origin),
                cv[j][0]
            );
            let y = window_set(&w, &res).future[20 * 120 * 2 + j * 2];
            assert!((res.inverse(w20, j, 0, y) - w20.future[j][0]).abs() < 1e-5, "and back");
        }
        // Kinematic: the residual's origin while the course's weight is near 1, then it stops
        // (A + 1)/2 minutes of the course out, and the transform still inverts.
        let kin = FittedTarget::fit(Target::Kinematic, &w);
        let (d, p) = (w20.detections[2], w20.detections[1]);
        let (ago, step) = (5.0, 10.0); // minutes: the last detection 5 before the start, the one before 10 earlier
        assert!((d[0] * 4320.0 - ago as f32).abs() < 1e-3 && ((p[0] - d[0]) * 4320.0 - step as f32).abs() < 1e-3);
        let a = KINEMATIC_ANCHOR_MIN;
        assert!(ago + 119.0 > a, "the last step is past the fade");
        let mid = ago + 20.0;
        for (j, flown) in [(0usize, ago - ago * (ago - 1.0) / (2.0 * a)), (20, mid - mid * (mid - 1.0) / (2.0 * a)), (119, (a + 1.0) / 2.0)]
        {
            let want = d[1] as f64 + flown / step * (d[1] - p[1]) as f64;
            assert!((kin.inverse(w20, j, 0, 0.0) as f64 - want).abs() < 1e-6, "step {j}: {} vs {want}", kin.inverse(w20, j, 0, 0.0));
            let y = window_set(&w, &kin).future[20 * 120 * 2 + j * 2];
            assert!((kin.inverse(w20, j, 0, y) - w20.future[j][0]).abs() < 1e-5, "and back");
        }
        // Faded from the forecast time: the first step is constant velocity's (the residual's
        // origin), the last A minutes of the course plus (A + 1)/2 out at most.
        let now = FittedTarget::fit(Target::KinematicNow, &w);
        for (j, flown) in [(0usize, ago), (20, ago + 20.0 - 20.0 * 19.0 / (2.0 * a)), (119, ago + (a + 1.0) / 2.0)] {
            let want = d[1] as f64 + flown / step * (d[1] - p[1]) as f64;
            assert!((now.inverse(w20, j, 0, 0.0) as f64 - want).abs() < 1e-6, "step {j}: {} vs {want}", now.inverse(w20, j, 0, 0.0));
            let y = window_set(&w, &now).future[20 * 120 * 2 + j * 2];
            assert!((now.inverse(w20, j, 0, y) - w20.future[j][0]).abs() < 1e-5, "and back");
        }
        assert!((now.inverse(w20, 0, 0, 0.0) - res.inverse(w20, 0, 0, 0.0)).abs() < 1e-6, "constant velocity at the first step");
        assert!((faded_minutes(1.0, 30.0) - 1.0).abs() < 1e-12 && (faded_minutes(2.0, 30.0) - (2.0 - 1.0 / 30.0)).abs() < 1e-12);
        assert_eq!(faded_minutes(500.0, 30.0), faded_minutes(30.0, 30.0));
        assert_eq!(ws.history.len(), 49 * 32 * 3);
        assert_eq!(ws.future.len(), 49 * 120 * 2);
        assert!(ws.pin_mask.is_none() && rel.pin_mask.is_none(), "nothing pinned unless asked");
    }

    #[test]
    fn the_start_is_pinned_only_where_a_detection_reports_it() {
        let w = windows_of(&episode(), Dataset::Medium, "train", 1);
        let fitted = FittedTarget { pin_start: true, ..FittedTarget::fit(Target::Relative, &w) };
        let ws = window_set(&w, &fitted);
        let mask = ws.pin_mask.as_ref().expect("per-window pins");
        assert_eq!(mask.len(), 49 * HORIZON * 2);
        // Detected at minutes 5, 15, 25, …; the start (minute 0) is the forced first detection.
        for (i, win) in w.iter().enumerate() {
            let pinned = i % 10 == 5 || i == 0;
            let row = &mask[i * HORIZON * 2..(i + 1) * HORIZON * 2];
            assert_eq!((row[0], row[1]), if pinned { (1.0, 1.0) } else { (0.0, 0.0) }, "window {i}");
            assert!(row[2..].iter().all(|&m| m == 0.0), "only index 0 is pinned");
            if pinned {
                // The value comes from the detection and is the truth, in model space.
                let values = fitted.pin(win).unwrap();
                assert!((values[0] - ws.future[i * HORIZON * 2]).abs() < 1e-6 && (values[1] - ws.future[i * HORIZON * 2 + 1]).abs() < 1e-6);
            } else {
                assert!(fitted.pin(win).is_none());
            }
        }
        // Motion tokens: [Δt h, dx/s, dy/s] beside the reference's three; padding stays zero.
        let moving = fitted.clone().with_token_motion(&w);
        let s = moving.token_motion.unwrap();
        let mt = window_set(&w, &moving);
        assert_eq!((mt.hf, mt.history.len()), (6, 49 * 32 * 6));
        let tok = |k: usize| &mt.history[(20 * 32 + k) * 6..(20 * 32 + k + 1) * 6];
        let (w20, last) = (&w[20], w[20].detections[2]);
        assert_eq!(&tok(0)[..3], &w20.detections[0][..], "the reference's features first");
        assert!((tok(0)[3] - 20.0 / 60.0).abs() < 1e-5 && (tok(0)[4] - (w20.detections[0][1] - last[1]) / s).abs() < 1e-6, "{:?}", tok(0));
        assert!((tok(2)[3] - 5.0 / 60.0).abs() < 1e-5 && tok(2)[4] == 0.0 && tok(2)[5] == 0.0, "the last detection is its own origin");
        assert!(tok(3).iter().all(|&v| v == 0.0), "padding");
        // A batch gathers its rows' masks.
        let hb = ws.batch_host(&[15, 20]);
        let pin = hb.pin.unwrap();
        assert_eq!((pin.len(), pin[0], pin[HORIZON * 2]), (2 * HORIZON * 2, 1.0, 0.0));
    }

    #[test]
    fn episodes_round_trip_through_parquet() {
        let e = episode();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("e.parquet");
        crate::engine::parquet::write_parquet_atomic(&p, &episodes_batch(Dataset::Medium, "val", std::slice::from_ref(&e)).unwrap())
            .unwrap();
        let back = read_episodes(&p, 4.0).unwrap();
        assert_eq!(back.len(), 1);
        assert_eq!(back[0].0, "val");
        assert_eq!(back[0].1.steps, e.steps);
        assert_eq!(back[0].1.known_hideout, e.known_hideout);
        assert_eq!(back[0].1.detection_factor, 4.0);
    }

    #[test]
    fn windows_round_trip_through_parquet() {
        let w = windows_of(&episode(), Dataset::Low, "test", 7);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("w.parquet");
        crate::engine::parquet::write_parquet_atomic(&p, &windows_batch(Dataset::Low, &w).unwrap()).unwrap();
        assert_eq!(read_windows(&p).unwrap(), w);
    }
}
