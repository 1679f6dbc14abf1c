//! T-CFM as a [`Forecaster`]: normalise the history, draw K samples with N Euler steps, and
//! un-normalise. Windows are sampled in batches (one network call covers many windows).

use burn::prelude::*;
use serde::{Deserialize, Serialize};

use super::target::TargetTransform;
use super::{Forecaster, Pos};
use crate::domains::forecast::data::Normalisation;
use crate::engine::models::train::TrainConfig;
use crate::engine::models::unet::{Cond, ConditionalUnet1d, UnetConfig};
use crate::engine::models::{Sampler, TrainedUnet};

/// Everything that defines a T-CFM run. `profile` picks the defaults: "quick" (a small network
/// and few steps, minutes on 2 cores), "standard" (quick's network trained until validation
/// stops improving, at most 20,000 steps) or "paper" (the reference's sizes and steps).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ModelsConfig {
    pub profile: crate::engine::models::Profile,
    pub device: crate::engine::models::DeviceKind,
    pub sigma: f64,
    /// Euler steps used for the main evaluation.
    pub sampling_steps: usize,
    /// Test windows evaluated (evenly spaced over the split; 0 = all). The reference uses 100.
    pub eval_windows: usize,
    /// Windows sampled per network call.
    pub eval_batch: usize,
    /// The sampling-steps study: T-CFM's accuracy and time per window at each N ...
    pub steps_study: Vec<usize>,
    /// ... on this many test windows (0 = all).
    pub steps_study_windows: usize,
    /// Diffusion steps T of the DDPM baseline (the reference: 100).
    pub ddpm_timesteps: usize,
    /// Steps of the DDPM main evaluation (= T: the reference's ancestral chain; fewer: DDIM).
    pub ddpm_sampling_steps: usize,
    /// What T-CFM's network outputs: `velocity` (the reference) or `data` (see [`crate::engine::models::cfm::CfmPrediction`]).
    pub cfm_prediction: crate::engine::models::cfm::CfmPrediction,
    /// "absolute" (the reference: normalised positions), "residual" (displacement from the
    /// constant-velocity extrapolation of the last history point), "relative" (displacement from the
    /// last history point) or "increments" (from the step before), see `TargetTransform`.
    pub target: super::target::TargetKind,
    /// "none" (the reference) or "step": a pinned clock channel beside the future (see [`super::target::FutureClock`]).
    pub clock: super::target::FutureClock,
    /// Relative targets: the altitude's displacement is linear within ± this many feet and
    /// logarithmic beyond (0: linear, as before), see `TargetTransform::altitude_knee`.
    pub altitude_knee_ft: f64,
    /// "none" (the reference), "rotations" or "rotations_and_speeds": the learnt models (T-CFM, DDPM, FlightBERT-style)
    /// train on the windows and `augment_copies` turned copies of each (see
    /// [`crate::domains::forecast::stages::window::turned_copies`]).
    pub augment: crate::domains::forecast::data::Augment,
    pub augment_copies: usize,
    /// With "rotations_and_speeds": the copies' speeds are scaled by up to this factor, either
    /// way (see [`crate::domains::forecast::data::Augment::RotationsAndSpeeds`]).
    pub augment_speed_max: f64,
    /// With the `kinematic` target: the future steps over which the last history velocity's
    /// weight falls to 0 for longitude and latitude (0: it stays 1 to the horizon), see
    /// [`super::target::TargetTransform::anchored`].
    pub kinematic_anchor_steps: usize,
    /// What the history encoder sees: "positions" (the reference's, with displacements beside
    /// them for relative targets) or "motion" (no longitude or latitude), see [`super::target::HistoryKind`].
    pub history: super::target::HistoryKind,
    /// "map" (normalised lon/lat) or "heading" (along and across the last step's track, in
    /// lengths of that step), see [`super::target::Frame`].
    pub frame: super::target::Frame,
    /// "none" (as sampled), "fitted", "coverage" or "coverage_and_floor": the samples' spread
    /// about their mean scaled per step and feature to the validation flights' errors, see [`super::spread`].
    pub spread: super::spread::Spread,
    /// "all" (one calibration) or "altitude_level" (windows whose history holds its altitude
    /// calibrated apart from the others), see [`super::spread::SpreadBy`].
    pub spread_by: super::spread::SpreadBy,
    /// "none" (as sampled) or "constant_velocity" (each window's samples moved toward the
    /// constant-velocity forecast by weights fitted on the validation flights, apart for steady
    /// histories), see [`super::spread::MeanToward`].
    pub mean_toward: super::spread::MeanToward,
    /// Each learnt model (T-CFM, DDPM, FlightBERT-style) trained this many times, replica r with
    /// training seeds `train.seed + r` and `flightbert.seed + r` (which also redraw the turned
    /// copies); evaluation seed s samples replica s mod this (see [`super::Replicas`]), so the
    /// reports' ± over seeds is over trainings too. Replica 0 lives in `train/`, the others in
    /// `train/replicas/<r>/`; `pipeline serve` and `predict` use replica 0.
    pub replicas: usize,
    pub unet: UnetConfig,
    pub train: TrainConfig,
    pub flightbert: super::flightbert::FlightBertConfig,
}

