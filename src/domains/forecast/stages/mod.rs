//! The aircraft stages. Each reads the previous stage's parquet artefact and writes its own.

pub mod clean;
pub mod evaluate;
pub mod html;
pub mod intervals;
pub mod points;
pub mod report;
pub mod resample;
pub mod segment;
pub mod train;
pub mod window;
