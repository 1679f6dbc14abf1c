//! The engine every domain runs on. It knows trajectories of F features over H steps and what
//! they are conditioned on, stages and their fingerprints, metric rows and report pages; it
//! imports nothing from `domains` or `opensky`, and a domain hands it feature names and scales.

pub mod domain;
pub mod html;
pub mod metrics;
pub mod models;
pub mod parquet;
pub mod parts;
pub mod pipeline;
pub mod report;
pub mod stage;
pub mod util;
