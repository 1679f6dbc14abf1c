//! The forecast pipeline's parameters. `pipelines/forecast.toml` lists every one with its default;
//! unknown keys are refused so that a typo never silently falls back to a default.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ForecastConfig {
    pub run: RunConfig,
    pub clean: CleanConfig,
    pub segment: SegmentConfig,
    pub resample: ResampleConfig,
    pub window: WindowConfig,
    pub evaluate: EvaluateConfig,
    pub models: crate::domains::forecast::models::tcfm::ModelsConfig,
    pub report: ReportConfig,
}

/// What the report prints beside our own tables.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ReportConfig {
    pub paper_table: PaperTable,
}

/// A published table of the T-CFM paper printed beside ours (`../shared/reference/paper-tables.md`).
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum PaperTable {
    #[default]
    None,
    /// Table II: the authors' Cessna (n202ga), FlightBERT against T-CFM, MAE and RMSE at 0/15/30 min.
    #[serde(rename = "table_ii")]
    TableII,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// Files or folders of OpenSky data ingested into `<workdir>/store` before the ETL.
    pub input: Vec<PathBuf>,
    /// An existing raw store to read instead of `input`.
    pub store: Option<PathBuf>,
    pub workdir: PathBuf,
    /// Where each report is also copied, as `<reports_dir>/<run-id>/` (none: the run writes
    /// nothing outside its workdir).
    pub reports_dir: Option<PathBuf>,
    /// A trained forecast run's workdir: its models are scored on this run's windows instead
    /// of training new ones (`pipeline evaluate --model`); every window is then scored.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub models: Option<PathBuf>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct CleanConfig {
    /// Drop a row whose `time - lastcontact` exceeds this (OpenSky keeps a state 15 s after contact).
    pub max_contact_age_s: f64,
    /// A row whose `lastposupdate` equals the previous row's carries no new position: drop it.
    pub drop_repeated_positions: bool,
    pub min_alt_m: f64,
    pub max_alt_m: f64,
    /// Reported ground speed above this is not physical for the traffic we forecast.
    pub max_speed_ms: f64,
    pub max_vertrate_ms: f64,
    /// Speed implied by two consecutive positions above this marks the second as a jump (spoofing, glitches).
    pub max_implied_speed_ms: f64,
    /// After this many consecutive jumps the new positions are believed and the old anchor is dropped.
    pub jump_reset_after: usize,
    /// Which test flags altitude spikes (flagged values are interpolated, the rows kept).
    pub altitude_filter: AltitudeFilter,
    /// `hampel`'s parameters.
    pub hampel: HampelConfig,
    /// The second altitude test: altitude moving faster than the reported vertical rate says.
    pub vertrate_check: VertrateCheckConfig,
    /// `traffic`'s `FilterAboveSigmaMedian` cascade (in feet, as traffic does).
    pub altitude_filter_kernels: Vec<usize>,
    pub remove_onground: bool,
    /// Barometric (OpenSky `baroaltitude`) or geometric (`geoaltitude`); the other is never mixed in.
    pub altitude_source: AltitudeSource,
}

