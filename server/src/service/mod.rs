//! The service every transport calls: each operation written once, in its
//! own file, taking a transport-neutral request and doing decoding,
//! validation, auth, limits and metrics itself.
//!
//! - [`localize`](Service::localize) (`localize.rs`): `select_keyframes →
//!   register_best → answer`;
//! - [`upload`](Service::upload) (`upload.rs`);
//! - tiles, one tile, delete, stats, readiness (`admin.rs`);
//!
//! and the parts they share: `auth.rs` (tokens, caller ids), `rate_limit.rs`,
//! `tile_cache.rs`, `prior.rs` (a stream's prior), `audit.rs`,
//! `validate.rs` (the checks of every request's content), `observe.rs`
//! (request ids, the one timing/metrics wrapper).

mod admin;
pub mod answer;
pub mod audit;
pub mod auth;
mod drives;
pub mod fair;
mod fuse;
mod landmarks;
mod localize;
pub mod map_view;
pub mod observe;
pub mod prior;
pub mod rate_limit;
mod read_cache;
pub mod recent;
pub mod request;
mod stream_window;
pub mod tile_cache;
mod upload;
pub mod validate;

use std::sync::Arc;

use objloc_core::extract::ExtractParams;
use objloc_core::geo::TileKey;
use objloc_core::landmark::ViewpointModel;
use objloc_core::registration::{GeometricMatcher, Matcher, RegistrationParams};
use objloc_learned::{LearnedMatcher, LearnedModel, LearnedParams, Mode};

pub use admin::{Readiness, TileDetail};
pub use answer::{LocalizeAnswer, Region, Stats, Times, UploadOutcome};
pub use auth::{Actor, Caller};
pub use drives::DriveTotals;
pub use localize::heading_deg;
pub use prior::Prior;
pub use request::{
    Attitude, Fix, JsonObject, KeyframeRequest, LocalizeRequest, ObjectsPayload, QueryWindow, StreamOdometry,
};
pub use upload::{drives_of, UploadCheck};

use crate::error::{ServiceError, StartupError};
use crate::settings::{MapKind, MatcherKind, Settings};
use crate::store::MapStore;
use audit::AuditLog;
use auth::Auth;
use rate_limit::RateLimiter;
use tile_cache::TileCache;
use validate::SetLimits;

/// Meta key of the map's extraction-parameter fingerprint (u64, little-endian).
const FINGERPRINT_KEY: &str = "extraction_fingerprint";
/// Meta key of the map's label-set version (u16, little-endian).
const LABEL_SET_KEY: &str = "label_set_version";
/// Meta key of the map version: a counter of writes that changed the map (u64, little-endian).
const MAP_VERSION_KEY: &str = "map_version";
/// Meta key of the mapped length (f64 LE, metres; objloc_core::coverage).
const MAPPED_M_KEY: &str = "mapped_m";
/// Meta key of the map's kind ([`MapKind::as_str`]).
const MAP_KIND_KEY: &str = "map_kind";
/// Meta key of the viewpoint model a landmark map is fused with (JSON).
const VIEWPOINT_KEY: &str = "fusion_viewpoint";

/// The service every transport calls.
pub struct Service {
    store: Arc<dyn MapStore>,
    settings: Settings,
    params: RegistrationParams,
    /// `params` for a widened search's answers beyond the fix's gate: the
    /// false-alarm budget ε·`fix_outlier_prior` (`service/landmarks.rs`).
    widened_params: RegistrationParams,
    matcher: Arc<dyn Matcher>,
    // Against a landmark region: the geometric matcher with the region's
    // bounds, or the learned one (which filters by the fix afterwards).
    region_matcher: Arc<dyn Matcher>,
    auth: Auth,
    rate: RateLimiter,
    cache: TileCache,
    landmarks: TileCache<objloc_core::landmark::Landmark>,
    map_kind: MapKind,
    audit: AuditLog,
    /// The matching work, shared fairly between clients.
    work: Arc<fair::FairGate>,
    /// The last localisations (the console's list).
    recent: recent::RecentLog,
    /// Map-wide reads' answers, per map state.
    reads: read_cache::ReadCache,
}