impl Default for ModelsConfig {
    fn default() -> Self {
        Self::profile(crate::engine::models::Profile::Quick)
    }
}

impl ModelsConfig {
    /// The settings that decide the trained weights (the train stage's fingerprint): the
    /// evaluation settings (eval windows, steps study, sampling steps) are left out, so changing
    /// them never retrains.
    ///
    /// Without augmentation it is what it was before the option existed (trained models stay
    /// current).
    pub fn training_part(&self) -> impl Serialize + '_ {
        #[derive(Serialize)]
        #[serde(untagged)]
        enum Part<A, B> {
            Plain(A),
            Augmented(A, B),
        }
        #[derive(Serialize)]
        #[serde(untagged)]
        enum Knee<P> {
            Linear(P),
            Knee(P, f64),
        }
        let base = (
            self.device,
            self.sigma,
            self.ddpm_timesteps,
            self.cfm_prediction,
            &self.target,
            &self.unet,
            &self.train,
            self.flightbert.training_part(),
            self.clock,
        );
        let part = match self.augment {
            crate::domains::forecast::data::Augment::None => Part::Plain(base),
            crate::domains::forecast::data::Augment::Rotations => {
                Part::Augmented(base, serde_json::json!([self.augment, self.augment_copies]))
            }
            crate::domains::forecast::data::Augment::RotationsAndSpeeds => {
                Part::Augmented(base, serde_json::json!([self.augment, self.augment_copies, self.augment_speed_max]))
            }
        };
        // Added later, like the augmentation: without a knee, what it was before.
        let knee = if self.altitude_knee_ft > 0.0 { Knee::Knee(part, self.altitude_knee_ft) } else { Knee::Linear(part) };
        // Added later still: with the first choices, what it was before.
        let later = (self.history, self.spread);
        let part = if later == Default::default() { Part::Plain(knee) } else { Part::Augmented(knee, later) };
        // And the anchor: at its first length (or without the kinematic target) as before.
        let anchored = self.target == super::target::TargetKind::Kinematic && self.kinematic_anchor_steps != super::target::KINEMATIC_STEPS;
        let part = if anchored { Part::Augmented(part, Some(self.kinematic_anchor_steps)) } else { Part::Plain(part) };
        // And the frame: on the map's axes as before.
        let part = if self.frame == super::target::Frame::Map { Part::Plain(part) } else { Part::Augmented(part, Some(self.frame)) };
        // And the replicas: one training per model as before.
        let part = if self.replicas == 1 { Part::Plain(part) } else { Part::Augmented(part, Some(self.replicas)) };
        // And the spread's groups: one for every window as before.
        let part =
            if self.spread_by == super::spread::SpreadBy::All { Part::Plain(part) } else { Part::Augmented(part, Some(self.spread_by)) };
        // And the samples' mean: as drawn before.
        if self.mean_toward == super::spread::MeanToward::None {
            Part::Plain(part)
        } else {
            Part::Augmented(part, Some(self.mean_toward))
        }
    }

    /// The config replica `r` trains with: the training seeds moved by `r`.
    pub fn replica(&self, r: usize) -> Self {
        let mut c = self.clone();
        c.train.seed += r as u64;
        c.flightbert.seed += r as u64;
        c
    }

    pub fn profile(p: crate::engine::models::Profile) -> Self {
        match p {
            // At 1,600 steps the quick models' validation loss still fell 1.4 % per 100 steps
            // (savan + ga): the budget binds, not the network, so this trains quick's longer.
            // Measured (savan + ga, 2026-12-17): with quick's constant rate and patience 5 × 100
            // steps, T-CFM stopped at 4,900 steps on a noisy plateau while its validation loss
            // had fallen 2 % per 300 steps just before; so the rate decays (cosine, to a tenth)
            // and patience is 10 × 200 steps. FlightBERT-style at 5× quick's steps without
            // validation got worse on the test flights (ADE 34.7 → 49.6 km), and chosen by its
            // validation BCE (1,000 steps) still worse (43.7): its weights are chosen by the
            // validation flights' ADE. Trained this long, the models overfit the few training
            // flights (on the validation flights standard scored worse than quick: T-CFM ADE
            // 31.06 against 29.37 km); with three turned copies of every window (2026-12-18)
            // 28.29 km, and 16.8 % better than FlightBERT-style on the paper's average against
            // 11.3 % (quick gains nothing from them: 29.50 km). On the test flights it went the
            // other way (README, "Measured").
            crate::engine::models::Profile::Standard => {
                let q = Self::profile(crate::engine::models::Profile::Quick);
                Self {
                    profile: p,
                    // 100 windows (the reference's count) over 16 test flights moved the paper's
                    // average by 4 points against 1,000 (2026-12-18: test 25.0 against 20.7 %,
                    // validation 16.8 against 13.3 %); 1,000 of the ~4,000 cost minutes here.
                    eval_windows: 1000,
                    augment: crate::domains::forecast::data::Augment::Rotations,
                    train: TrainConfig {
                        steps: 16_000,
                        lr_schedule: crate::engine::models::train::LrSchedule::Cosine,
                        val_every: 200,
                        checkpoint_every: 500,
                        patience: 10,
                        ..q.train
                    },
                    flightbert: super::flightbert::FlightBertConfig {
                        steps: 10 * q.flightbert.steps,
                        val_every: 100,
                        patience: 5,
                        ..q.flightbert
                    },
                    ..q
                }
            }
            crate::engine::models::Profile::Paper => Self {
                profile: p,
                device: crate::engine::models::DeviceKind::Flex,
                sigma: 0.0,
                sampling_steps: 100,
                eval_windows: 100,
                eval_batch: 16,
                steps_study: vec![1, 2, 5, 10, 20, 50, 100],
                steps_study_windows: 100,
                ddpm_timesteps: 100,
                ddpm_sampling_steps: 100,
                cfm_prediction: crate::engine::models::cfm::CfmPrediction::Velocity,
                target: super::target::TargetKind::Absolute,
                clock: super::target::FutureClock::None,
                altitude_knee_ft: 0.0,
                augment: Default::default(),
                augment_copies: 3,
                augment_speed_max: 2.0,
                kinematic_anchor_steps: super::target::KINEMATIC_STEPS,
                history: Default::default(),
                frame: Default::default(),
                spread: Default::default(),
                spread_by: Default::default(),
                mean_toward: Default::default(),
                // "Three models per method (different seeds)", as the paper's tables.
                replicas: 3,
                unet: UnetConfig::default(),
                train: TrainConfig { steps: 500_000, ema_start: 2000, val_every: 2000, checkpoint_every: 2000, ..TrainConfig::default() },
                // FlightBERT++'s encoder width and depth; its batch and schedule are not ours to copy on 30-s data.
                flightbert: super::flightbert::FlightBertConfig {
                    d_model: 768,
                    n_heads: 4,
                    n_layers: 4,
                    d_ff: 768,
                    steps: 20_000,
                    batch_size: 64,
                    lr: 1e-4,
                    seed: 0,
                    val_every: 0,
                    patience: 0,
                    // FlightBERT++'s own decoding.
                    decode: super::flightbert::FlightBertDecode::Thresholds,
                },
            },
            crate::engine::models::Profile::Quick => Self {
                profile: p,
                device: crate::engine::models::DeviceKind::Flex,
                sigma: 0.0,
                sampling_steps: 10,
                eval_windows: 100,
                eval_batch: 32,
                steps_study: vec![1, 2, 5, 10, 20, 50, 100],
                steps_study_windows: 20,
                ddpm_timesteps: 100,
                ddpm_sampling_steps: 10,
                // Judged on the savan + ga validation flights: ADE 30.9 → 28.5 km, implausible steps 43 → 14 %.
                cfm_prediction: crate::engine::models::cfm::CfmPrediction::Data,
                // Judged on the same validation flights (2026-12-17, seeds 0–2, 10 steps), against
                // `relative`: implausible sampled steps 11.2 → 0.34 % (they were turns and speeds
                // from `relative`'s per-step noise), ADE 29.19 → 29.15 km, the paper's average vs
                // FlightBERT-style −11.7 → −12.5 %; `increments` on all three features: 0.52 %,
                // 29.81 km, −8.5 % (its altitude and near-term cells lose).
                //
                // Then (2026-12-21, docs/log.md; savan + ga validation flights, seed 0): the
                // kinematic target (a zero sample flies constant velocity at first), motion
                // histories (no absolute position to read a route off), an 80 %-coverage spread
                // fitted on the validation flights and a 100-ft altitude knee, together: the first
                // step's MAE 1.76 / 1.63 / 1.17 → 0.92 / 0.85 / 1.03× constant velocity's
                // (lon/lat/alt), the 80 % band's coverage 0.54–0.77 → 0.76–0.85, ADE 29.07 → 28.56
                // km; on n202ga's flights (models of savan + ga) the first step 15.8× → 3.7×.
                target: super::target::TargetKind::Kinematic,
                clock: super::target::FutureClock::None,
                altitude_knee_ft: 100.0,
                augment: Default::default(),
                augment_copies: 3,
                augment_speed_max: 2.0,
                kinematic_anchor_steps: super::target::KINEMATIC_STEPS,
                history: super::target::HistoryKind::Motion,
                // Judged (2026-12-22, docs/log.md; savan + ga validation flights, training
                // seeds 0 and 1, then the same models on Paris and n202ga): each window in its
                // heading frame with the speed channel, against the map's axes: the first step
                // 0.88 / 0.86 → 0.69 / 0.64× constant velocity's on lon / lat; on n202ga's
                // flights T-CFM's ADE 75 → 51–58 km, on Paris 13.6 → 11.9–12.8 km.
                frame: super::target::Frame::HeadingAndSpeed,
                // Judged (2026-12-24, docs/log.md; the same trained weights, savan + ga
                // validation flights, then the test flights, Paris and n202ga): a floor under the
                // coverage factor, kept for the altitude, takes its validation CRPS at 15 / 30 min
                // 3 % lower with the 80 % band still at 80 %; on the test flights −4 / −8 → −14 /
                // −11 % against the best baseline.
                spread: super::spread::Spread::CoverageAndFloor,
                // Judged (2026-12-24, docs/log.md; the same trained weights, savan + ga
                // validation flights, then the test flights, Paris and n202ga): the altitude
                // calibrated apart for level and other histories takes the test flights' altitude
                // band at 15 min 0.86 → 0.80 (validation 0.80 → 0.80, Paris 0.74 → 0.80), its
                // CRPS within 1 % everywhere; longitude and latitude as before.
                spread_by: super::spread::SpreadBy::AltitudeLevel,
                // Judged (2026-12-25, docs/log.md; the same trained weights, fitted on the savan +
                // ga validation flights, judged on the test flights, Paris and n202ga): the first
                // step on n202ga's jets 3.93 / 1.87 → 2.03 / 1.36× constant velocity's (lon /
                // lat), on the test flights 0.85 / 0.84 → 0.81 / 0.81×; CRPS within 1 % elsewhere.
                mean_toward: super::spread::MeanToward::ConstantVelocity,
                // Three trainings per learnt model, as the paper's "three models per method":
                // the goals are judged over trainings, not over one training's draws.
                replicas: 3,
                unet: UnetConfig { dim: 16, ..UnetConfig::default() },
                // Until validation stops improving, within what 2 cores train in the main job's
                // ~15 minutes (side by side: 2,400 steps take what 1,600 did one after the other).
                train: TrainConfig {
                    steps: 2400,
                    lr: 1e-3,
                    ema_start: 100,
                    val_every: 50,
                    checkpoint_every: 100,
                    patience: 4,
                    ..TrainConfig::default()
                },
                // Judged (2026-12-24, docs/log.md; the same three trainings' weights, 1,000
                // savan + ga validation windows): expected longitude and latitude changes
                // against FlightBERT++'s thresholds, ADE 29.45 → 27.19 km, longitude MAE at 15 /
                // 30 min −11 / −17 %; expected altitude changes drift (MAE at 15 min 716 → 1,756
                // ft), so the altitude keeps the thresholds.
                flightbert: super::flightbert::FlightBertConfig {
                    decode: super::flightbert::FlightBertDecode::ExpectedHorizontal,
                    ..Default::default()
                },
            },
        }
    }
}

