//! isopipe: Integrated Sensor Orientation and direct georeferencing for aerial frame-camera
//! blocks flown with a GNSS/INS (POS). See README.md for the architecture.

pub mod adjust;
pub mod artifacts;
pub mod block;
pub mod config;
pub mod crs;
pub mod cv;
pub mod dg;
pub mod frontend;
pub mod geometry;
pub mod html;
pub mod init;
pub mod io;
pub mod measure;
pub mod memory;
pub mod plot;
pub mod progress;
pub mod quality;
pub mod shard;
pub mod simulate;
pub mod sparse;
pub mod spatial;
pub mod stages;
pub mod stats;
pub mod warnings;
pub mod workspace;
