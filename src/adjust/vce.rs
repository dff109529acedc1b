//! Variance component estimation per observation group, and Pope's τ-test.
//!
//! The a-priori σ of real data are rarely right (the paper had to inflate its attitude σ from
//! 10″ to 100″). Per group g (automatic tie-point observations, the operator's image
//! measurements of control and check points, POS positions, POS attitudes, control) the
//! variance factor is `σ̂²_g = Ω_g / r_g`: the group's weighted square sum of residuals over its
//! share of the redundancy, `r_g = Σ` of its redundancy numbers (Förstner's estimator). The
//! group's σ are multiplied by `σ̂_g` and the block adjusted again, until every factor is
//! within [`CONVERGED`] of 1. Outliers are then tested with the a-posteriori σ: Pope's τ,
//! whose critical value comes from Student's t ([`tau_critical`]).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::block::Block;

/// The observation groups whose variance is estimated.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObsGroup {
    /// Image observations of tie points (the image front end's, or a file's).
    Image,
    /// Image observations of control and check points: the operator's measurements, whose
    /// precision (a few tenths of a pixel) is not the tie points' (a tenth on rendered frames).
    /// One group for both would weight them by the tie points' σ̂. Estimated apart only where
    /// the redundancy numbers are exact (dense or selected-inverse covariance); else with the
    /// tie points.
    ControlImage,
    PosPosition,
    PosAttitude,
    Control,
}

impl ObsGroup {
    pub fn name(self) -> &'static str {
        match self {
            ObsGroup::Image => "image",
            ObsGroup::ControlImage => "control_image",
            ObsGroup::PosPosition => "pos_position",
            ObsGroup::PosAttitude => "pos_attitude",
            ObsGroup::Control => "control",
        }
    }
}

/// Iterations stop when every group's variance factor is within this of 1.
pub const CONVERGED: f64 = 0.01;
/// At most this many re-adjustments for the variance components.
pub const MAX_ITERATIONS: usize = 15;
/// A group with less redundancy than this keeps its a-priori σ (its estimate would be noise:
/// the relative σ of σ̂² is √(2/r)).
pub const MIN_REDUNDANCY: f64 = 5.0;

/// One group's estimate (`result.json` `variance_components`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VarianceComponent {
    pub group: ObsGroup,
    /// Scalar observations in the group.
    pub count: usize,
    /// The group's share of the redundancy at the last adjustment.
    pub redundancy: f64,
    /// The factor the group's a-priori σ were multiplied by (σ̂ of the group in units of the
    /// σ given; 1 = as given; `estimated: false` groups keep 1).
    pub sigma_factor: f64,
    /// Whether the group's σ was estimated (enough redundancy).
    pub estimated: bool,
    /// `exact` (from the dense covariance) or `stochastic` (trace estimate, ≈ 1 % of the group's
    /// share of the unknowns).
    pub redundancy_method: String,
}

/// A group's square sum and redundancy at one adjustment.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GroupSums {
    pub count: usize,
    pub square_sum: f64,
    pub redundancy: f64,
}

/// One step: the multipliers `√(Ω_g / r_g)` of the σ of each group with enough redundancy
/// (applied to the block by [`rescale`] and accumulated into `totals`), and whether every
/// estimate was within [`CONVERGED`] of 1 already.
pub fn update(
    sums: &BTreeMap<ObsGroup, GroupSums>,
    totals: &mut BTreeMap<ObsGroup, f64>,
) -> (BTreeMap<ObsGroup, f64>, bool) {
    let mut converged = true;
    let mut step = BTreeMap::new();
    for (g, s) in sums {
        if s.redundancy < MIN_REDUNDANCY {
            continue;
        }
        let v = s.square_sum / s.redundancy;
        if !v.is_finite() || v <= 0.0 {
            continue;
        }
        converged &= (v - 1.0).abs() < CONVERGED;
        step.insert(*g, v.sqrt());
        *totals.entry(*g).or_insert(1.0) *= v.sqrt();
    }
    (step, converged)
}

