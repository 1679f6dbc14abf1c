//! The paper's planners as published and our departures from them, one at a time.
//!
//! `diffuser_ref` is Diffuser's Maze2D planner (reference A5): x0 prediction, T = 64 / 256 /
//! 256, uniform step draws, its six channels, its path windows, the start observation and
//! [goal, 0, 0] pinned; `tcfm_ref` the same with the reference's CFM (velocity prediction,
//! Euler steps). Both train on the same stream, network and budget as our models; each variant
//! adds one of the departures our models make, so the ablation says which departure carries a
//! score, and the claims are judged on the published planners.

use serde::{Deserialize, Serialize};

use super::dataset::{PlanContext, PlanPins, PlanWindows};
use super::maze::MazeKind;
use super::PlanningConfig;
use crate::engine::models::cfm::CfmPrediction;
use crate::engine::models::Generative;

/// `[ablation]`: which mazes also train the published planners and the one-departure variants.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct AblationConfig {
    /// Mazes that train `tcfm_ref`, `diffuser_ref` and one variant per departure (up to nine
    /// more trainings each, at the `[models]` network and budget); [] = none. Those not in
    /// `run.mazes` are skipped.
    pub mazes: Vec<MazeKind>,
    /// Which of them: the published planners and the departures' variants, or the published
    /// planners alone. Left out of the config's JSON at its default, so the train stage's
    /// fingerprint of runs before the key existed stands.
    #[serde(skip_serializing_if = "AblationVariants::is_default")]
    pub variants: AblationVariants,
}

impl Default for AblationConfig {
    fn default() -> Self {
        Self { mazes: vec![MazeKind::Medium, MazeKind::Large], variants: AblationVariants::default() }
    }
}

/// `ablation.variants`: what an ablation maze trains beside the main models.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AblationVariants {
    /// `tcfm_ref`, `diffuser_ref` and one variant of each per departure (up to nine trainings).
    #[default]
    PublishedAndDepartures,
    /// `tcfm_ref` and `diffuser_ref` alone (two trainings): the paper's claims judged at a
    /// budget where nine more trainings per maze do not fit (the standard profile on 2 cores).
    Published,
}

impl AblationVariants {
    fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

/// One of our departures from Diffuser's planner.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Departure {
    /// The plan clock and both ends' positions beside every step (`models.context`).
    ContextChannels,
    /// A share of the training draws at the one-step start (`models.one_step_share`).
    OneStepDraws,
    /// Windows cut from the expert's trips (`data.windows`) instead of Diffuser's paths.
    TripWindows,
    /// Other entries pinned at the plan's ends (`models.pins`) than A5's observations.
    Pins,
    /// T-CFM's network outputs the data, not the velocity (Diffuser's already does).
    DataPrediction,
}

impl Departure {
    pub const ALL: [Departure; 5] =
        [Departure::ContextChannels, Departure::OneStepDraws, Departure::TripWindows, Departure::Pins, Departure::DataPrediction];

    pub fn name(self) -> &'static str {
        match self {
            Departure::ContextChannels => "context_channels",
            Departure::OneStepDraws => "one_step_draws",
            Departure::TripWindows => "trip_windows",
            Departure::Pins => "pins",
            Departure::DataPrediction => "data_prediction",
        }
    }

    /// The families it changes: Diffuser already predicts x0.
    pub fn applies_to(self, m: Generative) -> bool {
        self != Departure::DataPrediction || m == Generative::Tcfm
    }
}

/// What the variants vary: a planner's channels, training draws, windows, pins and prediction.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Settings {
    pub context: PlanContext,
    pub one_step_share: f64,
    pub windows: PlanWindows,
    pub pins: PlanPins,
    pub cfm_prediction: CfmPrediction,
}

impl Settings {
    /// The main models' (the config's `[models]` and `data.windows`).
    pub fn of(cfg: &PlanningConfig) -> Self {
        let m = &cfg.models;
        Self {
            context: m.context,
            one_step_share: m.one_step_share,
            windows: cfg.data.windows,
            pins: m.pins,
            cfm_prediction: m.cfm_prediction,
        }
    }

    /// Diffuser's (A5) and the reference CFM's.
    pub fn reference() -> Self {
        Self {
            context: PlanContext::Diffuser,
            one_step_share: 0.0,
            windows: PlanWindows::Paths,
            pins: PlanPins::Observations,
            cfm_prediction: CfmPrediction::Velocity,
        }
    }

    /// These settings with `d` taken from `main`'s.
    pub fn with(self, d: Departure, main: &Settings) -> Self {
        match d {
            Departure::ContextChannels => Self { context: main.context, ..self },
            Departure::OneStepDraws => Self { one_step_share: main.one_step_share, ..self },
            Departure::TripWindows => Self { windows: main.windows, ..self },
            Departure::Pins => Self { pins: main.pins, ..self },
            Departure::DataPrediction => Self { cfm_prediction: main.cfm_prediction, ..self },
        }
    }

    /// The departures `main` makes from the reference (a setting left at the reference's is none).
    pub fn departures(&self) -> Vec<Departure> {
        let r = Self::reference();
        Departure::ALL.into_iter().filter(|&d| r.with(d, self) != r).collect()
    }
}

/// A published planner, alone (`None`) or with one departure, for the main models' settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Variant {
    pub departure: Option<Departure>,
    main: Settings,
}

impl Variant {
    /// The published planners first, then one variant per departure the main models make.
    pub fn all(main: Settings) -> Vec<Variant> {
        std::iter::once(None).chain(main.departures().into_iter().map(Some)).map(|departure| Variant { departure, main }).collect()
    }

