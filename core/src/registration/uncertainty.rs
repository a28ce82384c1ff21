//! The uncertainty of a pose from the geometry of its inliers and the
//! measured noise of object centroids (not the ICP residual, which a handful
//! of inliers makes meaningless).
//!
//! Noise model, two parts, both growing with the baseline d between the two
//! sensors (the viewpoint changes more, and the visible part of an object
//! with it):
//! - per object (independent from object to object): the planar residual of
//!   one object's centroids in two scans, per axis σ_c(d) = √(σ₀_c² + (g_c·d)²)
//!   for class c, after the pair's own best fit is taken out; vertically
//!   σ_z,c(d) likewise;
//! - per pair (shared by all objects of a pair: ground-truth error and
//!   centroid shifts that agree across objects): the planar fit of a pair's
//!   matched centroids differs from the ground truth by σ_pair(d) per axis at
//!   the sensor and σ_pair,yaw(d) in heading. It does not average out with
//!   more inliers, so it is added to the covariance as a floor.
//!
//! Both were measured with `objloc centroid-noise` on the **training side**
//! of the place-disjoint split (train/split/*_train.csv): kitti00 revisits
//! (refined ground truth, d ≈ 1.6 m), 2–10 m (d ≈ 6 m) and 10–20 m (d ≈ 15 m)
//! pairs (KITTI-pose ground truth), kitti07 revisits for the classes kitti00
//! lacks. The numbers are in `UncertaintyParams::default`.
//!
//! Covariance: Gauss–Newton on the inlier pairs with the perturbation taken
//! about the query sensor's position in the map (so the translation block is
//! the uncertainty of where the vehicle is, and the rotation block of its
//! heading), information Σ Jᵢᵀ Wᵢ Jᵢ with Jᵢ = [I, −[pᵢ − t]×], Wᵢ =
//! diag(σ_xy⁻², σ_xy⁻², σ_z⁻²), plus a weak prior on roll and pitch for a
//! level sensor (few objects cannot resolve them); covariance = its inverse
//! plus the per-pair floor, every σ × `scale` (1: the measured values).

use std::collections::BTreeMap;

use nalgebra::{Matrix3, Matrix3x6, Matrix6, Point3};
use serde::{Deserialize, Serialize};

use crate::class::Class;
use crate::object::Pose;

/// One class's centroid noise between two views.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClassNoise {
    /// Planar σ per axis at zero baseline, metres.
    pub sigma0_xy_m: f64,
    /// Growth of the planar σ per metre of baseline.
    pub growth_xy_per_m: f64,
    /// Vertical σ at zero baseline, metres.
    pub sigma0_z_m: f64,
    /// Growth of the vertical σ per metre of baseline.
    pub growth_z_per_m: f64,
}

impl ClassNoise {
    /// (σ_xy, σ_z) at baseline `d_m`.
    pub fn at(&self, d_m: f64) -> (f64, f64) {
        (self.sigma0_xy_m.hypot(self.growth_xy_per_m * d_m), self.sigma0_z_m.hypot(self.growth_z_per_m * d_m))
    }
}

/// The noise shared by all objects of a pair (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PairNoise {
    /// Planar σ per axis at zero baseline, metres.
    pub sigma0_xy_m: f64,
    /// Its growth per metre of baseline.
    pub growth_xy_per_m: f64,
    /// Heading σ at zero baseline, degrees.
    pub sigma0_yaw_deg: f64,
    /// Its growth per metre of baseline, degrees.
    pub growth_yaw_deg_per_m: f64,
}

