//! The integration tests, in one binary: each test binary links the whole library (and
//! OpenCV), so one link instead of ten. The modules behind the `opencv` feature need the image
//! stages; the others also run in the build without OpenCV (`make test`, second command).

#[cfg_attr(not(feature = "opencv"), allow(dead_code))] // some helpers serve the image-stage tests only
mod util;

mod cli;
mod descriptors;
#[cfg(feature = "opencv")]
mod frontend;
mod iso_simulated;
mod measure;
#[cfg(feature = "opencv")]
mod metadata;
mod parsers_fuzz;
#[cfg(feature = "opencv")]
mod pipeline_real;
#[cfg(feature = "opencv")]
mod pipeline_rendered;
#[cfg(feature = "opencv")]
mod pipeline_rig;
#[cfg(feature = "opencv")]
mod render;
mod report_html;
#[cfg(feature = "opencv")]
mod shard;
mod two_step;
