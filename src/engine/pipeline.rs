//! Stage bookkeeping shared by every domain: a stage re-runs only when its fingerprint
//! (code version, its config, its upstream's fingerprint) changed or its outputs are gone.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::engine::stage::StageSummary;
use crate::engine::util;

/// Identity of the code that computes a stage: the package version plus the executable's size
/// and modification time, so a rebuilt binary never trusts artefacts of an older one.
pub fn code_identity() -> String {
    let exe = std::env::current_exe().ok().and_then(|p| std::fs::metadata(p).ok());
    let stamp = exe
        .map(|m| {
            let mtime = m.modified().ok().and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok()).map_or(0, |d| d.as_nanos());
            format!("{}-{mtime}", m.len())
        })
        .unwrap_or_default();
    format!("{}+{stamp}", env!("CARGO_PKG_VERSION"))
}

#[derive(Debug, Serialize, Deserialize)]
struct StageRecord {
    stage: String,
    fingerprint: String,
    /// The fingerprint without the code's identity (its config and upstream only): what
    /// `--reuse` checks. Records written before it existed lack it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    inputs: Option<String>,
    summary: StageSummary,
    finished_at: String,
}

pub struct StageRunner {
    pub workdir: PathBuf,
    pub force: bool,
    pub quiet: bool,
    /// Stages whose finished artefacts are taken as they stand even when another binary made
    /// them (`--reuse STAGE`: that stage and those before it), provided their config and
    /// upstream did not change: hours of training survive a change to the evaluation code.
    pub reuse: Vec<String>,
}

pub struct StageResult {
    pub fingerprint: String,
    pub summary: StageSummary,
    pub skipped: bool,
}

impl StageRunner {
    pub fn dir(&self, stage: &str) -> PathBuf {
        self.workdir.join(stage)
    }

    /// The record a stage left when it last finished (None if it never did or it is unreadable).
    fn record(&self, stage: &str) -> Option<StageRecord> {
        serde_json::from_str(&std::fs::read_to_string(self.dir(stage).join("_stage.json")).ok()?).ok()
    }

    /// The summary a stage left when it last finished (None if it never did or its record is unreadable).
    pub fn summary(&self, stage: &str) -> Option<StageSummary> {
        self.record(stage).map(|r| r.summary)
    }

    /// Runs `f` unless a previous run with the same fingerprint left all `outputs` in place.
    pub fn run(
        &self,
        stage: &str,
        inputs: &[&str],
        outputs: &[PathBuf],
        f: impl FnOnce(&Path) -> Result<StageSummary>,
    ) -> Result<StageResult> {
        let inputs_fingerprint = util::fingerprint(std::iter::once(stage).chain(inputs.iter().copied()));
        if self.reuse.iter().any(|r| r == stage) {
            return self.reused(stage, &inputs_fingerprint, outputs);
        }
        let code = code_identity();
        let mut parts = vec![stage, code.as_str()];
        parts.extend_from_slice(inputs);
        let fingerprint = util::fingerprint(parts);
        let dir = self.dir(stage);
        let record_path = dir.join("_stage.json");
        if !self.force {
            if let Some(rec) = self.record(stage) {
                if rec.fingerprint == fingerprint && outputs.iter().all(|o| o.exists()) {
                    if !self.quiet {
                        println!("{} (up to date, skipped)", rec.summary.line());
                    }
                    return Ok(StageResult { fingerprint, summary: rec.summary, skipped: true });
                }
            }
        }
        std::fs::create_dir_all(&dir)?;
        // A stale record must not vouch for half-replaced outputs if this run dies.
        let _ = std::fs::remove_file(&record_path);
        let summary = f(&dir)?;
        if !self.quiet {
            println!("{}", summary.line());
        }
        let rec = StageRecord {
            stage: stage.into(),
            fingerprint: fingerprint.clone(),
            inputs: Some(inputs_fingerprint),
            summary: summary.clone(),
            finished_at: util::now_iso(),
        };
        util::write_json_atomic(&record_path, &rec)?;
        Ok(StageResult { fingerprint, summary, skipped: false })
    }

