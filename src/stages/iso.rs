//! Stage `iso`: Integrated Sensor Orientation by each configured method.

use crate::adjust::iso::IsoOptions;
use crate::adjust::model::{Method, ModelOptions};
use crate::config::Config;
use crate::geometry::{Vec3, ARCSEC_PER_RAD};

/// Adjustment options for one method from the configuration.
pub fn iso_options(cfg: &Config, method: Method) -> IsoOptions {
    let m = &cfg.mounting;
    let model = ModelOptions {
        method,
        lever_arm_m: Vec3::from(m.lever_arm_m),
        boresight_rad: Vec3::new(
            m.boresight_deg[0].to_radians(),
            m.boresight_deg[1].to_radians(),
            m.boresight_deg[2].to_radians(),
        ),
        estimate_lever_arm: m.estimate_lever_arm,
        estimate_boresight: m.estimate_boresight,
        lever_arm_sigma_m: m.lever_arm_sigma_m.map(Vec3::from),
        boresight_sigma_rad: m
            .boresight_sigma_arcsec
            .map(|s| Vec3::from(s) / ARCSEC_PER_RAD),
        estimate_iop: cfg.estimate_iop_flags(),
        use_pos: true,
    };
    let mut o = IsoOptions::new(model);
    o.max_iterations = cfg.iso.max_iterations;
    o.huber_sigma = (cfg.iso.huber_sigma > 0.0).then_some(cfg.iso.huber_sigma);
    o.snooping_critical = (cfg.iso.snooping_critical > 0.0).then_some(cfg.iso.snooping_critical);
    o.max_snooping_rounds = cfg.iso.max_snooping_rounds;
    o
}