impl ModelsConfig {
    /// Sampling steps of a model's main evaluation.
    pub fn sampling_steps_of(&self, model: crate::engine::models::Generative) -> usize {
        model.pick(self.sampling_steps, self.ddpm_sampling_steps)
    }
}

/// Forecast's part of a trained model's card: everything `pipeline predict --model <dir>`
/// needs besides the weights and the network.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct ForecastCard {
    pub normalisation: Normalisation,
    pub target: TargetTransform,
    pub sampling_steps: usize,
    pub history: usize,
    pub step_s: i64,
    /// The samples' fitted spread (`models.spread`, `models.spread_by`), its keys at the card's
    /// top level as before the two options were one struct.
    #[serde(flatten)]
    pub calibration: super::spread::Calibration,
}

/// A trained U-Net model (T-CFM or DDPM) as a forecaster.
pub struct TcfmForecaster {
    pub unet: TrainedUnet,
    pub norm: Normalisation,
    pub target: TargetTransform,
    pub steps: usize,
    /// The samples' spread, per window by its history (empty: as sampled).
    pub calibration: super::spread::Calibration,
}

impl TcfmForecaster {
    /// On the CPU ("flex"), sampling runs the fused path (see [`TrainedUnet::new`]).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        sampler: Sampler,
        net: ConditionalUnet1d,
        norm: Normalisation,
        target: TargetTransform,
        steps: usize,
        batch: usize,
        device_kind: crate::engine::models::DeviceKind,
        device: Device,
    ) -> Self {
        Self { unet: TrainedUnet::new(sampler, net, device_kind, device, batch), norm, target, steps, calibration: Default::default() }
    }

    /// The model of a card's domain part (its normalisation, target and spread).
    pub fn from_card(unet: TrainedUnet, card: ForecastCard, steps: usize) -> Self {
        Self { unet, norm: card.normalisation, target: card.target, steps, calibration: card.calibration }
    }

    /// Samples for many windows: `k` per window, windows in chunks of the model's batch.
    pub fn forecast_many(&self, histories: &[Vec<Pos>], future: usize, k: usize, seed: u64) -> anyhow::Result<Vec<Vec<Vec<Pos>>>> {
        let r = self.norm.ranges();
        let device = &self.unet.device;
        let mut out = Vec::with_capacity(histories.len());
        // The clock's pin is the same for every window: built once, its values repeated per chunk.
        let f = self.target.channels();
        let clock = self.target.clock_pin(future);
        for (c, chunk) in histories.chunks(self.unet.batch).enumerate() {
            let t = chunk[0].len();
            let hf = self.target.history_features();
            let hists_n: Vec<Vec<[f64; 3]>> = chunk.iter().map(|h| super::target::normalised(h, &self.norm)).collect();
            let mut flat = Vec::with_capacity(chunk.len() * t * hf);
            for hist_n in &hists_n {
                self.target.encode_history(hist_n, &mut flat);
            }
            let hist = Tensor::<3>::from_data(TensorData::new(flat, [chunk.len(), t, hf]), device);
            let pin = clock.as_ref().map(|(mask, one)| crate::engine::models::cfm::Pin {
                mask: crate::engine::models::noise::tensor3(mask.clone(), [1, future, f], device),
                values: crate::engine::models::noise::tensor3(one.repeat(chunk.len()), [chunk.len(), future, f], device),
            });
            let v = self.unet.sample(&Cond::tokens(hist), chunk.len(), future, k, self.steps, seed, c, pin.as_ref())?;
            for (w, hist_n) in hists_n.iter().enumerate() {
                let mut samples: Vec<Vec<Pos>> = (0..k)
                    .map(|s| {
                        let base = (w * k + s) * future * f;
                        let fut_n = self.target.decode_future(hist_n, future, |j, c| v[base + j * f + c] as f64);
                        fut_n.into_iter().map(|p| [0, 1, 2].map(|c| r[c].denormalise(p[c]))).collect()
                    })
                    .collect();
                self.calibration.apply(&mut samples, &chunk[w]);
                out.push(samples);
            }
        }
        Ok(out)
    }
}

