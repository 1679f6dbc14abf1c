//! Domains plug in here: each is a folder with a type implementing [`Domain`] and one line in
//! [`registry`]. `pipeline run <name>` dispatches on the name.

pub mod forecast;
pub mod planning;
pub mod tracking;

use std::path::PathBuf;

use anyhow::Result;

/// What `pipeline run <domain>` was asked to do.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    pub config: Option<PathBuf>,
    pub store: Option<PathBuf>,
    pub input: Vec<PathBuf>,
    pub workdir: Option<PathBuf>,
    pub until: Option<String>,
    pub force: bool,
    pub quiet: bool,
    pub progress: bool,
    /// "quick", "standard" or "paper": replaces the config's `[models]` with that profile's defaults.
    pub profile: Option<String>,
    /// Overrides `evaluate.seeds`.
    pub seeds: Option<u64>,
    /// Domains with several datasets (tracking: low, medium, high or all; planning: the maze).
    pub dataset: Option<String>,
    /// Planning: Multi2D (random goals) only.
    pub multi_task: bool,
    /// Forecast: score the models of this trained run instead of training (`pipeline evaluate`).
    pub models: Option<PathBuf>,
}

/// How a run ended when it did not fail.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Outcome {
    /// Input files named on stderr and skipped (exit status 2, as `ingest dump`).
    pub skipped_inputs: usize,
}

pub trait Domain: Sync {
    fn name(&self) -> &'static str;
    fn about(&self) -> &'static str;
    /// Stage names in run order (what `--until` accepts).
    fn stages(&self) -> &'static [&'static str];
    fn run(&self, opts: &RunOptions) -> Result<Outcome>;
}

pub fn registry() -> Vec<&'static dyn Domain> {
    vec![&forecast::Forecast, &tracking::Tracking, &planning::Planning]
}

pub fn find(name: &str) -> Result<&'static dyn Domain> {
    let all = registry();
    all.iter().copied().find(|d| d.name() == name).ok_or_else(|| {
        let names: Vec<&str> = all.iter().map(|d| d.name()).collect();
        anyhow::anyhow!("unknown pipeline {name:?}; available: {}", names.join(", "))
    })
}
