//! tcfm-pipeline: OpenSky ADS-B state vectors in, analyst-ready parquet windows out, for
//! trajectory forecasting with Trajectory Conditional Flow Matching. See ARCHITECTURE.md.

pub mod bench;
pub mod cli;
pub mod config;
pub mod domains;
pub mod ingest;
pub mod metrics;
pub mod models;
pub mod pipeline;
pub mod predict;
#[cfg(feature = "query")]
pub mod query;
pub mod stages;
pub mod store;
pub mod util;