/// The altitude spike test of the clean stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AltitudeFilter {
    /// A Hampel test on the running median's residual with a robust (MAD) scale and a floor in
    /// feet: flags 0.0x % of clean traffic and catches spikes of 1,000 ft (ARCHITECTURE.md).
    #[default]
    Hampel,
    /// traffic's literal rule (e² > √medfilt(e²) in feet): flags a fifth of ordinary traffic.
    Traffic,
    /// No altitude test.
    None,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AltitudeSource {
    #[default]
    Baro,
    Geo,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct HampelConfig {
    /// Points in the running median and in the MAD window (odd).
    pub window: usize,
    /// A point is a spike when its residual exceeds this many robust standard deviations
    /// (1.4826 × the MAD of the residuals around it)…
    pub n_sigma: f64,
    /// …and this floor in feet (level flight has a MAD of zero; barometric altitude is quantised to 25 ft).
    pub floor_ft: f64,
}

impl Default for HampelConfig {
    fn default() -> Self {
        Self { window: 11, n_sigma: 5.0, floor_ft: 300.0 }
    }
}

/// Altitude against the reported vertical rate (a separate message of the transponder): the
/// residual r = altitude − ∫ vertical rate dt stays nearly constant on real flights (savan: 99.9 %
/// of 60-s stretches within 86 m) and jumps or ramps where the altitude glitches (traffic's `ga`
/// sample holds minutes-long linear ramps back from glitched values at 15 m/s while the aircraft
/// reports level flight, which no spike test can see). See `clean::vertrate_outliers`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct VertrateCheckConfig {
    pub enabled: bool,
    /// Residual allowed around its running level, in feet (25-ft quantisation, the lag between
    /// the altitude and the velocity message at the start of a climb).
    pub slack_ft: f64,
    /// Further residual allowed per second of the last step between points (the trapezoid of
    /// the rate over a coarse cadence, a rate change between two messages), m/s.
    pub step_ms: f64,
    /// Further residual allowed per second since the last accepted point (the rate's rounding to
    /// 64 ft/min, barometric against GNSS rate), m/s.
    pub drift_ms: f64,
    /// Time constant of the residual's running level, seconds: the level follows real drift and
    /// not a ramp (a ramp at v m/s leaves it v · tau behind).
    pub tau_s: f64,
    /// Steps longer than this are not judged: the reported rate is instantaneous, and over a
    /// minute a climb's rate moves by 10 m/s (the authors' 1-min n202ga segments), seconds.
    pub max_step_s: f64,
    /// A climb or descent rate (2 m/s or more) unchanged for longer than this has stopped
    /// updating (a climb reported at one value for minutes while the altitude does otherwise):
    /// points under a stale or missing rate are not judged, seconds.
    pub stale_after_s: f64,
    /// Flagged points that agree among themselves for this long are believed (a real level
    /// change the rate did not report, a rate that stopped updating), seconds.
    pub believe_after_s: f64,
}