/// Parameters of the uncertainty model and of the refusal it drives.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UncertaintyParams {
    /// Noise per class name.
    pub classes: BTreeMap<String, ClassNoise>,
    /// Noise of a class `classes` does not list.
    pub default_class: ClassNoise,
    /// Noise shared by a pair's objects.
    pub pair: PairNoise,
    /// Factor on every σ (calibration; chosen on the training side).
    pub scale: f64,
    /// Prior σ of roll and pitch for a level sensor, degrees.
    pub tilt_prior_deg: f64,
    /// An answer is refused when 2σ of its position (largest axis)
    /// exceeds this, metres…
    pub max_2sigma_position_m: f64,
    /// …or 2σ of its heading exceeds this, degrees (within the 2 m / 5° budget).
    pub max_2sigma_yaw_deg: f64,
    /// The baseline of a registration against a landmark region, metres. A
    /// keyframe's is the distance between its sensor and the query's; a
    /// region's frame is centred on the fix (which may be far off), and its
    /// landmarks were fused from the mapping drives' views, which pass within
    /// a lane or two of a vehicle on the mapped road: eval-map's on-map bound.
    pub region_baseline_m: f64,
}

impl Default for UncertaintyParams {
    fn default() -> Self {
        // Measured (`objloc centroid-noise`, training side; see the module
        // doc), per-object planar σ after the pair's fit, at d ≈ 1.6 / 6 / 15 m:
        // car 0.073 / 0.154 / 0.246, trunk 0.038 / 0.069 / 0.119, pole 0.032 /
        // 0.057 / 0.100 m; σ_z car 0.045 / 0.102 / 0.183, trunk 0.068 / 0.176 /
        // 0.334, pole 0.088 / 0.168 / 0.293 m; the other classes from the
        // kitti07 revisits (d < 3 m) with the growth of the like kitti00 class.
        // Per pair: σ_xy 0.024 / 0.090 / 0.211 m, σ_yaw 0.062 / 0.123 / 0.261°.
        let c = |s0, g, z0, gz| ClassNoise { sigma0_xy_m: s0, growth_xy_per_m: g, sigma0_z_m: z0, growth_z_per_m: gz };
        let mut classes = BTreeMap::new();
        for (name, noise) in [
            ("car", c(0.07, 0.018, 0.045, 0.012)),
            ("truck", c(0.09, 0.018, 0.12, 0.012)),
            ("other-vehicle", c(0.09, 0.018, 0.12, 0.012)),
            ("trunk", c(0.035, 0.0085, 0.068, 0.022)),
            ("pole", c(0.03, 0.007, 0.088, 0.019)),
            ("traffic-sign", c(0.034, 0.007, 0.052, 0.019)),
            ("fence", c(0.062, 0.018, 0.116, 0.012)),
            ("building", c(0.168, 0.018, 0.10, 0.012)),
            ("vegetation", c(0.125, 0.018, 0.08, 0.012)),
            ("sidewalk", c(0.249, 0.018, 0.056, 0.012)),
            ("terrain", c(0.276, 0.018, 0.046, 0.012)),
        ] {
            classes.insert(name.to_string(), noise);
        }
        UncertaintyParams {
            classes,
            default_class: c(0.25, 0.018, 0.12, 0.012),
            pair: PairNoise {
                sigma0_xy_m: 0.02,
                growth_xy_per_m: 0.014,
                sigma0_yaw_deg: 0.05,
                growth_yaw_deg_per_m: 0.017,
            },
            scale: 1.0,
            tilt_prior_deg: 5.0,
            max_2sigma_position_m: 2.0,
            // The budget would allow 5°; 2° was chosen on the training side
            // (see significance.rs): few-inlier answers whose heading the
            // inliers barely hold are where the wrong ones were.
            max_2sigma_yaw_deg: 2.0,
            region_baseline_m: 5.0,
        }
    }
}

impl UncertaintyParams {
    fn noise(&self, class: Class) -> &ClassNoise {
        self.classes.get(class.name()).unwrap_or(&self.default_class)
    }