/// The store's kind; an empty store without one takes `wanted` (keyframes
/// by default) and records it. A store from before kinds is a keyframe map.
fn resolve_map_kind(store: &dyn MapStore, wanted: Option<MapKind>) -> Result<MapKind, StartupError> {
    let failed = |e: crate::store::StoreError| StartupError::Settings(format!("reading the map kind: {e}"));
    let stored = store.meta(MAP_KIND_KEY).map_err(failed)?;
    let kind = match stored {
        Some(v) => {
            let text = String::from_utf8_lossy(&v).into_owned();
            MapKind::parse(&text).ok_or_else(|| StartupError::Settings(format!("the store names map kind {text:?}")))?
        }
        None if store.region().is_some() => {
            // It takes no writes, and must not guess the kind a full node records.
            return Err(StartupError::Settings(
                "the cluster's map records no kind yet: a regional node follows a map a full node has started; \
                 start one first"
                    .into(),
            ));
        }
        None if store.tiles().map_err(failed)?.is_empty() => {
            let kind = wanted.unwrap_or_default();
            store.set_meta(MAP_KIND_KEY, kind.as_str().as_bytes()).map_err(failed)?;
            kind
        }
        None => MapKind::Keyframes,
    };
    match wanted {
        Some(w) if w != kind => Err(StartupError::Settings(format!(
            "the store at this --data is a {} map; it cannot serve as a {} map (use another --data)",
            kind.as_str(),
            w.as_str()
        ))),
        _ => Ok(kind),
    }
}

/// The viewpoint model of a landmark map. Fusion and queries must use one
/// model (a landmark fused at a car's centre is not where a query's raw
/// centroid lies), so the store's wins over the settings' (logged when they
/// differ); a landmark store that fused before the model was fused without
/// it (gain 0); a new one records the settings'. Keyframe maps do not use it.
fn resolve_viewpoint(
    store: &dyn MapStore,
    kind: MapKind,
    wanted: &ViewpointModel,
) -> Result<ViewpointModel, StartupError> {
    if kind != MapKind::Landmarks {
        return Ok(wanted.clone());
    }
    let failed = |e: crate::store::StoreError| StartupError::Settings(format!("reading the viewpoint model: {e}"));
    if let Some(v) = store.meta(VIEWPOINT_KEY).map_err(failed)? {
        let stored: ViewpointModel = serde_json::from_slice(&v)
            .map_err(|e| StartupError::Settings(format!("the store's viewpoint model does not read: {e}")))?;
        if &stored != wanted {
            tracing::warn!(
                store = %String::from_utf8_lossy(&v),
                "fusion.viewpoint differs from the model this map was fused with: the map's is used (a new --data takes the settings')"
            );
        }
        return Ok(stored);
    }
    if store.meta(crate::store::FUSION_PASS_KEY).map_err(failed)?.is_some() {
        // Unrecorded but fused: fused before the model, and it stays so (one
        // meta read, not a scan of the map at every start).
        return Ok(ViewpointModel { gain: 0.0, ..wanted.clone() });
    }
    if store.region().is_some() {
        // A regional node takes no writes; started before any full node has
        // recorded the model (a cluster started at once), it uses the
        // settings' — the model a full node with the same settings records.
        tracing::info!("the map records no viewpoint model yet: the settings' is used (a full node records it)");
        return Ok(wanted.clone());
    }
    let json = serde_json::to_vec(wanted).map_err(|e| StartupError::Settings(e.to_string()))?;
    store.set_meta(VIEWPOINT_KEY, &json).map_err(failed)?;
    Ok(wanted.clone())
}

/// The matcher `kind` names; the learned ones load the model into ONNX
/// Runtime now, so a missing runtime fails at start with what to install.
fn build_matcher(settings: &Settings) -> Result<Arc<dyn Matcher>, StartupError> {
    let mode = match settings.matcher {
        MatcherKind::Geometric => return Ok(Arc::new(GeometricMatcher::default())),
        MatcherKind::Learned => Mode::Learned,
        MatcherKind::Hybrid => Mode::Hybrid,
    };
    if let Some(lib) = &settings.ort_library {
        objloc_learned::runtime::use_library(lib);
    }
    let model = LearnedModel::bundled().map_err(|e| StartupError::Matcher(e.to_string()))?;
    Ok(Arc::new(LearnedMatcher::new(Arc::new(model), mode, LearnedParams::default(), GeometricMatcher::default())))
}