impl Default for VertrateCheckConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            slack_ft: 200.0,
            step_ms: 3.0,
            drift_ms: 0.5,
            tau_s: 60.0,
            max_step_s: 20.0,
            stale_after_s: 60.0,
            believe_after_s: 120.0,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct SegmentConfig {
    /// Split a track where two consecutive points are more than this apart (traffic's 10 min).
    pub max_gap_s: i64,
    /// Also start a new flight when the callsign changes.
    pub split_on_callsign: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ResampleConfig {
    pub step_s: i64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct WindowConfig {
    pub history: usize,
    pub future: usize,
    pub stride: usize,
    /// Fractions of flights (not windows) in train/val/test, each flight drawn by a hash of its
    /// id. 15 % each for val and test: the committed sample's ~100 flights that hold windows
    /// gave 6 test flights at 10 % (binomial spread ±3), too few to judge a model.
    pub split: [f64; 3],
    pub seed: u64,
    /// Leave out windows holding a point interpolated across a longer gap between raw positions
    /// (a flight keeps its lost-position stretches, training data does not get straight lines).
    pub max_position_gap_s: i64,
    /// A committed split instead of the seeded one: a CSV with columns `segment`, `icao24`,
    /// `start_time`, `end_time` (Unix s, inclusive) and `split` (`train`, `val` or `test`), such
    /// as the T-CFM authors' `n202ga/segments.csv`. Flights are cut to those spans (one piece
    /// per span, id `segment_<n>`); points outside every span are left out and counted.
    pub split_file: Option<std::path::PathBuf>,
    /// With a split file: this share of its train spans is held out as validation, each span
    /// drawn by the same seeded hash as the flights (0: the file's own val spans only). The
    /// authors' n202ga file has none, and without validation flights neither the spread nor
    /// patience can be fitted.
    pub split_file_val: f64,
}

/// The split the evaluate stage scores (serde names as in the config files).
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum EvalSplit {
    #[default]
    Test,
    Val,
    /// Every window of the three splits: for models trained on another store (`run.models`),
    /// none of whose flights they saw.
    All,
}

impl EvalSplit {
    pub fn name(self) -> &'static str {
        match self {
            EvalSplit::Test => "test",
            EvalSplit::Val => "val",
            EvalSplit::All => "all",
        }
    }
    /// Left out of saved configs when it is the default, so earlier fingerprints stand.
    fn is_test(&self) -> bool {
        *self == EvalSplit::Test
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct EvaluateConfig {
    /// Which windows are scored: `test` (the report's) or `val` (where model choices are judged).
    #[serde(skip_serializing_if = "EvalSplit::is_test")]
    pub split: EvalSplit,
    /// Evaluation seeds 0..seeds; results are reported as mean ± std over them.
    pub seeds: u64,
    /// Samples drawn per window by the generative models.
    pub k: usize,
    pub kalman: crate::domains::forecast::models::baselines::KalmanConfig,
    /// Resamples of the test flights behind the report's 90 % intervals on its goals (0: none).
    pub flight_bootstrap: usize,
    /// The seed of those resamples.
    pub bootstrap_seed: u64,
}

impl Default for EvaluateConfig {
    fn default() -> Self {
        Self { split: EvalSplit::Test, seeds: 3, k: 10, kalman: Default::default(), flight_bootstrap: 1000, bootstrap_seed: 0 }
    }
}

impl crate::engine::pipeline::ConfigDefaults for ForecastConfig {
    fn with_profile(p: crate::engine::models::Profile) -> Self {
        Self { models: crate::domains::forecast::models::tcfm::ModelsConfig::profile(p), ..Self::default() }
    }
}

impl Default for ForecastConfig {
    fn default() -> Self {
        Self {
            run: RunConfig::default(),
            clean: CleanConfig::default(),
            segment: SegmentConfig::default(),
            resample: ResampleConfig::default(),
            window: WindowConfig::default(),
            evaluate: EvaluateConfig::default(),
            models: Default::default(),
            report: ReportConfig::default(),
        }
    }
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            input: vec![PathBuf::from("data/opensky")],
            store: None,
            workdir: PathBuf::from("work/forecast"),
            reports_dir: None,
            models: None,
        }
    }
}

impl Default for CleanConfig {
    fn default() -> Self {
        Self {
            max_contact_age_s: 15.0,
            drop_repeated_positions: true,
            min_alt_m: -500.0,
            max_alt_m: 20_000.0,
            max_speed_ms: 400.0,
            max_vertrate_ms: 120.0,
            max_implied_speed_ms: 400.0,
            jump_reset_after: 5,
            altitude_filter: AltitudeFilter::default(),
            hampel: HampelConfig::default(),
            vertrate_check: VertrateCheckConfig::default(),
            altitude_filter_kernels: vec![17, 53],
            remove_onground: false,
            altitude_source: AltitudeSource::default(),
        }
    }
}

impl Default for SegmentConfig {
    fn default() -> Self {
        Self { max_gap_s: 600, split_on_callsign: true }
    }
}

impl Default for ResampleConfig {
    fn default() -> Self {
        Self { step_s: 30 }
    }
}

impl Default for WindowConfig {
    fn default() -> Self {
        Self {
            history: 10,
            future: 60,
            stride: 1,
            split: [0.7, 0.15, 0.15],
            seed: 42,
            max_position_gap_s: 120,
            split_file: None,
            split_file_val: 0.0,
        }
    }
}

impl ForecastConfig {
    pub fn load(path: &Path) -> Result<Self> {
        let cfg: Self = crate::engine::pipeline::read_config(path, "forecast")?;
        cfg.validate().with_context(|| format!("invalid config {}", path.display()))?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<()> {
        // A NaN compares false with everything, so range checks alone would let it through.
        if let Ok(v) = toml::Value::try_from(self) {
            crate::engine::util::ensure_finite(&v, "")?;
        }
        let c = &self.clean;
        anyhow::ensure!(
            c.min_alt_m < c.max_alt_m,
            "clean.min_alt_m ({}) must be below clean.max_alt_m ({}): no altitude could pass",
            c.min_alt_m,
            c.max_alt_m
        );
        for (key, v) in [
            ("clean.max_contact_age_s", c.max_contact_age_s),
            ("clean.max_speed_ms", c.max_speed_ms),
            ("clean.max_vertrate_ms", c.max_vertrate_ms),
            ("clean.max_implied_speed_ms", c.max_implied_speed_ms),
        ] {
            anyhow::ensure!(v > 0.0, "{key} must be > 0, got {v}");
        }
        anyhow::ensure!(self.resample.step_s > 0, "resample.step_s must be > 0");
        anyhow::ensure!(self.window.history >= 1, "window.history must be >= 1");
        anyhow::ensure!(self.window.future >= 1, "window.future must be >= 1");
        anyhow::ensure!(self.window.stride >= 1, "window.stride must be >= 1");
        let s: f64 = self.window.split.iter().sum();
        anyhow::ensure!(
            self.window.split.iter().all(|f| *f >= 0.0) && (s - 1.0).abs() < 1e-6,
            "window.split must be three non-negative fractions summing to 1, got {:?}",
            self.window.split
        );
        anyhow::ensure!(
            (0.0..1.0).contains(&self.window.split_file_val),
            "window.split_file_val must be a share in [0, 1), got {}",
            self.window.split_file_val
        );
        anyhow::ensure!(
            self.evaluate.split != EvalSplit::All || self.run.models.is_some(),
            "evaluate.split = \"all\" scores the training windows too: it is only for models trained on another store (run.models, `pipeline evaluate --model`)"
        );
        anyhow::ensure!(self.evaluate.seeds >= 1 && self.evaluate.k >= 1, "evaluate.seeds and evaluate.k must be >= 1");
        anyhow::ensure!(
            self.models.replicas >= 1 && self.evaluate.seeds >= self.models.replicas as u64,
            "models.replicas must be >= 1 and at most evaluate.seeds (seed s samples replica s mod replicas), got {} replicas and {} seeds",
            self.models.replicas,
            self.evaluate.seeds
        );
        anyhow::ensure!(self.segment.max_gap_s > 0, "segment.max_gap_s must be > 0");
        let h = &self.clean.hampel;
        anyhow::ensure!(h.window >= 3 && h.window % 2 == 1, "clean.hampel.window must be odd and at least 3, got {}", h.window);
        anyhow::ensure!(h.n_sigma > 0.0 && h.floor_ft >= 0.0, "clean.hampel: n_sigma must be > 0 and floor_ft >= 0");
        let v = &self.clean.vertrate_check;
        anyhow::ensure!(
            v.slack_ft >= 0.0
                && v.step_ms >= 0.0
                && v.drift_ms >= 0.0
                && v.tau_s > 0.0
                && v.max_step_s > 0.0
                && v.stale_after_s > 0.0
                && v.believe_after_s > 0.0,
            "clean.vertrate_check: slack_ft, step_ms and drift_ms must be >= 0, tau_s, max_step_s, stale_after_s and believe_after_s > 0"
        );
        anyhow::ensure!(self.clean.altitude_filter_kernels.iter().all(|k| k % 2 == 1), "clean.altitude_filter_kernels must be odd");
        let knee = self.models.altitude_knee_ft;
        anyhow::ensure!(knee.is_finite() && knee >= 0.0, "models.altitude_knee_ft must be >= 0 feet (0: linear), got {knee}");
        anyhow::ensure!(
            knee == 0.0 || self.models.target != crate::domains::forecast::models::target::TargetKind::Absolute,
            "models.altitude_knee_ft compresses displacements: it needs a relative target, not models.target = \"absolute\""
        );
        anyhow::ensure!(
            self.models.frame == crate::domains::forecast::models::target::Frame::Map
                || self.models.target != crate::domains::forecast::models::target::TargetKind::Absolute,
            "models.frame = \"{}\" measures each window from its last point: it needs a relative target, not models.target = \"absolute\"",
            crate::engine::util::serde_name(&self.models.frame)
        );
        Ok(())
    }

    /// Shortest flight that is sure to give one window's worth of grid points, in seconds.
    pub fn min_flight_duration_s(&self) -> i64 {
        (self.window.history + self.window.future) as i64 * self.resample.step_s
    }

    /// Canonical text of one section, used in stage fingerprints.
    pub fn section_json<T: Serialize>(section: &T) -> String {
        serde_json::to_string(section).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_committed_config_lists_the_defaults() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/forecast.toml");
        let file = ForecastConfig::load(&path).unwrap();
        let d = ForecastConfig::default();
        assert_eq!(file.models, d.models, "[models] of {} differs from the quick profile", path.display());
        assert_eq!(
            (&file.clean, &file.segment, &file.resample, &file.window, &file.evaluate, &file.report),
            (&d.clean, &d.segment, &d.resample, &d.window, &d.evaluate, &d.report)
        );
        let n202ga = ForecastConfig::load(&path.with_file_name("forecast-n202ga.toml")).unwrap();
        assert_eq!(n202ga.report.paper_table, PaperTable::TableII, "the authors' data prints their Table II");
    }

    /// A NaN passes every range check by comparing false, and an empty altitude band drops every
    /// row: both are refused before any data is read, naming the key.
    #[test]
    fn a_config_value_of_nan_or_an_empty_altitude_band_is_refused_by_key() {
        let parse = |text: &str| crate::engine::pipeline::parse_config::<ForecastConfig>(text).and_then(|c| c.validate().map(|_| c));
        let err = |text: &str| parse(text).unwrap_err().to_string();
        assert!(err("[clean]\nmax_speed_ms = nan\n").contains("clean.max_speed_ms is NaN"), "{}", err("[clean]\nmax_speed_ms = nan\n"));
        assert!(err("[clean.hampel]\nn_sigma = inf\n").contains("clean.hampel.n_sigma is inf"));
        assert!(
            err("[clean]\nmin_alt_m = 20000\nmax_alt_m = 100\n").contains("clean.min_alt_m (20000) must be below clean.max_alt_m (100)")
        );
        assert!(err("[clean]\nmax_implied_speed_ms = 0\n").contains("clean.max_implied_speed_ms must be > 0"));
        assert!(parse("[clean]\nmin_alt_m = -100\nmax_alt_m = 15000\n").is_ok());
        // A frame measures from the last point: the absolute target has none.
        let framed = err("[models]\ntarget = \"absolute\"\naltitude_knee_ft = 0\nframe = \"heading\"\n");
        assert!(framed.contains("models.frame = \"heading\"") && framed.contains("needs a relative target"), "{framed}");
        assert!(err("[models]\nframe = \"north_up\"\n").contains("north_up"));
    }

    #[test]
    fn every_window_is_scored_only_for_models_trained_elsewhere() {
        let mut cfg: ForecastConfig = toml::from_str("[evaluate]\nsplit = \"all\"\n").unwrap();
        assert_eq!(cfg.evaluate.split, EvalSplit::All);
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("run.models"), "{err}");
        cfg.run.models = Some("work/forecast".into());
        cfg.validate().unwrap();
        for (knee, target, says) in
            [("-5.0", "increments_position", ">= 0 feet"), ("1000.0", "absolute", "relative target"), ("1000.0", "increments_position", "")]
        {
            let cfg: ForecastConfig = toml::from_str(&format!("[models]\naltitude_knee_ft = {knee}\ntarget = \"{target}\"\n")).unwrap();
            match cfg.validate() {
                Err(e) => {
                    assert!(!says.is_empty() && e.to_string().contains("models.altitude_knee_ft") && e.to_string().contains(says), "{e}")
                }
                Ok(()) => assert!(says.is_empty(), "knee {knee} with {target} passed"),
            }
        }
    }
}
