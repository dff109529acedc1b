//! The adjustment engine.
pub mod lsq;