    /// Sanity checks.
    ///
    /// # Errors
    /// A σ, growth or limit that is negative or not finite, named.
    pub fn validate(&self) -> Result<(), String> {
        let ok = |v: f64| v.is_finite() && v >= 0.0;
        for (name, n) in
            self.classes.iter().map(|(k, v)| (k.as_str(), v)).chain([("default_class", &self.default_class)])
        {
            if ![n.sigma0_xy_m, n.growth_xy_per_m, n.sigma0_z_m, n.growth_z_per_m].into_iter().all(ok)
                || n.sigma0_xy_m == 0.0
                || n.sigma0_z_m == 0.0
            {
                return Err(format!("uncertainty.{name}: σ₀ must be > 0 and growths ≥ 0"));
            }
        }
        if !(self.scale > 0.0 && ok(self.scale) && self.tilt_prior_deg > 0.0 && ok(self.tilt_prior_deg)) {
            return Err("uncertainty.scale and tilt_prior_deg must be > 0".into());
        }
        if !(ok(self.max_2sigma_position_m) && ok(self.max_2sigma_yaw_deg)) {
            return Err("uncertainty limits must be ≥ 0".into());
        }
        Ok(())
    }
}

/// A pose's uncertainty.
#[derive(Debug, Clone, Copy)]
pub struct PoseUncertainty {
    /// 6×6 over (x, y, z, roll, pitch, yaw) of the query sensor's pose in the
    /// map frame, m² and rad² (translation = the sensor's position).
    pub covariance: Matrix6<f64>,
    /// √ of the largest eigenvalue of the x, y block, metres.
    pub sigma_position_m: f64,
    /// σ of the heading, degrees.
    pub sigma_yaw_deg: f64,
}

impl PoseUncertainty {
    /// Whether 2σ stays within the budget of `params`.
    pub fn within_budget(&self, params: &UncertaintyParams) -> bool {
        2.0 * self.sigma_position_m <= params.max_2sigma_position_m
            && 2.0 * self.sigma_yaw_deg <= params.max_2sigma_yaw_deg
    }
}

/// One inlier: the query object's class, its position mapped into the map
/// frame, and its map partner.
pub type Inlier = (Class, Point3<f64>, Point3<f64>);

/// The uncertainty of `t_map_from_query` given its inliers. When the
/// residuals are larger than the noise model expects (χ²/dof > 1: a loose
/// fit, as when a few inliers sit at the edge of the inlier radius), the
/// per-object part is inflated by that factor (the a-posteriori variance
/// factor of least squares). `None` with fewer than two inliers or a
/// degenerate geometry.
pub fn pose_uncertainty(
    t_map_from_query: &Pose,
    inliers: &[Inlier],
    baseline_m: Option<f64>,
    params: &UncertaintyParams,
) -> Option<PoseUncertainty> {
    if inliers.len() < 2 {
        return None;
    }
    let t = t_map_from_query.translation.vector;
    // A keyframe's baseline is where the query's sensor is in its frame.
    let baseline_m = baseline_m.unwrap_or_else(|| t.xy().norm());
    let mut h = Matrix6::zeros();
    let mut chi2 = 0.0;
    for (class, p, partner) in inliers {
        let (sxy, sz) = params.noise(*class).at(baseline_m);
        let (sxy, sz) = (sxy * params.scale, sz * params.scale);
        let r = partner - p;
        chi2 += (r.x * r.x + r.y * r.y) / (sxy * sxy) + r.z * r.z / (sz * sz);
        let w = Matrix3::from_diagonal(&nalgebra::Vector3::new(sxy.powi(-2), sxy.powi(-2), sz.powi(-2)));
        let mut j = Matrix3x6::zeros();
        j.fixed_view_mut::<3, 3>(0, 0).copy_from(&Matrix3::identity());
        j.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-(p.coords - t).cross_matrix()));
        h += j.transpose() * w * j;
    }
    let tilt = params.tilt_prior_deg.to_radians().powi(-2);
    h[(3, 3)] += tilt;
    h[(4, 4)] += tilt;
    // Four degrees of freedom are fitted (x, y, z, yaw; roll and pitch are
    // held by the prior).
    let dof = (3 * inliers.len()).saturating_sub(4).max(1) as f64;
    let variance_factor = (chi2 / dof).max(1.0);
    let mut covariance = h.try_inverse()? * variance_factor;
    if !covariance.iter().all(|v| v.is_finite()) {
        return None;
    }
    let pair = &params.pair;
    let sxy = pair.sigma0_xy_m.hypot(pair.growth_xy_per_m * baseline_m) * params.scale;
    let syaw = pair.sigma0_yaw_deg.hypot(pair.growth_yaw_deg_per_m * baseline_m).to_radians() * params.scale;
    covariance[(0, 0)] += sxy * sxy;
    covariance[(1, 1)] += sxy * sxy;
    covariance[(5, 5)] += syaw * syaw;
    let xy = covariance.fixed_view::<2, 2>(0, 0).symmetric_eigenvalues();
    let sigma_position_m = xy.max().max(0.0).sqrt();
    let sigma_yaw_deg = covariance[(5, 5)].max(0.0).sqrt().to_degrees();
    Some(PoseUncertainty { covariance, sigma_position_m, sigma_yaw_deg })
}

