//! Partition-wise stages: a stage whose output is one folder per input partition keeps a ledger
//! (`<stage>/_parts.json`) of what each output part was computed from, so that a re-run after
//! one more hour recomputes the parts whose inputs changed and reuses the rest.
//!
//! A part's `input` is an identity string the stage builds from exactly what the part reads
//! (a stage that carries state from one part to the next chains the previous part's identity
//! into it). The ledger's `setup` is the identity of everything else: the code and the config.

use std::path::{Path, PathBuf};

use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::stage::StageSummary;
use super::util;

/// What one output part was computed from, and the counts its computation gave.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PartRecord {
    pub key: i64,
    pub input: String,
    pub summary: StageSummary,
}

/// A stage's parts in key order, with the setup they were computed under.
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct Ledger {
    pub setup: String,
    pub parts: Vec<PartRecord>,
}

/// A part's own output file.
pub const CLOSED: &str = "part.parquet";
/// What the input's end left in progress (open runs of aircraft still in the air), kept in the
/// last part's folder and recomputed on every run: the next hour may continue it.
pub const OPEN: &str = "open.parquet";

/// The folder of part `key` under `root` (Hive style, so DuckDB, polars and pyarrow read the
/// parts of `root` as one table with an integer `epoch_hour` column).
pub fn part_dir(root: &Path, key: i64) -> PathBuf {
    root.join(format!("epoch_hour={key}"))
}

impl Ledger {
    fn path(stage_dir: &Path) -> PathBuf {
        stage_dir.join("_parts.json")
    }

    /// The ledger a previous run left, or an empty one when there is none, it is unreadable, or
    /// it was computed under another setup (then nothing is reused).
    pub fn load(stage_dir: &Path, setup: &str) -> Self {
        match util::read_json_if_present::<Ledger>(&Self::path(stage_dir)) {
            Ok(Some(l)) if l.setup == setup => l,
            _ => Ledger { setup: setup.to_string(), parts: Vec::new() },
        }
    }

    /// Written after the parts it lists, so it never vouches for a part a killed run left half
    /// written.
    pub fn save(&self, stage_dir: &Path) -> Result<()> {
        util::write_json_atomic(&Self::path(stage_dir), self)
    }

    /// The ledger a stage left (for the next stage to read its parts); an error when it has none.
    pub fn read(stage_dir: &Path) -> Result<Self> {
        util::read_json(&Self::path(stage_dir))
    }

    /// The files of the parts under `root`, in key order: each part's `part.parquet`, then the
    /// open part (what was still in progress when the input ended) in the last part's folder.
    pub fn files(&self, root: &Path) -> Vec<PathBuf> {
        let mut out: Vec<PathBuf> = self.parts.iter().map(|p| part_dir(root, p.key).join(CLOSED)).collect();
        if let Some(last) = self.parts.last() {
            let open = part_dir(root, last.key).join(OPEN);
            if open.exists() {
                out.push(open);
            }
        }
        out
    }

    /// The record of part `key` if it was computed from `input` and its `file` is still there.
    pub fn reusable(&self, key: i64, input: &str, file: &Path) -> Option<&PartRecord> {
        self.parts.iter().find(|p| p.key == key && p.input == input).filter(|_| file.exists())
    }
}

/// Removes the part folders under `root` whose key is not in `keep` (hours no longer in the
/// input, or the parts of a setup that was replaced).
pub fn remove_other_parts(root: &Path, keep: &[i64]) -> Result<()> {
    let Ok(rd) = std::fs::read_dir(root) else { return Ok(()) };
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let key = name.strip_prefix("epoch_hour=").and_then(|k| k.parse::<i64>().ok());
        if key.is_none_or(|k| !keep.contains(&k)) && e.path().is_dir() {
            std::fs::remove_dir_all(e.path())?;
        }
    }
    Ok(())
}

/// Removes the open file from every part folder but the last's (the input grew past them).
pub fn remove_stale_open(root: &Path, keys: &[i64]) -> Result<()> {
    for k in keys.iter().rev().skip(1) {
        let f = part_dir(root, *k).join(OPEN);
        if f.exists() {
            std::fs::remove_file(&f)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_part_is_reused_only_with_its_input_setup_and_file() {
        let d = tempfile::tempdir().unwrap();
        let f = part_dir(d.path(), 7).join("part.parquet");
        std::fs::create_dir_all(f.parent().unwrap()).unwrap();
        std::fs::write(&f, b"x").unwrap();
        let mut l = Ledger::load(d.path(), "s1");
        l.parts.push(PartRecord { key: 7, input: "a".into(), summary: StageSummary::new("x") });
        l.save(d.path()).unwrap();
        let l = Ledger::load(d.path(), "s1");
        assert!(l.reusable(7, "a", &f).is_some());
        assert!(l.reusable(7, "b", &f).is_none(), "another input");
        assert!(l.reusable(8, "a", &f).is_none(), "another key");
        assert!(Ledger::load(d.path(), "s2").parts.is_empty(), "another setup reuses nothing");
        std::fs::create_dir_all(part_dir(d.path(), 9)).unwrap();
        remove_other_parts(d.path(), &[7]).unwrap();
        assert!(f.exists() && !part_dir(d.path(), 9).exists());
        std::fs::remove_file(&f).unwrap();
        assert!(l.reusable(7, "a", &f).is_none(), "the file is gone");
    }
}
