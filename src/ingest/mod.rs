//! Ingest: OpenSky files and live REST polls into the raw [`crate::store::Store`].

pub mod api;
pub mod record;
pub mod source;