    /// A stage named by `--reuse`: its record and outputs as they stand, its recorded
    /// fingerprint passed downstream (so the stages after it re-run under this binary). An
    /// error when it never finished here, an output is gone, or its config or upstream changed.
    fn reused(&self, stage: &str, inputs_fingerprint: &str, outputs: &[PathBuf]) -> Result<StageResult> {
        let dir = self.dir(stage);
        let rec = self
            .record(stage)
            .with_context(|| format!("--reuse: stage {stage} has no finished record in {} (run it first)", dir.display()))?;
        if let Some(missing) = outputs.iter().find(|o| !o.exists()) {
            anyhow::bail!("--reuse: stage {stage}'s output {} is gone; run without --reuse to make it again", missing.display());
        }
        match rec.inputs.as_deref() {
            Some(recorded) if recorded != inputs_fingerprint => anyhow::bail!(
                "--reuse: stage {stage}'s config or upstream changed since it ran ({}); run without --reuse to make it again",
                rec.finished_at
            ),
            Some(_) => {}
            None => eprintln!(
                "--reuse: stage {stage}'s record ({}) predates config checks: its artefacts are taken as they stand",
                rec.finished_at
            ),
        }
        if !self.quiet {
            println!("{} (reused: made {})", rec.summary.line(), rec.finished_at);
        }
        Ok(StageResult { fingerprint: rec.fingerprint, summary: rec.summary, skipped: true })
    }
}

/// What a declared stage is called with: its name and its upstream stage's fingerprint (empty
/// for the first), to pass on to [`StageRunner::run`].
pub struct StageCall<'a> {
    pub name: &'static str,
    pub upstream: &'a str,
}

/// One stage of a domain's declared list: a name (what `--until` accepts) and what it does
/// with the run's context (typically one [`StageRunner::run`]).
pub struct Stage<'a, C> {
    pub name: &'static str,
    #[allow(clippy::type_complexity)]
    run: Box<dyn Fn(&C, &StageRunner, &StageCall) -> Result<StageResult> + 'a>,
}

impl<'a, C> Stage<'a, C> {
    pub fn new(name: &'static str, run: impl Fn(&C, &StageRunner, &StageCall) -> Result<StageResult> + 'a) -> Self {
        Self { name, run: Box::new(run) }
    }
}

impl<'a, C: 'a> Stage<'a, C> {
    /// The `report` stage of a domain: `report.md` written from what the upstream stages left,
    /// fingerprinted by the upstream and by the folder it is also published to (`published`).
    pub fn report(
        published: impl Fn(&C) -> Option<&Path> + 'a,
        write: impl Fn(&C, &StageRunner, &StageCall, &Path) -> Result<StageSummary> + 'a,
    ) -> Self {
        Self::new("report", move |c: &C, r: &StageRunner, s: &StageCall| {
            let to = published(c).map(|d| d.to_string_lossy().into_owned()).unwrap_or_default();
            r.run(s.name, &[s.upstream, &to], &[r.dir(s.name).join("report.md")], |dir| write(c, r, s, dir))
        })
    }
}

/// Runs the declared stages in order, up to and including `until` (all when `None`), each
/// with its upstream's fingerprint.
pub fn run_stages<C>(stages: &[Stage<C>], ctx: &C, runner: &StageRunner, until: Option<&str>) -> Result<()> {
    let last = match until {
        None => stages.len().saturating_sub(1),
        Some(u) => stage_index(stages, u, "--until")?,
    };
    let mut upstream = String::new();
    for s in &stages[..=last.min(stages.len().saturating_sub(1))] {
        upstream = (s.run)(ctx, runner, &StageCall { name: s.name, upstream: &upstream })?.fingerprint;
    }
    Ok(())
}

/// A domain's config: `--config FILE`, else its `pipelines/<domain>.toml` when present (runs
/// from the repository root), else the built-in defaults. Unknown keys are errors.
pub fn load_config<T: ConfigDefaults>(config: Option<&Path>, default_path: &str, what: &str) -> Result<T> {
    let default_path = Path::new(default_path);
    match config {
        Some(p) => read_config(p, what),
        None if default_path.is_file() => read_config(default_path, what),
        None => Ok(T::default()),
    }
}

/// A domain config whose `[models]` names a profile (`quick`, `standard`, `paper`).
pub trait ConfigDefaults: Serialize + serde::de::DeserializeOwned + Default {
    /// The defaults, `[models]` those of profile `p`.
    fn with_profile(p: crate::engine::models::Profile) -> Self;
}

