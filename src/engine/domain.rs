//! The seam between the engine and a domain: what `pipeline run <domain>` was asked to do, how
//! a run ended, and the [`Domain`] interface a domain folder implements.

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
    /// Take this stage's and the earlier stages' artefacts as they stand (another binary's too).
    pub reuse: Option<String>,
    pub force: bool,
    pub quiet: bool,
    pub progress: bool,
    /// "quick", "standard" or "paper": replaces the config's `[models]` with that profile's defaults.
    pub profile: Option<String>,
    /// Overrides `evaluate.seeds`.
    pub seeds: Option<u64>,
    /// Domains with several datasets: the one to run (its own names), or all.
    pub dataset: Option<String>,
    /// Domains with a multi-goal task: that task only.
    pub multi_task: bool,
    /// Score the models of this trained run instead of training (`pipeline evaluate`).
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
    /// One report from the workdirs of a run split one dataset per workdir (`pipeline report`,
    /// as a cluster runs it), written to the configured workdir's `report/`.
    fn union_report(&self, _opts: &RunOptions, _parts: &[PathBuf]) -> Result<()> {
        anyhow::bail!("{} does not run one dataset per workdir, so it has no parts to report on together", self.name())
    }
}
