//! isopipe: Integrated Sensor Orientation and direct georeferencing for aerial frame-camera
//! blocks flown with a GNSS/INS (POS). See README.md for the architecture.

pub mod adjust;
pub mod cv;
pub mod geometry;
pub mod io;
pub mod sparse;
pub mod spatial;
pub mod frontend;
