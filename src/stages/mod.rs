//! The ETL stages. Each reads the previous stage's parquet artefact and writes its own.

pub mod clean;
pub mod evaluate;
pub mod html;
pub mod points;
pub mod report;
pub mod resample;
pub mod segment;
pub mod train;
pub mod window;

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// What a stage did, printed as one line and kept in `<stage>/_stage.json`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct StageSummary {
    pub stage: String,
    pub rows_in: u64,
    pub rows_out: u64,
    /// Rows removed (or changed) by each rule, or other per-reason counts.
    pub counts: BTreeMap<String, u64>,
    pub seconds: f64,
}

impl StageSummary {
    pub fn new(stage: &str) -> Self {
        Self { stage: stage.to_string(), ..Default::default() }
    }

    pub fn add(&mut self, key: &str, n: u64) {
        *self.counts.entry(key.to_string()).or_default() += n;
    }

    /// Adds another part's counts (a shard of the same stage).
    pub fn merge(&mut self, o: &StageSummary) {
        self.rows_in += o.rows_in;
        self.rows_out += o.rows_out;
        for (k, v) in &o.counts {
            self.add(k, *v);
        }
    }

    pub fn line(&self) -> String {
        let mut s = format!("{}: {} rows in, {} out", self.stage, self.rows_in, self.rows_out);
        let parts: Vec<String> = self.counts.iter().map(|(k, v)| format!("{k} {v}")).collect();
        if !parts.is_empty() {
            s.push_str(&format!(" ({})", parts.join(", ")));
        }
        s.push_str(&format!(" in {:.3} s", self.seconds));
        s
    }
}