impl Forecaster for TcfmForecaster {
    fn name(&self) -> String {
        self.unet.sampler.generative().name().into()
    }
    fn forecast(&self, history: &[Pos], future: usize, _step_s: f64, k: usize, seed: u64) -> anyhow::Result<Vec<Vec<Pos>>> {
        Ok(self.forecast_many(&[history.to_vec()], future, k, seed)?.swap_remove(0))
    }
    fn forecast_batch(
        &self,
        histories: &[Vec<Pos>],
        future: usize,
        _step_s: f64,
        k: usize,
        seed: u64,
    ) -> anyhow::Result<Vec<Vec<Vec<Pos>>>> {
        self.forecast_many(histories, future, k, seed)
    }
    fn sampling_steps(&self) -> i64 {
        self.steps as i64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::models::Profile;

    /// `--profile` over a config whose [models] was edited (2026-12-17 lost a validation run to
    /// it: the edited target was replaced without a word): the profile wins, and the edit is reported.
    #[test]
    fn a_command_line_profile_reports_the_edit_it_replaces() {
        let mut edited = ModelsConfig {
            target: crate::domains::forecast::models::target::TargetKind::Increments,
            ..ModelsConfig::profile(Profile::Quick)
        };
        assert!(Profile::apply("standard", &mut edited, Profile::Quick, ModelsConfig::profile).unwrap());
        assert_eq!(edited, ModelsConfig::profile(Profile::Standard));
        let mut plain = ModelsConfig::profile(Profile::Quick);
        assert!(!Profile::apply("quick", &mut plain, Profile::Quick, ModelsConfig::profile).unwrap());
        assert!(Profile::apply("normal", &mut plain, Profile::Quick, ModelsConfig::profile).is_err());
    }

    #[test]
    fn augmentation_off_leaves_the_training_fingerprint_as_it_was() {
        // The quick profile as it was before any of the later options (knee, history, spread).
        let q = ModelsConfig {
            altitude_knee_ft: 0.0,
            history: Default::default(),
            spread: Default::default(),
            spread_by: Default::default(),
            mean_toward: Default::default(),
            frame: super::super::target::Frame::Map,
            replicas: 1,
            ..ModelsConfig::profile(Profile::Quick)
        };
        let before_the_option =
            (q.device, q.sigma, q.ddpm_timesteps, q.cfm_prediction, &q.target, &q.unet, &q.train, q.flightbert.training_part(), q.clock);
        fn text<T: Serialize>(v: &T) -> String {
            serde_json::to_string(v).unwrap()
        }
        assert_eq!(text(&q.training_part()), serde_json::to_string(&before_the_option).unwrap());
        let more = ModelsConfig { augment_copies: 5, ..q.clone() };
        assert_eq!(text(&more.training_part()), text(&q.training_part()), "copies do not matter while augmentation is off");
        let on = ModelsConfig { augment: crate::domains::forecast::data::Augment::Rotations, ..q.clone() };
        let on5 = ModelsConfig { augment_copies: 5, ..on.clone() };
        assert!(text(&on.training_part()) != text(&q.training_part()) && text(&on5.training_part()) != text(&on.training_part()));
        // The turned copies' fingerprint as it was before speeds existed ...
        assert!(text(&on.training_part()).contains(r#"["rotations",3]"#), "{}", text(&on.training_part()));
        assert_eq!(text(&ModelsConfig { augment_speed_max: 3.0, ..on.clone() }.training_part()), text(&on.training_part()));
        // ... and speeds, with their factor, retrain.
        let fast = ModelsConfig { augment: crate::domains::forecast::data::Augment::RotationsAndSpeeds, ..q.clone() };
        let faster = ModelsConfig { augment_speed_max: 3.0, ..fast.clone() };
        assert!(text(&fast.training_part()) != text(&on.training_part()) && text(&faster.training_part()) != text(&fast.training_part()));
        // The kinematic anchor's length retrains only with the kinematic target.
        let kq = ModelsConfig::profile(Profile::Quick);
        let never = ModelsConfig { kinematic_anchor_steps: 0, ..kq.clone() };
        assert!(text(&never.training_part()) != text(&kq.training_part()));
        let inc = ModelsConfig { target: super::super::target::TargetKind::IncrementsPosition, ..q.clone() };
        assert_eq!(text(&ModelsConfig { kinematic_anchor_steps: 0, ..inc.clone() }.training_part()), text(&inc.training_part()));
        let knee = ModelsConfig { altitude_knee_ft: 1000.0, ..q.clone() };
        assert!(text(&knee.training_part()) != text(&q.training_part()), "a knee retrains");
        // Each frame retrains.
        let framed = [super::super::target::Frame::Heading, super::super::target::Frame::HeadingAndSpeed]
            .map(|frame| text(&ModelsConfig { frame, ..kq.clone() }.training_part()));
        let map = text(&ModelsConfig { frame: super::super::target::Frame::Map, ..kq.clone() }.training_part());
        assert!(framed[0] != map && framed[1] != map && framed[0] != framed[1]);
        // More trainings retrain; one is what it was before the option.
        let twice = text(&ModelsConfig { replicas: 2, ..q.clone() }.training_part());
        assert!(twice != text(&q.training_part()) && twice != text(&ModelsConfig { replicas: 3, ..q.clone() }.training_part()));
        let r = kq.replica(2);
        assert_eq!(
            (r.train.seed, r.flightbert.seed, ModelsConfig { train: kq.train.clone(), flightbert: kq.flightbert.clone(), ..r }),
            (kq.train.seed + 2, kq.flightbert.seed + 2, kq.clone())
        );
    }

    #[test]
    fn the_standard_profile_trains_quicks_network_longer_and_stops_on_validation() {
        let (q, st) = (ModelsConfig::profile(Profile::Quick), ModelsConfig::profile(Profile::Standard));
        assert_eq!(Profile::from_name("standard").unwrap(), Profile::Standard);
        assert!(Profile::from_name("normal").unwrap_err().to_string().contains("`quick`, `standard`, `paper`"));
        assert_eq!((&st.unet, st.sampling_steps, st.cfm_prediction, &st.target), (&q.unet, q.sampling_steps, q.cfm_prediction, &q.target));
        assert!(st.train.steps >= 5 * q.train.steps && st.train.patience > 0 && st.train.lr == q.train.lr);
        assert_eq!(
            (q.augment, st.augment),
            (crate::domains::forecast::data::Augment::None, crate::domains::forecast::data::Augment::Rotations),
            "standard trains on turned copies too"
        );
        assert!(st.eval_windows >= 10 * q.eval_windows, "the reference report is scored on enough windows to tell models apart");
        assert!(
            st.flightbert.steps >= 5 * q.flightbert.steps && st.flightbert.val_every > 0 && st.flightbert.patience > 0,
            "the baseline is trained longer too, its steps chosen on validation"
        );
        assert_eq!((st.flightbert.d_model, st.flightbert.n_layers), (q.flightbert.d_model, q.flightbert.n_layers));
    }
}