/// Reads a config file over its defaults: every key it leaves out, at any depth, is the one the
/// committed file lists (the defaults of the profile that `[models] profile` names). Serde's
/// `default` alone fills a partly written table from that table type's own `Default`, so
/// `[models.train] steps = 8000` silently trained with the engine's accumulate and lr rather
/// than the profile's.
pub fn read_config<T: ConfigDefaults>(path: &Path, what: &str) -> Result<T> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    parse_config(&text).with_context(|| format!("{}: invalid {what} config", path.display()))
}

pub fn parse_config<T: ConfigDefaults>(text: &str) -> Result<T> {
    // Parsed as written first: its errors name the line and the key.
    let _: T = toml::from_str(text)?;
    let file: toml::Table = toml::from_str(text)?;
    let profile = file
        .get("models")
        .and_then(|m| m.get("profile"))
        .and_then(|p| p.as_str())
        .map(crate::engine::models::Profile::from_name)
        .transpose()?;
    let mut merged = toml::Table::try_from(profile.map_or_else(T::default, T::with_profile)).context("writing out the defaults")?;
    overlay(&mut merged, file);
    Ok(merged.try_into()?)
}

/// Tables merge key by key; any other value (arrays included) replaces the default.
fn overlay(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => overlay(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Runs a domain's declared stages in its workdir (created first).
pub fn run_domain<C>(stages: &[Stage<C>], ctx: &C, workdir: &std::path::Path, opts: &crate::engine::domain::RunOptions) -> Result<()> {
    std::fs::create_dir_all(workdir).with_context(|| format!("creating {}", workdir.display()))?;
    let reuse = match opts.reuse.as_deref() {
        None => Vec::new(),
        Some(r) => stages[..=stage_index(stages, r, "--reuse")?].iter().map(|s| s.name.to_string()).collect(),
    };
    let runner = StageRunner { workdir: workdir.to_path_buf(), force: opts.force, quiet: opts.quiet, reuse };
    run_stages(stages, ctx, &runner, opts.until.as_deref())
}

/// The position of stage `name` in the declared list, or an error naming the option and the stages.
fn stage_index<C>(stages: &[Stage<C>], name: &str, option: &str) -> Result<usize> {
    stages.iter().position(|s| s.name == name).ok_or_else(|| {
        anyhow::anyhow!("unknown stage {name:?} for {option}; stages: {}", stages.iter().map(|s| s.name).collect::<Vec<_>>().join(", "))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::models::train::TrainConfig;
    use crate::engine::models::Profile;

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default, deny_unknown_fields)]
    struct Cfg {
        name: String,
        models: Models,
    }
    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default, deny_unknown_fields)]
    struct Models {
        profile: Profile,
        layers: Vec<usize>,
        train: TrainConfig,
    }
    impl Default for Models {
        fn default() -> Self {
            Self::of(Profile::Quick)
        }
    }
    impl Models {
        // Unlike TrainConfig::default(): accumulate 1, lr 1e-3.
        fn of(p: Profile) -> Self {
            let steps = if p == Profile::Quick { 100 } else { 400 };
            Self { profile: p, layers: vec![1, 2, 4], train: TrainConfig { steps, accumulate: 1, lr: 1e-3, ..TrainConfig::default() } }
        }
    }
    impl Default for Cfg {
        fn default() -> Self {
            Self { name: "x".into(), models: Models::default() }
        }
    }
    impl ConfigDefaults for Cfg {
        fn with_profile(p: Profile) -> Self {
            Self { models: Models::of(p), ..Self::default() }
        }
    }

    #[test]
    fn a_key_left_out_at_any_depth_is_the_profiles_default() {
        let c: Cfg = parse_config("[models.train]\nsteps = 8\n").unwrap();
        assert_eq!(
            c,
            Cfg {
                models: Models { train: TrainConfig { steps: 8, ..Models::of(Profile::Quick).train }, ..Models::default() },
                ..Cfg::default()
            }
        );
        assert_ne!(c.models.train.accumulate, TrainConfig::default().accumulate, "the table's own Default leaked in");
        let s: Cfg = parse_config("name = \"y\"\n[models]\nprofile = \"standard\"\nlayers = [3]\n").unwrap();
        assert_eq!(s, Cfg { name: "y".into(), models: Models { layers: vec![3], ..Models::of(Profile::Standard) } });
        assert_eq!(parse_config::<Cfg>("").unwrap(), Cfg::default());
    }

    #[test]
    fn a_bad_key_is_named_with_its_line() {
        let err = format!("{:#}", parse_config::<Cfg>("name = \"y\"\n[models.train]\nsteps = 8\nstep = 9\n").unwrap_err());
        assert!(err.contains("line 4") && err.contains("step"), "{err}");
        let err = format!("{:#}", parse_config::<Cfg>("[models]\nprofile = \"fast\"\n").unwrap_err());
        assert!(err.contains("line 2") && err.contains("fast"), "{err}");
    }

    /// Two stages: `train` writes `model` from its config, `evaluate` writes `score` from it.
    /// Each call appends the stage's name to the context's log.
    fn two_stages() -> Vec<Stage<'static, (String, std::cell::RefCell<Vec<&'static str>>)>> {
        type C = (String, std::cell::RefCell<Vec<&'static str>>);
        vec![
            Stage::new("train", |c: &C, r: &StageRunner, s: &StageCall| {
                let out = r.dir(s.name).join("model");
                r.run(s.name, &[s.upstream, &c.0], &[out.clone()], |_| {
                    c.1.borrow_mut().push("train");
                    std::fs::write(&out, &c.0)?;
                    Ok(StageSummary::new("train"))
                })
            }),
            Stage::new("evaluate", |c: &C, r: &StageRunner, s: &StageCall| {
                let out = r.dir(s.name).join("score");
                r.run(s.name, &[s.upstream], &[out.clone()], |_| {
                    c.1.borrow_mut().push("evaluate");
                    std::fs::write(&out, std::fs::read(r.dir("train").join("model"))?)?;
                    Ok(StageSummary::new("evaluate"))
                })
            }),
        ]
    }

    #[test]
    fn reuse_keeps_another_binarys_stages_and_reruns_the_rest_unless_their_config_changed() {
        let d = tempfile::tempdir().unwrap();
        let stages = two_stages();
        let ctx = ("lr=1".to_string(), std::cell::RefCell::new(Vec::new()));
        let opts =
            |reuse: Option<&str>| crate::engine::domain::RunOptions { reuse: reuse.map(Into::into), quiet: true, ..Default::default() };
        run_domain(&stages, &ctx, d.path(), &opts(None)).unwrap();
        assert_eq!(*ctx.1.borrow(), ["train", "evaluate"]);
        // As if another binary had made train: its fingerprint no longer matches this one's.
        let rec_path = d.path().join("train").join("_stage.json");
        let mut rec: StageRecord = serde_json::from_str(&std::fs::read_to_string(&rec_path).unwrap()).unwrap();
        rec.fingerprint = "made-by-an-older-binary".into();
        std::fs::write(&rec_path, serde_json::to_string(&rec).unwrap()).unwrap();
        run_domain(&stages, &ctx, d.path(), &opts(Some("train"))).unwrap();
        assert_eq!(*ctx.1.borrow(), ["train", "evaluate", "evaluate"], "train kept, evaluate made again downstream of it");
        // Without --reuse the older binary's train is not trusted.
        run_domain(&stages, &ctx, d.path(), &opts(None)).unwrap();
        assert_eq!(ctx.1.borrow().len(), 5);
        // A changed config, a lost output or an unknown stage is an error, and nothing runs.
        let changed = ("lr=2".to_string(), std::cell::RefCell::new(Vec::new()));
        let err = format!("{:#}", run_domain(&stages, &changed, d.path(), &opts(Some("train"))).unwrap_err());
        assert!(err.contains("stage train's config or upstream changed"), "{err}");
        assert!(changed.1.borrow().is_empty());
        std::fs::remove_file(d.path().join("train").join("model")).unwrap();
        let err = format!("{:#}", run_domain(&stages, &ctx, d.path(), &opts(Some("train"))).unwrap_err());
        assert!(err.contains("output") && err.contains("model") && err.contains("is gone"), "{err}");
        let err = format!("{:#}", run_domain(&stages, &ctx, d.path(), &opts(Some("fit"))).unwrap_err());
        assert!(err.contains("unknown stage \"fit\" for --reuse; stages: train, evaluate"), "{err}");
        assert_eq!(ctx.1.borrow().len(), 5);
    }
}
