//! The pipeline stages, one module each, in run order.
pub mod ingest;
pub mod iso;
