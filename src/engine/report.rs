//! What every domain's report shares: the commit it was made at, its run id, the mean ± std
//! cell of a table, and publishing the report folder under `reports/`.

use std::path::Path;

use anyhow::{Context, Result};

use super::metrics::{mean_std, MetricRow};

/// The git commit of the working directory, if it is a checkout (with "-dirty" when modified).
pub fn git_commit() -> Option<String> {
    let out = std::process::Command::new("git").args(["rev-parse", "HEAD"]).output().ok()?;
    if !out.status.success() {
        return None;
    }
    let mut c = String::from_utf8_lossy(&out.stdout).trim().to_string();
    let dirty = std::process::Command::new("git").args(["status", "--porcelain", "--untracked-files=no"]).output().ok();
    if dirty.is_some_and(|d| !d.stdout.is_empty()) {
        c.push_str("-dirty");
    }
    Some(c)
}

/// Mean ± std over seeds of one table cell ("–" when absent), with digits by magnitude.
pub fn cell(rows: &[&MetricRow]) -> String {
    if rows.is_empty() {
        return "–".into();
    }
    let v: Vec<f64> = rows.iter().map(|r| r.value).collect();
    let (m, s) = mean_std(&v);
    let digits = if m.abs() >= 100.0 {
        0
    } else if m.abs() >= 1.0 {
        2
    } else {
        4
    };
    format!("{m:.digits$} ± {s:.digits$}")
}

/// A report's id: its UTC creation time and the start of its stage fingerprint.
pub fn run_id(fingerprint: &str) -> String {
    format!("{}-{}", chrono::Utc::now().format("%Y%m%dT%H%M%SZ"), &fingerprint[..8.min(fingerprint.len())])
}

/// Copies the metrics beside the report in `out_dir`, says where the report is, and copies
/// the whole report to `dest` (`<reports_dir>/<run-id>/`) when one is asked for.
pub fn publish(metrics_dir: &Path, out_dir: &Path, dest: Option<&Path>) -> Result<()> {
    for f in ["metrics.json", "metrics.parquet"] {
        std::fs::copy(metrics_dir.join(f), out_dir.join(f)).with_context(|| format!("copying {f}"))?;
    }
    println!("report file: {}", out_dir.join("report.html").display());
    if let Some(dest) = dest {
        std::fs::create_dir_all(dest).with_context(|| format!("creating {}", dest.display()))?;
        for f in ["report.md", "report.html", "provenance.json", "metrics.json", "metrics.parquet"] {
            std::fs::copy(out_dir.join(f), dest.join(f)).with_context(|| format!("copying {f} to {}", dest.display()))?;
        }
        println!("report copied to {}", dest.display());
    }
    Ok(())
}

/// Writes a report folder: `report.md`, `report.html` (the markdown with the charts' `body`
/// before its first line starting with `charts_before`, or after it all) and
/// `provenance.json`, then publishes it ([`publish`]; a copy under `reports_dir` when set).
#[allow(clippy::too_many_arguments)]
pub fn write_report<P: serde::Serialize>(
    out: &Path,
    metrics_dir: &Path,
    kind: &str,
    md: &str,
    body: &str,
    charts_before: Option<&str>,
    provenance: &P,
    reports_dir: Option<&Path>,
    run_id: &str,
) -> Result<()> {
    super::util::write_bytes_atomic(&out.join("report.md"), md.as_bytes())?;
    super::util::write_bytes_atomic(
        &out.join("report.html"),
        super::html::page_with_charts_before(kind, md, body, charts_before).as_bytes(),
    )?;
    super::util::write_json_atomic(&out.join("provenance.json"), provenance)?;
    publish(metrics_dir, out, reports_dir.map(|d| d.join(run_id)).as_deref())
}

/// The parts of one run that a cluster ran one dataset each (`scale/ray_pipeline.py`, each in
/// its own workdir), put back together in `out` for one report: each part's evaluation JSON
/// arrays (`json`, e.g. `metrics.json`) concatenated in part order into `out/evaluate/`, and each
/// part's `simulate/<dataset>/summary.json` beside them; `metrics.parquet` is their tables
/// concatenated. Returns the datasets in part order and
/// a fingerprint of the parts' evaluations (the report's run id).
pub fn union_parts(parts: &[std::path::PathBuf], out: &Path, json: &[&str]) -> Result<(Vec<String>, String)> {
    anyhow::ensure!(!parts.is_empty(), "name the parts' workdirs to report on together");
    let ev = out.join("evaluate");
    std::fs::create_dir_all(&ev).with_context(|| format!("creating {}", ev.display()))?;
    for name in json {
        let mut all: Vec<serde_json::Value> = Vec::new();
        for p in parts {
            all.extend(super::util::read_json::<Vec<serde_json::Value>>(&p.join("evaluate").join(name))?);
        }
        super::util::write_json_atomic(&ev.join(name), &all)?;
    }
    // The metric table from the parts' parquet, not from the JSON: the same f64s, bit for bit.
    let mut batches = Vec::new();
    for p in parts {
        for b in super::parquet::read_batches(&p.join("evaluate").join("metrics.parquet"))? {
            batches.push(b?);
        }
    }
    let schema = batches.first().map(|b| b.schema()).ok_or_else(|| anyhow::anyhow!("the parts hold no metric rows"))?;
    anyhow::ensure!(batches.iter().all(|b| b.schema() == schema), "the parts' metric tables differ in their columns");
    super::parquet::write_parquet_batches_atomic(&ev.join("metrics.parquet"), schema, &batches, super::parquet::Codec::Fast)?;
    let (mut datasets, mut stamps) = (Vec::new(), Vec::new());
    for p in parts {
        let record = p.join("evaluate").join("_stage.json");
        stamps
            .push(std::fs::read_to_string(&record).with_context(|| format!("{}: the part's evaluation did not finish", record.display()))?);
        let sim = p.join("simulate");
        let mut names: Vec<String> = std::fs::read_dir(&sim)
            .with_context(|| format!("listing {}", sim.display()))?
            .flatten()
            .filter(|e| e.path().join("summary.json").is_file())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        for n in names {
            anyhow::ensure!(!datasets.contains(&n), "dataset {n} is in two parts ({})", p.display());
            let dest = out.join("simulate").join(&n);
            std::fs::create_dir_all(&dest).with_context(|| format!("creating {}", dest.display()))?;
            std::fs::copy(sim.join(&n).join("summary.json"), dest.join("summary.json"))
                .with_context(|| format!("copying {n}'s summary"))?;
            datasets.push(n);
        }
    }
    Ok((datasets, super::util::fingerprint(stamps)))
}

/// A domain's report from parts ([`union_parts`] into `<workdir>/union/`): `render` gets the
/// datasets, the union's evaluate and simulate folders, its fingerprint and `<workdir>/report/`.
pub fn union_report(
    workdir: &Path,
    parts: &[std::path::PathBuf],
    json: &[&str],
    render: impl FnOnce(&[String], &Path, &Path, &str, &Path) -> Result<super::stage::StageSummary>,
) -> Result<()> {
    let union = workdir.join("union");
    let (names, fingerprint) = union_parts(parts, &union, json)?;
    let out = workdir.join("report");
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    println!("{}", render(&names, &union.join("evaluate"), &union.join("simulate"), &fingerprint, &out)?.line());
    Ok(())
}
