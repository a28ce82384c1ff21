//! A `LocalizeStream`'s prior: where the stream's last answer put the
//! vehicle and how it was moving, carried forward to the next query's time.

use std::time::Instant;

use objloc_core::geo::Enu;

/// A prior older than this is ignored, seconds.
pub const PRIOR_MAX_AGE_S: f64 = 5.0;
/// Position uncertainty of a localised answer, metres.
pub const PRIOR_SIGMA_M: f64 = 1.0;
/// Growth of the prior's uncertainty per second without a velocity (m/s:
/// urban speeds)…
pub const PRIOR_DRIFT_M_S: f64 = 15.0;
/// …and with one (m/s²·s: what braking or turning changes).
pub const PRIOR_DRIFT_WITH_VELOCITY_M_S: f64 = 3.0;

/// Where a stream's previous answer put the vehicle, and how it was moving.
#[derive(Debug, Clone, Copy)]
pub struct Prior {
    /// WGS84 latitude.
    pub lat: f64,
    /// WGS84 longitude.
    pub lon: f64,
    /// When it was answered (server clock).
    pub at: Instant,
    /// The query's own timestamp, when it had one (vehicle clock).
    pub timestamp_ns: Option<i64>,
    /// Velocity east, north (m/s) from the stream's last two answers.
    pub velocity_en: Option<(f64, f64)>,
}

/// A prior's prediction for a query: (lat, lon) and σ, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prediction {
    /// WGS84 latitude.
    pub lat: f64,
    /// WGS84 longitude.
    pub lon: f64,
    /// Position uncertainty, metres.
    pub sigma_m: f64,
}

impl Prediction {
    /// This prediction fused with a fix at (lat, lon) of σ `fix_sigma_m`,
    /// each weighted by 1/σ²: the fused (lat, lon) and σ, metres.
    pub fn fused_with(&self, lat: f64, lon: f64, fix_sigma_m: f64) -> (f64, f64, f64) {
        let (sf, sp) = (fix_sigma_m.powi(2), self.sigma_m.powi(2));
        let w = sf / (sf + sp); // weight of the prediction
        let fix = Enu { lat0: lat, lon0: lon };
        let (e, n) = fix.to_enu(self.lat, self.lon);
        let (lat, lon) = fix.to_geodetic(w * e, w * n);
        (lat, lon, (sf * sp / (sf + sp)).sqrt())
    }
}

impl Prior {
    /// Seconds from this prior to a query stamped `timestamp_ns`: the
    /// vehicle's clock when both sides have one, else the server's.
    fn age_s(&self, timestamp_ns: Option<i64>) -> f64 {
        match (self.timestamp_ns, timestamp_ns) {
            (Some(a), Some(b)) if b > a => (b - a) as f64 * 1e-9,
            _ => self.at.elapsed().as_secs_f64(),
        }
    }

    /// Where the vehicle should be at a query stamped `timestamp_ns`, and how
    /// sure that is; `None` once the prior is too old.
    pub fn predict(&self, timestamp_ns: Option<i64>) -> Option<Prediction> {
        let age = self.age_s(timestamp_ns);
        if age > PRIOR_MAX_AGE_S {
            return None;
        }
        let (ve, vn) = self.velocity_en.unwrap_or((0.0, 0.0));
        let drift = if self.velocity_en.is_some() { PRIOR_DRIFT_WITH_VELOCITY_M_S } else { PRIOR_DRIFT_M_S };
        let (lat, lon) = Enu { lat0: self.lat, lon0: self.lon }.to_geodetic(ve * age, vn * age);
        Some(Prediction { lat, lon, sigma_m: PRIOR_SIGMA_M + drift * age })
    }

    /// The prior a new answer at (lat, lon) makes, with the velocity from `previous`.
    pub fn next(previous: Option<Prior>, lat: f64, lon: f64, timestamp_ns: Option<i64>) -> Prior {
        let mut p = Prior { lat, lon, at: Instant::now(), timestamp_ns, velocity_en: None };
        if let Some(prev) = previous {
            let dt = prev.age_s(timestamp_ns);
            if dt > 1e-3 && dt <= PRIOR_MAX_AGE_S {
                let (e, n) = Enu { lat0: prev.lat, lon0: prev.lon }.to_enu(lat, lon);
                p.velocity_en = Some((e / dt, n / dt));
            }
        }
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: i64 = 1_000_000_000;

    #[test]
    fn velocity_from_two_answers_carries_the_prediction_forward() {
        let enu = Enu { lat0: 49.0, lon0: 8.4 };
        let first = Prior::next(None, 49.0, 8.4, Some(0));
        assert!(first.velocity_en.is_none());
        let (lat, lon) = enu.to_geodetic(10.0, 0.0); // 10 m east in 1 s
        let second = Prior::next(Some(first), lat, lon, Some(S));
        let (ve, vn) = second.velocity_en.unwrap();
        assert!((ve - 10.0).abs() < 1e-6 && vn.abs() < 1e-6);
        let p = second.predict(Some(2 * S)).unwrap(); // one more second
        let (e, n) = enu.to_enu(p.lat, p.lon);
        assert!((e - 20.0).abs() < 1e-3 && n.abs() < 1e-3, "{e} {n}");
        assert!((p.sigma_m - (PRIOR_SIGMA_M + PRIOR_DRIFT_WITH_VELOCITY_M_S)).abs() < 1e-9);
    }

    #[test]
    fn without_velocity_the_prior_stays_and_grows_then_expires() {
        let p = Prior::next(None, 49.0, 8.4, Some(0));
        let half = p.predict(Some(S / 2)).unwrap();
        assert_eq!((half.lat, half.lon), (49.0, 8.4));
        assert!((half.sigma_m - (PRIOR_SIGMA_M + 0.5 * PRIOR_DRIFT_M_S)).abs() < 1e-9);
        assert!(p.predict(Some(6 * S)).is_none(), "older than PRIOR_MAX_AGE_S");
    }
}
