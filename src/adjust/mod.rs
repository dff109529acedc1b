//! The adjustment engine: a generic sparse LM/Schur solver ([`lsq`]), the ISO residual blocks
//! of both methods ([`model`]) and the driver with statistics ([`iso`]).
pub mod bal;
pub mod iso;
pub mod lsq;
pub mod model;
pub mod two_step;
