//! The raw-data layer: OpenSky's formats (historical dumps, the live REST API) read into typed
//! state vectors, and the Hive-partitioned raw store they are kept in.

pub mod api;
pub mod record;
pub mod source;
pub mod store;
