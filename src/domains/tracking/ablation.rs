//! The paper's baselines as published and our departures from them, one at a time.
//!
//! `tcfm_ref` is the reference's CFM (velocity prediction, absolute target, no start pin, the
//! token [Δt, x, y]); `cadence_ref` the reference's GaussianDiffusion on the same inputs (our
//! DDPM is already its schedule and x0 prediction; 100 steps are its ancestral chain). Each
//! ablation variant adds one of our departures to them, trained on the same windows with the
//! same network and budget, so the ablation table says which departure carries a result.

use serde::{Deserialize, Serialize};

use super::dataset::{Dataset, Target};
use super::ModelsConfig;
use crate::engine::models::cfm::CfmPrediction;
use crate::engine::models::Generative;

/// `[ablation]`: which datasets also train the reference models and the one-departure variants,
/// and how the variants are scored.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct AblationConfig {
    /// Datasets that train `tcfm_ref`, `cadence_ref` and one variant per departure
    /// (eleven more trainings each); [] = none. Those not in `run.datasets` are skipped.
    pub datasets: Vec<Dataset>,
    /// Sampling steps each variant is scored at (one-step and many-step).
    pub steps: Vec<usize>,
    /// Samples per window (on the main table's test windows, evaluation seed 0).
    pub k: usize,
}

impl Default for AblationConfig {
    fn default() -> Self {
        Self { datasets: vec![Dataset::Medium, Dataset::High], steps: vec![1, 10], k: 10 }
    }
}

/// One of our departures from the reference's tracking models.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Departure {
    /// The target is the displacement from the last detection (the reference's: positions).
    RelativeTarget,
    /// The target is the displacement from the last detection moved on along its fading course
    /// (`kinematic`, ours since 2026-12-24).
    KinematicTarget,
    /// Future index 0 pinned by inpainting where the last detection is at the window's start.
    StartPin,
    /// Each detection token also carries its Δt and displacement in readable units.
    MotionTokens,
    /// T-CFM's network outputs the data, not the velocity (DDPM's already does).
    DataPrediction,
}

impl Departure {
    pub const ALL: [Departure; 5] =
        [Departure::RelativeTarget, Departure::KinematicTarget, Departure::StartPin, Departure::MotionTokens, Departure::DataPrediction];

    /// The departures the main models make (`[models]`): those that leave its settings as they are.
    pub fn ours(m: &ModelsConfig) -> Vec<Departure> {
        let s = Settings::of(m);
        Self::ALL.into_iter().filter(|&d| s.with(d) == s).collect()
    }

    pub fn name(self) -> &'static str {
        match self {
            Departure::RelativeTarget => "relative_target",
            Departure::KinematicTarget => "kinematic_target",
            Departure::StartPin => "start_pin",
            Departure::MotionTokens => "motion_tokens",
            Departure::DataPrediction => "data_prediction",
        }
    }

    /// The families it changes: the reference's diffusion model already predicts x0.
    pub fn applies_to(self, m: Generative) -> bool {
        self != Departure::DataPrediction || m == Generative::Tcfm
    }
}

/// What the variants vary: the inputs, target and prediction of a tracking model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Settings {
    pub target: Target,
    pub pin_detected_start: bool,
    pub token_motion: bool,
    pub cfm_prediction: CfmPrediction,
}

impl Settings {
    /// The main models' (the config's `[models]`).
    pub fn of(m: &ModelsConfig) -> Self {
        Self { target: m.target, pin_detected_start: m.pin_detected_start, token_motion: m.token_motion, cfm_prediction: m.cfm_prediction }
    }

    /// The reference code's.
    pub fn reference() -> Self {
        Self { target: Target::Absolute, pin_detected_start: false, token_motion: false, cfm_prediction: CfmPrediction::Velocity }
    }

    pub fn with(self, d: Departure) -> Self {
        match d {
            Departure::RelativeTarget => Self { target: Target::Relative, ..self },
            Departure::KinematicTarget => Self { target: Target::Kinematic, ..self },
            Departure::StartPin => Self { pin_detected_start: true, ..self },
            Departure::MotionTokens => Self { token_motion: true, ..self },
            Departure::DataPrediction => Self { cfm_prediction: CfmPrediction::Data, ..self },
        }
    }
}

/// A reference model, alone (`None`) or with one departure.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Variant(pub Option<Departure>);

impl Variant {
    /// The reference first, then one per departure.
    pub fn all() -> impl Iterator<Item = Variant> {
        std::iter::once(Variant(None)).chain(Departure::ALL.into_iter().map(|d| Variant(Some(d))))
    }

    pub fn settings(self) -> Settings {
        self.0.map_or(Settings::reference(), |d| Settings::reference().with(d))
    }

    /// The families trained for it.
    pub fn models(self) -> Vec<Generative> {
        Generative::ALL.into_iter().filter(|&m| self.0.is_none_or(|d| d.applies_to(m))).collect()
    }

    /// Its folder under `train/<dataset>/ablation/`.
    pub fn folder(self) -> String {
        self.0.map_or("ref".into(), |d| format!("ref+{}", d.name()))
    }

    /// Its models' folder relative to the train stage's: `<dataset>/ablation/<folder>`.
    pub fn set_name(self, d: Dataset) -> String {
        format!("{}/ablation/{}", d.name(), self.folder())
    }

    /// The metric rows' model name: `tcfm_ref`, `cadence_ref`, `tcfm_ref+start_pin`, ….
    pub fn model_name(self, m: Generative) -> String {
        let family = m.pick("tcfm_ref", "cadence_ref");
        self.0.map_or(family.to_string(), |d| format!("{family}+{}", d.name()))
    }
}

/// The ablation's datasets that this run simulates.
pub fn datasets(cfg: &super::TrackingConfig) -> Vec<Dataset> {
    cfg.ablation.datasets.iter().copied().filter(|d| cfg.run.datasets.contains(d)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_variant_is_the_reference_with_exactly_one_departure() {
        let r = Settings::reference();
        let vs: Vec<Variant> = Variant::all().collect();
        assert_eq!(vs.len(), 6);
        assert_eq!(vs[0].settings(), r);
        for v in &vs[1..] {
            let s = v.settings();
            let changed = [
                s.target != r.target,
                s.pin_detected_start != r.pin_detected_start,
                s.token_motion != r.token_motion,
                s.cfm_prediction != r.cfm_prediction,
            ];
            assert_eq!(changed.iter().filter(|&&c| c).count(), 1, "{}", v.folder());
        }
        // The quick models are the reference with their departures, and those are ours.
        let quick = ModelsConfig::profile(crate::engine::models::Profile::Quick);
        let ours = Departure::ours(&quick);
        assert_eq!(ours, [Departure::KinematicTarget, Departure::StartPin, Departure::MotionTokens, Departure::DataPrediction]);
        assert_eq!(ours.into_iter().fold(r, Settings::with), Settings::of(&quick));
        let relative = ModelsConfig { target: Target::Relative, ..quick };
        assert_eq!(Departure::ours(&relative)[0], Departure::RelativeTarget, "the target named is the config's");
        // The paper profile is the reference.
        assert_eq!(r, Settings::of(&ModelsConfig::profile(crate::engine::models::Profile::Paper)));
        // DDPM already predicts data: that variant trains T-CFM alone.
        assert_eq!(Variant(Some(Departure::DataPrediction)).models(), vec![Generative::Tcfm]);
        assert_eq!(Variant(None).model_name(Generative::Ddpm), "cadence_ref");
        assert_eq!(Variant(Some(Departure::StartPin)).model_name(Generative::Tcfm), "tcfm_ref+start_pin");
    }
}
