//! A stream's local map: items that carry their scan's odometry pose are
//! gathered into the stream's window (the core's [`LocalMap`], the one the
//! vehicle's client builds), and the item localised is the window's fused
//! set with its window stated — so a vehicle streaming scans and odometry
//! gets what a vehicle building its own local map gets.
//!
//! Bounded per stream: the window keeps at most
//! [`objloc_core::landmark::local_map::MAX_SCANS`] scans, each within the
//! object limit.

use objloc_core::codec::{encode, Codec};
use objloc_core::io::pose_from_row_major;
use objloc_core::landmark::local_map::DEFAULT_WINDOW_M;
use objloc_core::landmark::LocalMap;

use super::request::{LocalizeRequest, ObjectsPayload, DEFAULT_ODOMETRY_SIGMA_PCT};
use super::{validate, Service};
use crate::error::ServiceError;

impl Service {
    /// `request` as the stream's window makes it: unchanged without
    /// odometry; else its scan added to `window` (started, or restarted when
    /// the item states another length) and the window's fused set in its
    /// place.
    ///
    /// # Errors
    /// A set that does not decode or is over the limits, a pose that is not
    /// a rigid 4×4, a window or odometry error out of range.
    pub fn stream_window(
        &self,
        window: &mut Option<LocalMap>,
        mut request: LocalizeRequest,
    ) -> Result<LocalizeRequest, ServiceError> {
        let Some(odometry) = request.odometry.take() else { return Ok(request) };
        let bad = ServiceError::InvalidArgument;
        if odometry.t_odom_from_vehicle.len() != 16 {
            return Err(bad("odometry.t_odom_from_vehicle must be 16 numbers (row-major 4×4)".into()));
        }
        let pose = pose_from_row_major(&odometry.t_odom_from_vehicle)
            .map_err(|e| bad(format!("odometry.t_odom_from_vehicle: {e}")))?;
        let window_m = odometry.window_m.unwrap_or(DEFAULT_WINDOW_M);
        let pct = odometry.odometry_sigma_pct.unwrap_or(DEFAULT_ODOMETRY_SIGMA_PCT);
        // The length and error checked as a request's window would be.
        validate::window(super::QueryWindow { window_m, scans: 1, odometry_sigma_pct: pct })?;
        let objects = validate::object_set(&request.objects, &self.set_limits()?)?;
        let map = match window {
            Some(m) if m.window_m() == window_m => m,
            _ => window.insert(LocalMap::new(window_m)),
        };
        map.set_odometry_sigma_pct(pct);
        map.add(&objects, pose);
        let fused = map.query();
        let bytes = encode(&fused, Codec::Wire13).map_err(|e| ServiceError::Internal(format!("window set: {e}")))?;
        request.objects = ObjectsPayload::Encoded(bytes.into());
        request.window = Some(map.window());
        Ok(request)
    }
}