impl Service {
    /// A service over `store`.
    ///
    /// # Errors
    /// Settings out of range, or a matcher that cannot be loaded.
    pub fn new(store: Arc<dyn MapStore>, mut settings: Settings) -> Result<Service, StartupError> {
        settings.validate().map_err(StartupError::Settings)?;
        let params = RegistrationParams::default();
        params.validate().map_err(StartupError::Settings)?;
        let mut widened_params = params.clone();
        widened_params.significance.max_log10_nfa += settings.fix_outlier_prior.log10();
        let matcher = build_matcher(&settings)?;
        let map_kind = resolve_map_kind(store.as_ref(), settings.map_kind)?;
        settings.fusion.viewpoint = resolve_viewpoint(store.as_ref(), map_kind, &settings.fusion.viewpoint)?;
        if map_kind == MapKind::Landmarks && settings.matcher == MatcherKind::Learned {
            // Trained on keyframe pairs, the network ranks a region's hundreds
            // of landmarks poorly (eval-map, kitti00: 3.7 % against hybrid's 98.2).
            tracing::warn!(
                "matcher = \"learned\" localises few queries against a landmark map: use geometric or hybrid"
            );
        }
        let region_matcher: Arc<dyn Matcher> = match settings.matcher {
            MatcherKind::Geometric => Arc::new(GeometricMatcher::new(settings.region_matcher.clone())),
            _ => Arc::clone(&matcher),
        };
        Ok(Service {
            landmarks: TileCache::new(settings.cache_bytes, settings.cache_empty_tiles),
            map_kind,
            store,
            params,
            widened_params,
            matcher,
            region_matcher,
            auth: Auth::new(
                settings.tokens.clone(),
                settings.viewer_tokens.clone(),
                settings.auth_reads,
                auth::FailureBudget {
                    per_address_per_s: settings.auth_failures_per_s,
                    burst: settings.auth_failure_burst,
                    all_per_s: settings.auth_failures_total_per_s,
                },
            ),
            rate: RateLimiter::new(settings.rate_limit_per_s, settings.rate_limit_burst),
            cache: TileCache::new(settings.cache_bytes, settings.cache_empty_tiles),
            audit: AuditLog::new(settings.data_dir.join("audit.log")),
            work: fair::FairGate::new(
                std::thread::available_parallelism().map_or(2, std::num::NonZeroUsize::get),
                settings.max_in_flight,
                settings.max_in_flight_per_client.unwrap_or(settings.max_in_flight.div_ceil(4)),
            ),
            recent: recent::RecentLog::new(settings.recent_localisations),
            reads: read_cache::ReadCache::default(),
            settings,
        })
    }

    /// What the map holds.
    pub fn map_kind(&self) -> MapKind {
        self.map_kind
    }

    /// The settings.
    pub fn settings(&self) -> &Settings {
        &self.settings
    }

    /// The matcher's name (`geometric`, `learned`, `hybrid`).
    pub fn matcher_name(&self) -> &'static str {
        self.matcher.name()
    }

    /// The map version: how many writes have changed the map (read from
    /// the store, so a node of a cluster reports the version it applied).
    pub fn map_version(&self) -> u64 {
        self.stored_map_version().unwrap_or(0)
    }

    /// The state map-wide reads are cached for (`read_cache.rs`).
    fn read_state(&self) -> (u64, u64) {
        self.reads.state(self.map_version())
    }

    fn stored_map_version(&self) -> Result<u64, ServiceError> {
        Ok(self.store.meta(MAP_VERSION_KEY)?.and_then(|v| v.try_into().ok()).map_or(0, u64::from_le_bytes))
    }

    /// Counts a write that changed the map; call inside the write's section
    /// (`in_section`), so no other write reads the same version.
    fn bump_map_version(&self) -> Result<u64, ServiceError> {
        let v = self.stored_map_version()? + 1;
        self.store.set_meta(MAP_VERSION_KEY, &v.to_le_bytes())?;
        Ok(v)
    }

    /// Runs `writes` as one write section of the store: all of it or none
    /// is written, and no other writer (of this process or, in a cluster,
    /// of any node) writes in between. Blocking: call on the blocking pool
    /// or for short work.
    fn in_section<T>(&self, writes: impl FnOnce() -> Result<T, ServiceError>) -> Result<T, ServiceError> {
        self.store.begin()?;
        match writes() {
            Ok(out) => {
                let committed = self.store.commit();
                self.reads.invalidate();
                committed?;
                Ok(out)
            }
            Err(e) => {
                self.store.abort();
                Err(e)
            }
        }
    }

    /// Drops cached tiles a write elsewhere changed (a cluster node applying
    /// the shared map's records).
    pub fn tiles_changed(&self, tiles: &[TileKey]) {
        self.reads.invalidate();
        for &t in tiles {
            self.cache.invalidate(t);
            self.landmarks.invalidate(t);
        }
    }

    /// The map's extraction-parameter fingerprint, once an upload recorded one.
    ///
    /// # Errors
    /// Store failure.
    pub fn map_fingerprint(&self) -> Result<Option<u64>, ServiceError> {
        Ok(self.store.meta(FINGERPRINT_KEY)?.and_then(|v| v.try_into().ok()).map(u64::from_le_bytes))
    }

    fn map_label_set(&self) -> Result<Option<u16>, ServiceError> {
        Ok(self.store.meta(LABEL_SET_KEY)?.and_then(|v| v.try_into().ok()).map(u16::from_le_bytes))
    }

    /// The limits a request's set is checked against.
    fn set_limits(&self) -> Result<SetLimits, ServiceError> {
        Ok(SetLimits {
            max_bytes: self.settings.max_request_bytes,
            max_objects: self.settings.max_objects,
            map_label_set: self.map_label_set()?,
        })
    }

    /// The tiles of a search area (`radius_m` around lat, lon), refused when
    /// they are more than `max_search_tiles`: a wide fix near the poles
    /// would otherwise make one request read thousands of tiles.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`], naming the area and the bound;
    /// [`ServiceError::OutsideRegion`] on a regional node.
    fn search_tiles(&self, lat: f64, lon: f64, radius_m: f64) -> Result<Vec<TileKey>, ServiceError> {
        let n = TileKey::count_within(lat, lon, radius_m);
        let limit = self.settings.max_search_tiles;
        if n > limit {
            return Err(ServiceError::InvalidArgument(format!(
                "the search area ({radius_m:.0} m around {lat:.5}, {lon:.5}) spans {n} map tiles, more than \
                 max_search_tiles = {limit}: send a fix with a smaller accuracy_m"
            )));
        }
        let tiles = TileKey::within(lat, lon, radius_m);
        if let Some(region) = self.store.region() {
            // Part of an area would be matched against part of the map: a
            // regional node refuses it rather than risk a wrong answer.
            if let Some(out) = tiles.iter().find(|t| !region.contains(**t)) {
                return Err(ServiceError::OutsideRegion(format!(
                    "the search area ({radius_m:.0} m around {lat:.5}, {lon:.5}) reaches tile {out}, which this \
                     node does not follow (its region: {region}); ask a node that follows this area or the whole map"
                )));
            }
        }
        Ok(tiles)
    }

    /// Refuses objects extracted with other parameters than the map's (both known).
    fn check_fingerprint(&self, given: Option<u64>, what: &str) -> Result<(), ServiceError> {
        let Some(g) = given else { return Ok(()) }; // unknown: nothing to check, no store read
        match self.map_fingerprint()? {
            Some(m) if g != m => Err(ServiceError::ExtractionMismatch(format!(
                "{what} was extracted with parameters {}, the map with {}: \
                 extract with the map's parameters or rebuild the map",
                ExtractParams::fingerprint_text(g),
                ExtractParams::fingerprint_text(m)
            ))),
            _ => Ok(()),
        }
    }
}

