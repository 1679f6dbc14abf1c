//! tcfm-pipeline: trajectory forecasting and generation with Trajectory Conditional Flow
//! Matching, as staged pipelines on one engine. See ARCHITECTURE.md.
//!
//! Layers, each importing only from those below it: `cli` (and the `bench`/`query` commands)
//! on top; `domains` (forecast, tracking, planning: each its own config, data, baselines,
//! evaluation and report); `opensky` (the raw-data layer forecast reads); `engine` (stage
//! runner, U-Net, samplers, trainer, metric rows, report helpers, parquet I/O), which names no
//! domain.

pub mod bench;
pub mod cli;
pub mod domains;
pub mod engine;
pub mod opensky;
#[cfg(feature = "query")]
pub mod query;
