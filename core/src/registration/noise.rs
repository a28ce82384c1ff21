//! How far a class's centroid moves between two views of the same object —
//! the one table behind the matcher's consistency slack, ICP's weights and
//! the inlier radius. Compact objects (poles) barely move; large ones (a
//! building seen from two places) a lot, because a centroid is the centroid
//! of the *visible* part.

use std::collections::BTreeMap;
use std::sync::OnceLock;

use serde::{Deserialize, Serialize};

use crate::class::Class;

/// Centroid noise per class, metres; overridable by the params JSON
/// (`"centroid_noise": {"sigma_m": {"car": 0.25}, "default_sigma_m": 0.8}`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CentroidNoise {
    /// σ per class name (SemanticKITTI names, see [`Class::name`]), metres.
    pub sigma_m: BTreeMap<String, f64>,
    /// σ of a class that `sigma_m` does not list, metres.
    pub default_sigma_m: f64,
}

impl Default for CentroidNoise {
    fn default() -> Self {
        let mut sigma_m = BTreeMap::new();
        for name in ["pole", "trunk", "traffic-sign"] {
            sigma_m.insert(name.to_string(), 0.15);
        }
        for name in ["car", "truck", "other-vehicle", "bicycle", "motorcycle", "person", "bicyclist", "motorcyclist"] {
            sigma_m.insert(name.to_string(), 0.3);
        }
        sigma_m.insert("fence".to_string(), 0.5);
        CentroidNoise { sigma_m, default_sigma_m: 0.8 }
    }
}

impl CentroidNoise {
    /// The default table, built once.
    pub fn standard() -> &'static CentroidNoise {
        static STANDARD: OnceLock<CentroidNoise> = OnceLock::new();
        STANDARD.get_or_init(CentroidNoise::default)
    }

    /// σ of `class`, metres.
    pub fn sigma_m(&self, class: Class) -> f64 {
        self.sigma_m.get(class.name()).copied().unwrap_or(self.default_sigma_m)
    }

    /// The table with `extra_m` of independent error added to every class
    /// (σ² + extra²): objects moved by odometry into another scan's frame.
    pub fn with_extra_sigma(&self, extra_m: f64) -> CentroidNoise {
        let add = |s: f64| s.hypot(extra_m);
        CentroidNoise {
            sigma_m: self.sigma_m.iter().map(|(k, v)| (k.clone(), add(*v))).collect(),
            default_sigma_m: add(self.default_sigma_m),
        }
    }

    /// Sanity checks.
    ///
    /// # Errors
    /// A σ that is not finite and positive, named.
    pub fn validate(&self) -> Result<(), String> {
        let bad = |v: f64| !(v.is_finite() && v > 0.0);
        if let Some((name, v)) = self.sigma_m.iter().find(|(_, v)| bad(**v)) {
            return Err(format!("centroid_noise.sigma_m.{name} = {v} must be finite and > 0"));
        }
        if bad(self.default_sigma_m) {
            return Err(format!("centroid_noise.default_sigma_m = {} must be finite and > 0", self.default_sigma_m));
        }
        Ok(())
    }
}

/// σ of `class` in the default table, metres.
pub fn centroid_sigma_m(class: Class) -> f64 {
    CentroidNoise::standard().sigma_m(class)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_by_name_with_a_default() {
        let n = CentroidNoise::default();
        assert_eq!(n.sigma_m(Class::from_raw_label(80).unwrap()), 0.15); // pole
        assert_eq!(n.sigma_m(Class::from_raw_label(10).unwrap()), 0.3); // car
        assert_eq!(n.sigma_m(Class::from_raw_label(50).unwrap()), 0.8); // building: default
        let custom: CentroidNoise = serde_json::from_str(r#"{"sigma_m": {"car": 0.2}}"#).unwrap();
        assert_eq!(custom.sigma_m(Class::from_raw_label(10).unwrap()), 0.2);
        assert!(CentroidNoise { default_sigma_m: 0.0, ..CentroidNoise::default() }.validate().is_err());
    }
}
