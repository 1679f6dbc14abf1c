//! What a stage did: the one summary line every stage prints and keeps.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// What a stage did, printed as one line and kept in `<stage>/_stage.json`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct StageSummary {
    pub stage: String,
    pub rows_in: u64,
    pub rows_out: u64,
    /// Rows removed by each rule, or other per-reason counts. For a filtering stage these add up
    /// to `rows_in − rows_out`.
    pub counts: BTreeMap<String, u64>,
    /// Values changed (or rows marked) with the row kept, per rule: never part of `counts`.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub changed: BTreeMap<String, u64>,
    /// A partition-wise stage's parts: (reused from the previous run, all).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parts: Option<(u64, u64)>,
    pub seconds: f64,
}

impl StageSummary {
    pub fn new(stage: &str) -> Self {
        Self { stage: stage.to_string(), ..Default::default() }
    }

    pub fn add(&mut self, key: &str, n: u64) {
        *self.counts.entry(key.to_string()).or_default() += n;
    }

    /// A trained model's counts under `name`: its optimiser steps, the step a finished or
    /// interrupted checkpoint was resumed from (when one was), and its loss-curve rows.
    pub fn add_trained(&mut self, name: &str, trained: &super::models::train::Trained) {
        self.add(&format!("{name}_steps"), trained.steps() as u64);
        if let Some(from) = trained.resumed_from {
            self.add(&format!("{name}_resumed_from_step"), from as u64);
        }
        self.rows_out += trained.curve.len() as u64;
    }

    /// Counts `n` values changed by `key` in rows that stay.
    pub fn add_changed(&mut self, key: &str, n: u64) {
        *self.changed.entry(key.to_string()).or_default() += n;
    }

    /// Adds another part's counts (a shard of the same stage).
    pub fn merge(&mut self, o: &StageSummary) {
        self.rows_in += o.rows_in;
        self.rows_out += o.rows_out;
        for (k, v) in &o.counts {
            self.add(k, *v);
        }
        for (k, v) in &o.changed {
            self.add_changed(k, *v);
        }
    }

    pub fn line(&self) -> String {
        let mut s = format!("{}: {} rows in, {} out", self.stage, self.rows_in, self.rows_out);
        let parts: Vec<String> = self.counts.iter().map(|(k, v)| format!("{k} {v}")).collect();
        if !parts.is_empty() {
            s.push_str(&format!(" ({})", parts.join(", ")));
        }
        let changed: Vec<String> = self.changed.iter().map(|(k, v)| format!("{k} {v}")).collect();
        if !changed.is_empty() {
            s.push_str(&format!(" [kept, changed: {}]", changed.join(", ")));
        }
        if let Some((reused, all)) = self.parts {
            s.push_str(&format!(" {{{reused} of {all} hours reused}}"));
        }
        s.push_str(&format!(" in {:.3} s", self.seconds));
        s
    }
}
