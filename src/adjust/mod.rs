//! The adjustment engine: a generic sparse LM/Schur solver ([`lsq`]), the ISO residual blocks
//! of both methods ([`model`]), the driver with statistics ([`iso`]) and the variance
//! components of its observation groups ([`vce`]).
pub mod bal;
pub mod iso;
pub mod kernels;
pub mod lsq;
pub mod model;
pub mod pcg;
pub mod simd;
pub mod two_step;
pub mod vce;