/// Now, Unix milliseconds (0 before 1970: a clock that wrong is not ours to fix).
pub fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX))
}

/// Milliseconds since `t`.
fn ms(t: std::time::Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Runs CPU or blocking work on tokio's blocking pool; a task that panicked
/// or was cancelled is the server's failure ([`ServiceError::Internal`]).
async fn blocking<T: Send + 'static>(
    what: &'static str,
    job: impl FnOnce() -> Result<T, ServiceError> + Send + 'static,
) -> Result<T, ServiceError> {
    tokio::task::spawn_blocking(job).await.map_err(|e| ServiceError::Internal(format!("{what} task failed: {e}")))?
}

#[cfg(test)]
mod tests {
    use objloc_core::landmark::{encode_tile, Landmark};

    use super::*;
    use crate::store::{LandmarkWrite, SledStore};

    fn model(gain: f64) -> ViewpointModel {
        ViewpointModel { gain, ..ViewpointModel::default() }
    }

    #[test]
    fn a_landmark_map_keeps_the_viewpoint_model_it_was_fused_with() {
        let dir = tempfile::tempdir().unwrap();
        let store = SledStore::open(dir.path()).unwrap();
        // A new map records the settings' model; later settings do not change it.
        assert_eq!(resolve_viewpoint(&store, MapKind::Landmarks, &model(0.5)).unwrap(), model(0.5));
        assert_eq!(resolve_viewpoint(&store, MapKind::Landmarks, &model(0.3)).unwrap(), model(0.5));

        // A landmark map fused before the model existed (fused, no record)
        // was fused at the raw centroids, and stays so.
        let old = tempfile::tempdir().unwrap();
        let store = SledStore::open(old.path()).unwrap();
        let pole = Landmark {
            class: objloc_core::Class::from_name("pole").unwrap(),
            position: nalgebra::Point3::new(1.0, 2.0, 0.5),
            spread_m: 0.1,
            observations: 5,
            passes: 1,
            misses: 0,
            first_seen: 1,
            last_seen: 1,
        };
        let (served, book) = encode_tile(&[pole], &[true]);
        let tile = TileKey::of(49.011, 8.4237);
        store
            .put_landmarks(&LandmarkWrite {
                tiles: vec![(tile, served, book)],
                fused: vec![crate::store::FusedKeyframe {
                    drive: String::new(),
                    id: 1,
                    lat: 49.011,
                    lon: 8.4237,
                    hash: 7,
                }],
                pass: 1,
                drive: None,
            })
            .unwrap();
        assert_eq!(resolve_viewpoint(&store, MapKind::Landmarks, &model(0.5)).unwrap(), model(0.0));
        assert_eq!(store.meta(VIEWPOINT_KEY).unwrap(), None, "an old store is not written at start");
    }
}