/// The block with each group's σ multiplied by its factor. `split_image`: the image
/// observations of control and check points were a group of their own ([`ObsGroup::ControlImage`]),
/// else they were counted with the tie points and take the tie points' factor.
pub fn rescale(block: &Block, factors: &BTreeMap<ObsGroup, f64>, split_image: bool) -> Block {
    let f = |g: ObsGroup| factors.get(&g).copied().unwrap_or(1.0);
    let mut b = block.clone();
    let measured: Vec<bool> = b.points.iter().map(|p| p.control.is_some() && split_image).collect();
    for o in &mut b.observations {
        o.sigma_px *= f(if measured[o.point] { ObsGroup::ControlImage } else { ObsGroup::Image });
    }
    for im in &mut b.images {
        im.sigma_pos = im.sigma_pos.scaled_by(f(ObsGroup::PosPosition));
        im.sigma_att = im.sigma_att.scaled_by(f(ObsGroup::PosAttitude));
        im.pos_att_cov = im.pos_att_cov.map(|c| c * (f(ObsGroup::PosPosition) * f(ObsGroup::PosAttitude)));
    }
    for p in &mut b.points {
        if let Some(c) = p.control.as_mut() {
            c.sigma_m *= f(ObsGroup::Control);
        }
    }
    b
}

/// Student's t quantile for the standard normal quantile `z` and `nu` degrees of freedom: the
/// Cornish–Fisher expansion (Abramowitz & Stegun 26.7.5), within 1e-4 for ν ≥ 10 at |z| ≤ 4.
pub fn t_quantile(z: f64, nu: f64) -> f64 {
    let (z2, z3) = (z * z, z * z * z);
    let (z5, z7, z9) = (z3 * z2, z3 * z2 * z2, z3 * z3 * z3);
    let g1 = (z3 + z) / 4.0;
    let g2 = (5.0 * z5 + 16.0 * z3 + 3.0 * z) / 96.0;
    let g3 = (3.0 * z7 + 19.0 * z5 + 17.0 * z3 - 15.0 * z) / 384.0;
    let g4 = (79.0 * z9 + 776.0 * z7 + 1482.0 * z5 - 1920.0 * z3 - 945.0 * z) / 92160.0;
    z + g1 / nu + g2 / (nu * nu) + g3 / nu.powi(3) + g4 / nu.powi(4)
}

/// Critical value of Pope's τ (redundancy `r`) at the significance of the standard normal
/// critical value `z`: `τ = √r·t / √(r − 1 + t²)`, `t` Student's with `r − 1` degrees of
/// freedom. Tends to `z` as `r` grows; below `z` for small `r` (τ is bounded by √r).
pub fn tau_critical(z: f64, r: f64) -> f64 {
    if r <= 11.0 {
        // The expansion needs ν ≥ 10; so few redundant observations test nothing useful.
        return r.max(1.0).sqrt();
    }
    let t = t_quantile(z, r - 1.0);
    r.sqrt() * t / (r - 1.0 + t * t).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn t_and_tau_quantiles_against_tables() {
        // Student t, two-sided α = 0.001 (z = 3.2905): 3.390 at ν = 100, 3.551 at 40, 3.922 at
        // 18 (any t table, e.g. NIST/SEMATECH e-Handbook 1.3.6.7.2).
        for (nu, t) in [(100.0, 3.390), (40.0, 3.551), (18.0, 3.922)] {
            let got = t_quantile(3.2905, nu);
            assert!((got - t).abs() < 2e-3, "ν = {nu}: {got} vs {t}");
        }
        // τ tends to the normal quantile and stays below √r.
        assert!((tau_critical(3.2905, 1e6) - 3.2905).abs() < 1e-4);
        let small = tau_critical(3.2905, 30.0);
        assert!(small < 30f64.sqrt() && small > 2.5, "{small}");
    }

    #[test]
    fn update_scales_only_groups_with_redundancy() {
        let mut sums = BTreeMap::new();
        sums.insert(ObsGroup::PosAttitude, GroupSums { count: 300, square_sum: 25.0 * 200.0, redundancy: 200.0 });
        sums.insert(ObsGroup::Control, GroupSums { count: 3, square_sum: 30.0, redundancy: 1.5 });
        sums.insert(ObsGroup::Image, GroupSums { count: 1000, square_sum: 800.0, redundancy: 800.0 });
        let mut f = BTreeMap::new();
        let (step, converged) = update(&sums, &mut f);
        assert!(!converged);
        assert!((step[&ObsGroup::PosAttitude] - 5.0).abs() < 1e-12);
        assert!(!f.contains_key(&ObsGroup::Control));
        assert!((f[&ObsGroup::Image] - 1.0).abs() < 1e-12);
        // Converged once every estimated factor is 1 within 1 %; the totals multiply.
        sums.get_mut(&ObsGroup::PosAttitude).unwrap().square_sum = 200.0 * 1.005;
        assert!(update(&sums, &mut f).1);
        assert!((f[&ObsGroup::PosAttitude] - 5.0 * 1.005f64.sqrt()).abs() < 1e-12);
    }
}
