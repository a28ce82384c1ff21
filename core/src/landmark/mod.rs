//! Landmark maps: many drives' object observations fused into one set of
//! static landmarks, against which a vehicle localises anywhere on a mapped
//! road (instead of near the keyframe a mapping car happened to stop at).
//!
//! ```text
//! posed frames of one pass (a drive)  →  each vehicle observation moved to
//!   its viewpoint-free centre (viewpoint.rs; the server moves a query's
//!   objects the same way)  →  fuse (fuse.rs): tracks within the
//!   pass, kept if seen in ≥ min_observations frames, merged into the map's
//!   landmarks; landmarks the pass should have seen but did not are missed
//! landmarks  ⇄  tile records (record.rs): 13 B served + 7 B bookkeeping
//! ```

mod fuse;
pub mod local_map;
mod record;
mod region;
mod viewpoint;

pub use fuse::{fuse_pass, served_mask, FusionParams, FusionReport, PosedFrame};
pub use local_map::{LocalMap, Window};
pub use record::{decode_tile, encode_tile, RecordError, BOOK_BYTES, SERVED_BYTES};
pub use region::{query_in_range, region_radius_m};
pub use viewpoint::ViewpointModel;

use nalgebra::Point3;

use crate::class::Class;

/// One fused landmark, in the frame of the fusion (a local ENU frame; a
/// tile's frame once stored).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Landmark {
    /// Semantic class.
    pub class: Class,
    /// Mean observed centroid (a vehicle's: its estimated centre), metres.
    pub position: Point3<f64>,
    /// RMS distance of its observations from `position`, metres: how much
    /// its centroid moves with the viewpoint (a pole hardly, a wall a lot).
    pub spread_m: f64,
    /// Frames that observed it, over all passes (saturating).
    pub observations: u32,
    /// Passes (drives) that observed it.
    pub passes: u32,
    /// Consecutive passes that went by within view of it without seeing it.
    pub misses: u32,
    /// Pass number that first saw it.
    pub first_seen: u32,
    /// Pass number that last saw it.
    pub last_seen: u32,
}

impl Landmark {
    /// Whether the map serves it to localisation: a landmark missed by as
    /// many passes as saw it is likely transient (a parked car gone) and is
    /// kept only as bookkeeping, until a later pass confirms or drops it.
    pub fn served(&self) -> bool {
        self.misses < self.passes
    }

    /// Its position uncertainty for matching, metres: the class's centroid
    /// σ, or its own measured spread when that is larger.
    pub fn sigma_m(&self, class_sigma_m: f64) -> f64 {
        class_sigma_m.max(self.spread_m)
    }
}