    pub fn settings(self) -> Settings {
        let r = Settings::reference();
        self.departure.map_or(r, |d| r.with(d, &self.main))
    }

    /// The families trained for it.
    pub fn models(self) -> Vec<Generative> {
        Generative::ALL.into_iter().filter(|&m| self.departure.is_none_or(|d| d.applies_to(m))).collect()
    }

    /// Its folder under `train/<maze>/ablation/`.
    pub fn folder(self) -> String {
        self.departure.map_or("ref".into(), |d| format!("ref+{}", d.name()))
    }

    /// Its models' folder relative to the train stage's: `<maze>/ablation/<folder>`.
    pub fn set_name(self, k: MazeKind) -> String {
        format!("{}/ablation/{}", k.name(), self.folder())
    }

    /// The metric rows' model name: `tcfm_ref`, `diffuser_ref`, `tcfm_ref+context_channels`, ….
    pub fn model_name(self, m: Generative) -> String {
        let family = reference_name(m);
        self.departure.map_or(family.to_string(), |d| format!("{family}+{}", d.name()))
    }
}

/// The published planner of a family: `tcfm_ref` or `diffuser_ref`.
pub fn reference_name(m: Generative) -> &'static str {
    m.pick("tcfm_ref", "diffuser_ref")
}

/// The ablation's mazes that this run trains.
pub fn mazes(cfg: &PlanningConfig) -> Vec<MazeKind> {
    cfg.ablation.mazes.iter().copied().filter(|k| cfg.run.mazes.contains(k)).collect()
}

/// The variants that maze `k` trains beside the main models (none off the ablation's mazes).
pub fn variants(cfg: &PlanningConfig, k: MazeKind) -> Vec<Variant> {
    if !mazes(cfg).contains(&k) {
        return Vec::new();
    }
    let mut all = Variant::all(Settings::of(cfg));
    if cfg.ablation.variants == AblationVariants::Published {
        all.retain(|v| v.departure.is_none());
    }
    all
}

/// What of `[ablation]` the train stage's fingerprint holds: the mazes that train variants and,
/// where not the default, which variants.
pub fn fingerprint(cfg: &PlanningConfig) -> String {
    let ks = mazes(cfg);
    match cfg.ablation.variants {
        AblationVariants::PublishedAndDepartures => serde_json::to_string(&ks),
        v => serde_json::to_string(&(ks, v)),
    }
    .unwrap_or_default()
}

/// The window kinds a maze's models train on: the main models' first, then the variants' others.
pub fn window_kinds(cfg: &PlanningConfig, k: MazeKind) -> Vec<PlanWindows> {
    let mut kinds = vec![cfg.data.windows];
    for v in variants(cfg, k) {
        let w = v.settings().windows;
        if !kinds.contains(&w) {
            kinds.push(w);
        }
    }
    kinds
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::models::Profile;

    #[test]
    fn each_variant_is_the_published_planner_with_exactly_one_departure() {
        let cfg = PlanningConfig::default();
        let main = Settings::of(&cfg);
        let r = Settings::reference();
        let vs = Variant::all(main);
        // Our pins are A5's: the default models make four departures, not five.
        assert_eq!(
            main.departures(),
            vec![Departure::ContextChannels, Departure::OneStepDraws, Departure::TripWindows, Departure::DataPrediction]
        );
        assert_eq!(vs.len(), 5);
        assert_eq!(vs[0].settings(), r);
        for v in &vs[1..] {
            let s = v.settings();
            let changed = [
                s.context != r.context,
                s.one_step_share != r.one_step_share,
                s.windows != r.windows,
                s.pins != r.pins,
                s.cfm_prediction != r.cfm_prediction,
            ];
            assert_eq!(changed.iter().filter(|&&c| c).count(), 1, "{}", v.folder());
        }
        // The main models are the published planner with every departure.
        assert_eq!(main.departures().into_iter().fold(r, |s, d| s.with(d, &main)), main);
        // Diffuser's settings (the paper profile, its windows) make none.
        let mut paper = PlanningConfig { models: super::super::ModelsConfig::profile(Profile::Paper), ..PlanningConfig::default() };
        paper.data.windows = PlanWindows::Paths;
        assert_eq!(Settings::of(&paper), r);
        assert_eq!(Variant::all(Settings::of(&paper)).len(), 1);
        // Pins other than A5's are a departure of their own.
        let mut pinned = cfg.clone();
        pinned.models.pins = PlanPins::Positions;
        assert!(Settings::of(&pinned).departures().contains(&Departure::Pins));
        // Diffuser already predicts data: that variant trains T-CFM alone.
        let data = vs.iter().find(|v| v.departure == Some(Departure::DataPrediction)).unwrap();
        assert_eq!(data.models(), vec![Generative::Tcfm]);
        assert_eq!(vs[0].model_name(Generative::Ddpm), "diffuser_ref");
        assert_eq!(vs[1].model_name(Generative::Tcfm), "tcfm_ref+context_channels");
        assert_eq!(vs[1].set_name(MazeKind::Large), "large/ablation/ref+context_channels");
    }

    #[test]
    fn only_the_ablation_mazes_cut_diffusers_path_windows_too() {
        let mut cfg = PlanningConfig::default();
        cfg.ablation.mazes = vec![MazeKind::Large, MazeKind::Medium];
        cfg.run.mazes = vec![MazeKind::Umaze, MazeKind::Large];
        assert_eq!(mazes(&cfg), vec![MazeKind::Large]);
        assert_eq!(window_kinds(&cfg, MazeKind::Large), vec![PlanWindows::TripsStretched, PlanWindows::Paths]);
        assert_eq!(window_kinds(&cfg, MazeKind::Umaze), vec![PlanWindows::TripsStretched]);
    }
}