#[cfg(test)]
mod tests {
    use nalgebra::{Translation3, UnitQuaternion};

    use super::*;

    fn pole() -> Class {
        Class::from_raw_label(80).unwrap()
    }

    #[test]
    fn far_spread_objects_pin_the_heading_close_ones_do_not() {
        let params = UncertaintyParams::default();
        let pose = Pose::from_parts(Translation3::new(5.0, 0.0, 0.0), UnitQuaternion::identity());
        let ring = |r: f64| -> Vec<Inlier> {
            (0..6)
                .map(|k| {
                    let a = k as f64 * std::f64::consts::PI / 3.0;
                    let p = Point3::new(5.0 + r * a.cos(), r * a.sin(), 0.3 * k as f64);
                    (pole(), p, p)
                })
                .collect()
        };
        let near = pose_uncertainty(&pose, &ring(1.5), None, &params).unwrap();
        let far = pose_uncertainty(&pose, &ring(20.0), None, &params).unwrap();
        assert!(far.sigma_yaw_deg * 5.0 < near.sigma_yaw_deg, "{} vs {}", far.sigma_yaw_deg, near.sigma_yaw_deg);
        // σ_yaw ≈ σ / √(Σ r²) for a ring around the sensor, plus the pair floor.
        let (s, _) = params.noise(pole()).at(5.0);
        let floor_yaw = params.pair.sigma0_yaw_deg.hypot(params.pair.growth_yaw_deg_per_m * 5.0);
        let expected = (s / (6.0f64 * 20.0 * 20.0).sqrt()).to_degrees().hypot(floor_yaw);
        assert!((far.sigma_yaw_deg - expected).abs() < 0.05 * expected, "{} vs {expected}", far.sigma_yaw_deg);
        // Position: σ / √n per axis, plus the pair floor.
        let floor_xy = params.pair.sigma0_xy_m.hypot(params.pair.growth_xy_per_m * 5.0);
        let expected = (s / 6f64.sqrt()).hypot(floor_xy);
        assert!((far.sigma_position_m - expected).abs() < 0.05 * expected, "{} vs {expected}", far.sigma_position_m);
        assert!(far.within_budget(&params));
    }

    #[test]
    fn two_objects_in_line_leave_a_direction_free_and_are_refused() {
        let params = UncertaintyParams::default();
        let pose = Pose::identity();
        let (a, b) = (Point3::new(0.5, 0.0, 0.0), Point3::new(0.8, 0.0, 0.0));
        let pair = vec![(pole(), a, a), (pole(), b, b)];
        let u = pose_uncertainty(&pose, &pair, None, &params).unwrap();
        assert!(!u.within_budget(&params), "σ_yaw {} σ_xy {}", u.sigma_yaw_deg, u.sigma_position_m);
        assert!(pose_uncertainty(&pose, &pair[..1], None, &params).is_none());
    }
}
