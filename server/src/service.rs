//! Each operation of the server, written once; gRPC and HTTP handlers only
//! convert to and from these types and call in.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use nalgebra::{Matrix3, Matrix6, Quaternion, Translation3, UnitQuaternion, Vector3};
use objloc_core::codec::{decode, encode, Codec, CodecError, CompactParams};
use objloc_core::extract::ExtractParams;
use objloc_core::registration::{register, GeometricMatcher, Matcher, PreparedSet, RegistrationParams};
use objloc_core::{Class, Object, ObjectSet, Pose, LABEL_SET_VERSION};
use objloc_learned::{LearnedMatcher, LearnedModel, LearnedParams, Mode};
use tokio::sync::Semaphore;

use crate::error::ServiceError;
use crate::settings::{MatcherKind, Settings};
use crate::store::{MapStore, StoredKeyframe, TileStats};
use crate::tiles::{valid_lat_lon, Enu, TileKey};

/// A rough GNSS fix.
#[derive(Debug, Clone, Copy)]
pub struct Fix {
    /// WGS84 degrees.
    pub lat: f64,
    /// WGS84 degrees.
    pub lon: f64,
    /// Horizontal accuracy, metres.
    pub accuracy_m: Option<f64>,
    /// Compass heading, degrees (not used as a prior today).
    pub heading_deg: Option<f64>,
}

/// A localisation request, decoded.
#[derive(Debug, Clone)]
pub struct LocalizeInput {
    /// The vehicle's objects in its LiDAR frame.
    pub objects: ObjectSet,
    /// The fix.
    pub fix: Fix,
    /// Echoed.
    pub request_id: String,
    /// Echoed.
    pub timestamp_ns: Option<i64>,
    /// Time spent decoding, ms.
    pub decode_ms: f64,
    /// Who is asking, for rate limits: see [`client_key`].
    pub client: String,
    /// Fingerprint of the extraction parameters, when the vehicle says.
    pub extraction_fingerprint: Option<u64>,
    /// A stream's previous localised position, if any.
    pub prior: Option<Prior>,
}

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
    /// sure that is: (lat, lon, σ metres); `None` once the prior is too old.
    fn predict(&self, timestamp_ns: Option<i64>) -> Option<(f64, f64, f64)> {
        let age = self.age_s(timestamp_ns);
        if age > PRIOR_MAX_AGE_S {
            return None;
        }
        let (ve, vn) = self.velocity_en.unwrap_or((0.0, 0.0));
        let drift = if self.velocity_en.is_some() { PRIOR_DRIFT_WITH_VELOCITY_M_S } else { PRIOR_DRIFT_M_S };
        let (lat, lon) = Enu { lat0: self.lat, lon0: self.lon }.to_geodetic(ve * age, vn * age);
        Some((lat, lon, PRIOR_SIGMA_M + drift * age))
    }

    /// The prior a new answer at (lat, lon) makes, with the velocity from this one.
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

/// A prior older than this is ignored, seconds.
const PRIOR_MAX_AGE_S: f64 = 5.0;
/// Position uncertainty of a localised answer, metres.
const PRIOR_SIGMA_M: f64 = 1.0;
/// Growth of the prior's uncertainty per second without a velocity (m/s:
/// urban speeds) and with one (m/s²·s: what braking or turning changes).
const PRIOR_DRIFT_M_S: f64 = 15.0;
const PRIOR_DRIFT_WITH_VELOCITY_M_S: f64 = 3.0;

/// The rate-limit key of a request: a fingerprint of its bearer token when it
/// has one, else the peer address.
pub fn client_key(authorization: Option<&str>, peer: Option<std::net::SocketAddr>) -> String {
    match authorization.and_then(|h| h.strip_prefix("Bearer ")) {
        Some(t) => token_id(t),
        None => peer.map_or_else(|| "unknown".to_string(), |p| format!("peer:{}", p.ip())),
    }
}

/// The id of a token in logs, audit records and rate limits (never the token).
fn token_id(token: &str) -> String {
    format!("token:{:08x}", objloc_core::hash::fnv1a64(token.as_bytes()) >> 32)
}

struct Bucket {
    tokens: f64,
    last: Instant,
}

/// Server time per stage, ms.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct Times {
    /// Decoding the set.
    pub decode_ms: f64,
    /// Finding the keyframes near the fix.
    pub lookup_ms: f64,
    /// Registration against them.
    pub register_ms: f64,
    /// Whole request.
    pub total_ms: f64,
}

/// The answer to a localisation.
#[derive(Debug, Clone, Default)]
pub struct LocalizeAnswer {
    /// Localised or not.
    pub localised: bool,
    /// Why not.
    pub reason: Option<String>,
    /// Vehicle pose in the matched keyframe's LiDAR frame.
    pub t_keyframe_from_vehicle: Option<Pose>,
    /// Vehicle pose in the tile's ENU frame.
    pub t_tile_from_vehicle: Option<Pose>,
    /// WGS84 of the vehicle.
    pub lat: f64,
    /// WGS84 of the vehicle.
    pub lon: f64,
    /// Compass heading of the vehicle's x axis, degrees clockwise from north.
    pub heading_deg: f64,
    /// 6×6 over (x, y, z, roll, pitch, yaw) in the tile frame.
    pub covariance: Option<Matrix6<f64>>,
    /// 0–1.
    pub confidence: f64,
    /// Inliers.
    pub inliers: u32,
    /// ICP residual, m.
    pub rmse_m: f64,
    /// Matched keyframe.
    pub keyframe: Option<u64>,
    /// Its tile.
    pub tile: Option<TileKey>,
    /// Keyframes registered against.
    pub keyframes_tried: u32,
    /// Stage times.
    pub times: Times,
    /// Echoed.
    pub request_id: String,
    /// Echoed.
    pub timestamp_ns: Option<i64>,
    /// Whether keyframes were searched around a stream's prior.
    pub used_prior: bool,
}

impl LocalizeAnswer {
    /// The prior this answer gives the next query of a stream (`previous`:
    /// the stream's prior before it), if it localised.
    pub fn prior(&self, previous: Option<Prior>) -> Option<Prior> {
        self.localised.then(|| Prior::next(previous, self.lat, self.lon, self.timestamp_ns))
    }
}

/// One keyframe of an upload.
#[derive(Debug, Clone)]
pub struct KeyframeInput {
    /// Unique id.
    pub id: u64,
    /// Encoded object set.
    pub objects: Vec<u8>,
    /// WGS84 of the LiDAR origin.
    pub lat: f64,
    /// WGS84 of the LiDAR origin.
    pub lon: f64,
    /// Height, m.
    pub height_m: f64,
    /// Rotation ENU-from-LiDAR (w, x, y, z).
    pub q_wxyz: [f64; 4],
    /// Fingerprint of the extraction parameters, when the uploader says.
    pub extraction_fingerprint: Option<u64>,
}

/// What an upload did.
#[derive(Debug, Clone, Default)]
pub struct UploadOutcome {
    /// Written.
    pub stored: u32,
    /// Identical re-uploads.
    pub unchanged: u32,
    /// Every id of the request (durable).
    pub acknowledged: Vec<u64>,
}

/// Map totals.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Stats {
    /// Tiles.
    pub tiles: u64,
    /// Keyframes.
    pub keyframes: u64,
    /// Record bytes.
    pub bytes: u64,
    /// The map's label-set version (0: empty map).
    pub label_set_version: u16,
    /// The map's extraction-parameter fingerprint, once recorded.
    pub extraction_fingerprint: Option<u64>,
}

/// A decoded keyframe, ready to register against.
pub struct CachedKeyframe {
    /// As stored.
    pub stored: StoredKeyframe,
    /// Prepared for matching.
    pub prepared: PreparedSet,
}

/// Who made a write, for the audit log: a fingerprint of the token (never
/// the token itself), or a named internal actor.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Actor(pub String);

impl Actor {
    /// An internal actor (e.g. the demo loader).
    pub fn system(name: &str) -> Actor {
        Actor(format!("system:{name}"))
    }
}

/// Decoded tiles, bounded by keyframe count; the oldest tile goes first.
#[derive(Default)]
struct TileCache {
    tiles: HashMap<TileKey, Arc<Vec<CachedKeyframe>>>,
    order: VecDeque<TileKey>,
    keyframes: usize,
}

/// The service every transport calls.
pub struct Service {
    store: Arc<dyn MapStore>,
    settings: Settings,
    cache: Mutex<TileCache>,
    in_flight: Arc<Semaphore>,
    matcher: Arc<dyn Matcher>,
    params: RegistrationParams,
    buckets: Mutex<HashMap<String, Bucket>>,
}

/// A request id for logs: the caller's (trimmed to 64 printable characters)
/// or a new process-unique one.
pub fn request_id_or_new(given: Option<&str>) -> String {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
    match given.map(|g| g.chars().filter(|c| c.is_ascii_graphic()).take(64).collect::<String>()) {
        Some(g) if !g.is_empty() => g,
        _ => format!("srv-{:x}-{}", std::process::id(), NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)),
    }
}

/// Meta key of the map's extraction-parameter fingerprint (u64, little-endian).
const FINGERPRINT_KEY: &str = "extraction_fingerprint";

fn ct_eq(a: &[u8], b: &[u8]) -> bool {
    // Constant time in the content; the length of a token is not a secret.
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Compass heading (clockwise from north) of a pose's x axis in ENU.
pub fn heading_deg(t_enu_from_x: &Pose) -> f64 {
    let v = t_enu_from_x.rotation * Vector3::x();
    (90.0 - v.y.atan2(v.x).to_degrees()).rem_euclid(360.0)
}

/// The matcher `kind` names; the learned ones load the bundled model into
/// ONNX Runtime now, so a missing runtime fails at start with what to install.
fn build_matcher(kind: MatcherKind) -> Result<Arc<dyn Matcher>, ServiceError> {
    let mode = match kind {
        MatcherKind::Geometric => return Ok(Arc::new(GeometricMatcher::default())),
        MatcherKind::Learned => Mode::Learned,
        MatcherKind::Hybrid => Mode::Hybrid,
    };
    let model = LearnedModel::bundled().map_err(|e| ServiceError::InvalidArgument(format!("matcher: {e}")))?;
    Ok(Arc::new(LearnedMatcher::new(Arc::new(model), mode, LearnedParams::default(), GeometricMatcher::default())))
}

impl Service {
    /// A service over `store`.
    ///
    /// # Errors
    /// Invalid settings.
    pub fn new(store: Arc<dyn MapStore>, settings: Settings) -> Result<Service, ServiceError> {
        settings.validate().map_err(ServiceError::InvalidArgument)?;
        let params = RegistrationParams { max_objects: settings.max_objects, ..RegistrationParams::default() };
        let matcher = build_matcher(settings.matcher)?;
        Ok(Service {
            store,
            in_flight: Arc::new(Semaphore::new(settings.max_in_flight)),
            settings,
            cache: Mutex::new(TileCache::default()),
            matcher,
            params,
            buckets: Mutex::new(HashMap::new()),
        })
    }

    /// The settings.
    pub fn settings(&self) -> &Settings {
        &self.settings
    }

    /// Checks a write's bearer token (`Authorization: Bearer <token>`).
    ///
    /// # Errors
    /// [`ServiceError::Unauthenticated`] when missing or wrong, or when the
    /// server has no tokens (writes are then disabled).
    pub fn authorize_write(&self, authorization: Option<&str>) -> Result<Actor, ServiceError> {
        if self.settings.tokens.is_empty() {
            return Err(ServiceError::Unauthenticated("this server has no write tokens configured"));
        }
        let token = authorization
            .and_then(|h| h.strip_prefix("Bearer "))
            .ok_or(ServiceError::Unauthenticated("missing 'authorization: Bearer <token>'"))?;
        if self.settings.tokens.iter().any(|t| ct_eq(t.as_bytes(), token.as_bytes())) {
            Ok(Actor(token_id(token)))
        } else {
            Err(ServiceError::Unauthenticated("wrong token"))
        }
    }

    /// Checks a read's token when reads require one.
    ///
    /// # Errors
    /// As [`Service::authorize_write`] when `auth_reads` is set.
    pub fn authorize_read(&self, authorization: Option<&str>) -> Result<(), ServiceError> {
        if self.settings.auth_reads {
            self.authorize_write(authorization).map(|_| ())
        } else {
            Ok(())
        }
    }

    /// Takes one request from `client`'s token bucket.
    ///
    /// # Errors
    /// [`ServiceError::RateLimited`] when the bucket is empty.
    pub fn check_rate(&self, client: &str) -> Result<(), ServiceError> {
        let (rate, burst) = (self.settings.rate_limit_per_s, self.settings.rate_limit_burst);
        if rate <= 0.0 {
            return Ok(());
        }
        let now = Instant::now();
        let mut buckets = self.buckets.lock().expect("rate-limit lock");
        if buckets.len() > 100_000 {
            buckets.clear(); // bounded memory under a flood of peers
        }
        let b = buckets.entry(client.to_string()).or_insert(Bucket { tokens: burst, last: now });
        b.tokens = (b.tokens + now.duration_since(b.last).as_secs_f64() * rate).min(burst);
        b.last = now;
        if b.tokens < 1.0 {
            metrics::counter!("objloc_rate_limited_total").increment(1);
            return Err(ServiceError::RateLimited(rate));
        }
        b.tokens -= 1.0;
        Ok(())
    }

    /// The map's extraction-parameter fingerprint, once an upload recorded one.
    pub fn map_fingerprint(&self) -> Result<Option<u64>, ServiceError> {
        Ok(self.store.meta(FINGERPRINT_KEY)?.and_then(|v| v.try_into().ok()).map(u64::from_le_bytes))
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

    fn map_label_set(&self) -> Result<Option<u16>, ServiceError> {
        Ok(self.store.meta("label_set_version")?.and_then(|v| v.try_into().ok()).map(u16::from_le_bytes))
    }

    /// Decodes an encoded object set, enforcing the limits and the map's label set.
    ///
    /// # Errors
    /// Size, decoding, object count or label-set violations, named.
    pub fn decode_objects(&self, bytes: &[u8]) -> Result<ObjectSet, ServiceError> {
        if bytes.len() > self.settings.max_request_bytes {
            return Err(ServiceError::TooLarge { size: bytes.len(), limit: self.settings.max_request_bytes });
        }
        let set = decode(bytes).map_err(|e| ServiceError::InvalidArgument(format!("object set: {e}")))?;
        self.check_set(set)
    }

    /// Builds a set from JSON objects (SemanticKITTI ids), with the same checks.
    ///
    /// # Errors
    /// A non-finite or out-of-range coordinate or an unknown class, by index.
    pub fn objects_from_json(&self, objects: &[([f64; 3], u16)]) -> Result<ObjectSet, ServiceError> {
        let mut out = Vec::with_capacity(objects.len().min(self.settings.max_objects + 1));
        for (index, (p, id)) in objects.iter().enumerate() {
            let class = Class::from_raw_label(*id).ok_or_else(|| {
                ServiceError::InvalidArgument(format!(
                    "objects[{index}]: class {id} is not a SemanticKITTI id of label set {LABEL_SET_VERSION}"
                ))
            })?;
            for (k, axis) in ["x", "y", "z"].iter().enumerate() {
                if !p[k].is_finite() || p[k].abs() > f64::from(objloc_core::codec::MAX_ABS_COORD_M) {
                    return Err(ServiceError::InvalidArgument(format!(
                        "objects[{index}].{axis} = {} is not a finite coordinate within ±{} m",
                        p[k],
                        objloc_core::codec::MAX_ABS_COORD_M
                    )));
                }
            }
            out.push(Object { position_m: [p[0] as f32, p[1] as f32, p[2] as f32], class });
        }
        self.check_set(ObjectSet::new(out))
    }

    fn check_set(&self, set: ObjectSet) -> Result<ObjectSet, ServiceError> {
        if set.len() > self.settings.max_objects {
            return Err(ServiceError::InvalidArgument(format!(
                "{} objects exceed the limit of {}",
                set.len(),
                self.settings.max_objects
            )));
        }
        if set.label_set_version != LABEL_SET_VERSION {
            return Err(ServiceError::LabelSetMismatch(format!(
                "the set uses label set {}, this server {LABEL_SET_VERSION}",
                set.label_set_version
            )));
        }
        if let Some(map) = self.map_label_set()? {
            if map != set.label_set_version {
                return Err(ServiceError::LabelSetMismatch(format!(
                    "the set uses label set {}, the map {map}",
                    set.label_set_version
                )));
            }
        }
        Ok(set)
    }

    fn check_fix(fix: &Fix) -> Result<(), ServiceError> {
        if !valid_lat_lon(fix.lat, fix.lon) {
            return Err(ServiceError::InvalidArgument(format!(
                "fix lat {} lon {} is not a valid WGS84 position",
                fix.lat, fix.lon
            )));
        }
        if fix.accuracy_m.is_some_and(|a| !(a.is_finite() && a > 0.0 && a <= 1000.0)) {
            return Err(ServiceError::InvalidArgument("accuracy_m must be in (0, 1000]".into()));
        }
        Ok(())
    }

    /// Localises a vehicle.
    ///
    /// # Errors
    /// Invalid fix, overload, deadline or store failure. "Not localised" is an answer.
    pub async fn localize(self: &Arc<Self>, input: LocalizeInput) -> Result<LocalizeAnswer, ServiceError> {
        Self::check_fix(&input.fix)?;
        self.check_rate(&input.client)?;
        self.check_fingerprint(input.extraction_fingerprint, "the query")?;
        let start = Instant::now();
        let permit = self
            .in_flight
            .clone()
            .try_acquire_owned()
            .map_err(|_| ServiceError::Overloaded(self.settings.max_in_flight))?;
        let this = Arc::clone(self);
        let deadline = std::time::Duration::from_millis(self.settings.deadline_ms);
        // Matching and ICP are CPU work: on the blocking pool, bounded by the
        // semaphore, inside the request's span so its log lines carry the id.
        let span = tracing::info_span!("localize", client_request_id = %input.request_id);
        let job = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            let _in = span.enter();
            this.localize_blocking(input)
        });
        let mut answer = match tokio::time::timeout(deadline, job).await {
            Err(_) => return Err(ServiceError::DeadlineExceeded(self.settings.deadline_ms)),
            Ok(Err(join)) => {
                return Err(ServiceError::Store(crate::store::StoreError::Engine(format!(
                    "localisation task failed: {join}"
                ))))
            }
            Ok(Ok(r)) => r?,
        };
        answer.times.total_ms = ms(start) + answer.times.decode_ms;
        let status = if answer.localised { "localised" } else { "not_localised" };
        metrics::counter!("objloc_localisations_total", "status" => status).increment(1);
        metrics::histogram!("objloc_register_seconds").record(answer.times.register_ms * 1e-3);
        tracing::debug!(
            client_request_id = %answer.request_id,
            status,
            reason = answer.reason.as_deref().unwrap_or(""),
            inliers = answer.inliers,
            keyframes_tried = answer.keyframes_tried,
            total_ms = answer.times.total_ms,
            "localize"
        );
        Ok(answer)
    }

    fn localize_blocking(&self, input: LocalizeInput) -> Result<LocalizeAnswer, ServiceError> {
        let t_lookup = Instant::now();
        let fix = input.fix;
        let fix_sigma = fix.accuracy_m.unwrap_or(self.settings.default_accuracy_m);
        let radius = fix_sigma + self.settings.search_margin_m;
        // A fresh prior (a stream's last localised position, carried forward
        // by its velocity) is fused with the fix, each weighted by 1/σ²:
        // keyframes around the prediction are searched too, and all are
        // ranked by their distance to the fused position.
        let prior = input.prior.and_then(|p| p.predict(input.timestamp_ns));
        let mut areas = vec![(fix.lat, fix.lon, radius)];
        let mut rank = Enu { lat0: fix.lat, lon0: fix.lon };
        if let Some((lat, lon, sigma)) = prior {
            areas.push((lat, lon, 3.0 * sigma + self.settings.search_margin_m));
            let w = fix_sigma.powi(2) / (fix_sigma.powi(2) + sigma.powi(2)); // weight of the prediction
            let (e, n) = Enu { lat0: fix.lat, lon0: fix.lon }.to_enu(lat, lon);
            let (lat0, lon0) = rank.to_geodetic(w * e, w * n);
            rank = Enu { lat0, lon0 };
        }
        let mut near: Vec<(f64, TileKey, Arc<Vec<CachedKeyframe>>, usize)> = Vec::new();
        for (lat, lon, r) in areas {
            let centre = Enu { lat0: lat, lon0: lon };
            for tile in TileKey::within(lat, lon, r) {
                let kfs = self.cached_tile(tile)?;
                for (i, k) in kfs.iter().enumerate() {
                    let (e, n) = centre.to_enu(k.stored.lat, k.stored.lon);
                    let seen = near.iter().any(|(_, t, _, j)| *t == tile && *j == i);
                    if e.hypot(n) <= r && !seen {
                        let (e, n) = rank.to_enu(k.stored.lat, k.stored.lon);
                        near.push((e.hypot(n), tile, Arc::clone(&kfs), i));
                    }
                }
            }
        }
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        near.truncate(self.settings.max_keyframes_tried);
        let mut answer = LocalizeAnswer {
            request_id: input.request_id,
            timestamp_ns: input.timestamp_ns,
            times: Times { decode_ms: input.decode_ms, lookup_ms: ms(t_lookup), ..Times::default() },
            used_prior: prior.is_some(),
            ..LocalizeAnswer::default()
        };
        if near.is_empty() {
            answer.reason = Some(format!("no map keyframe within {radius:.0} m of the fix"));
            return Ok(answer);
        }
        let t_reg = Instant::now();
        let query = PreparedSet::new(&input.objects);
        let mut best: Option<(objloc_core::registration::Registration, TileKey, &CachedKeyframe)> = None;
        for (_, tile, kfs, i) in &near {
            let kf = &kfs[*i];
            answer.keyframes_tried += 1;
            let reg = register(&query, &kf.prepared, self.matcher.as_ref(), &self.params);
            let better = best
                .as_ref()
                .is_none_or(|(b, _, _)| reg.is_localised() || (!b.is_localised() && reg.inliers > b.inliers));
            let done = reg.is_localised();
            if better {
                best = Some((reg, *tile, kf));
            }
            if done {
                break;
            }
        }
        answer.times.register_ms = ms(t_reg);
        let (reg, tile, kf) = best.expect("at least one keyframe tried");
        answer.inliers = reg.inliers as u32;
        answer.rmse_m = reg.rmse_m;
        answer.confidence = reg.confidence;
        answer.keyframe = Some(kf.stored.id);
        answer.tile = Some(tile);
        match (&reg.not_localised, reg.t_map_from_query) {
            (None, Some(t_kf_from_vehicle)) => {
                let t_tile_from_vehicle = kf.stored.t_tile_from_keyframe * t_kf_from_vehicle;
                let p = t_tile_from_vehicle.translation.vector;
                let (lat, lon) = tile.enu().to_geodetic(p.x, p.y);
                answer.localised = true;
                answer.t_keyframe_from_vehicle = Some(t_kf_from_vehicle);
                answer.t_tile_from_vehicle = Some(t_tile_from_vehicle);
                answer.lat = lat;
                answer.lon = lon;
                answer.heading_deg = heading_deg(&t_tile_from_vehicle);
                answer.covariance =
                    reg.covariance.map(|c| rotate_covariance(&c, &kf.stored.t_tile_from_keyframe.rotation));
            }
            (reason, _) => {
                answer.reason = Some(reason.as_ref().map_or("no pose".to_string(), |r| r.to_string()));
            }
        }
        Ok(answer)
    }

    fn cached_tile(&self, tile: TileKey) -> Result<Arc<Vec<CachedKeyframe>>, ServiceError> {
        if let Some(t) = self.cache.lock().expect("cache lock").tiles.get(&tile) {
            metrics::counter!("objloc_cache_hits_total").increment(1);
            return Ok(Arc::clone(t));
        }
        metrics::counter!("objloc_cache_misses_total").increment(1);
        let mut kfs = Vec::new();
        for stored in self.store.tile(tile)? {
            let set = decode(&stored.objects).map_err(|e| {
                ServiceError::Store(crate::store::StoreError::Corrupt {
                    key: format!("{tile}/{}", stored.id),
                    detail: e.to_string(),
                })
            })?;
            kfs.push(CachedKeyframe { prepared: PreparedSet::new(&set), stored });
        }
        let kfs = Arc::new(kfs);
        // A std Mutex is right here: it is never held across an await.
        let mut cache = self.cache.lock().expect("cache lock");
        cache.keyframes += kfs.len();
        cache.tiles.insert(tile, Arc::clone(&kfs));
        cache.order.push_back(tile);
        while cache.keyframes > self.settings.cache_keyframes {
            let Some(old) = cache.order.pop_front() else { break };
            if let Some(t) = cache.tiles.remove(&old) {
                cache.keyframes -= t.len();
            }
        }
        Ok(kfs)
    }

    fn invalidate(&self, tile: TileKey) {
        let mut cache = self.cache.lock().expect("cache lock");
        if let Some(t) = cache.tiles.remove(&tile) {
            cache.keyframes -= t.len();
            cache.order.retain(|k| *k != tile);
        }
    }

    /// Stores keyframes (atomic, durable, idempotent).
    ///
    /// # Errors
    /// Any invalid keyframe (nothing is written then), or a store failure.
    pub async fn upload(
        self: &Arc<Self>,
        actor: &Actor,
        keyframes: Vec<KeyframeInput>,
    ) -> Result<UploadOutcome, ServiceError> {
        if keyframes.len() > self.settings.max_keyframes_per_upload {
            return Err(ServiceError::InvalidArgument(format!(
                "{} keyframes exceed the limit of {} per upload",
                keyframes.len(),
                self.settings.max_keyframes_per_upload
            )));
        }
        let mut records = Vec::with_capacity(keyframes.len());
        // One fingerprint per batch (the first keyframe that names one), agreeing with the map's.
        let first = keyframes.iter().position(|k| k.extraction_fingerprint.is_some());
        let batch_fingerprint = first.and_then(|i| keyframes[i].extraction_fingerprint);
        for (i, k) in keyframes.iter().enumerate() {
            if k.extraction_fingerprint.is_some_and(|f| Some(f) != batch_fingerprint) {
                return Err(ServiceError::ExtractionMismatch(format!(
                    "keyframe {} (#{i}) was extracted with other parameters than the rest of the upload",
                    k.id
                )));
            }
            // The rest agree with this one: one store read per upload.
            if first == Some(i) {
                self.check_fingerprint(batch_fingerprint, &format!("keyframe {} (#{i})", k.id))?;
            }
            let at = |m: String| ServiceError::InvalidArgument(format!("keyframe {} (#{i}): {m}", k.id));
            if !valid_lat_lon(k.lat, k.lon) || !k.height_m.is_finite() {
                return Err(at(format!("lat {} lon {} height {} is not a valid position", k.lat, k.lon, k.height_m)));
            }
            let [w, x, y, z] = k.q_wxyz;
            let norm = (w * w + x * x + y * y + z * z).sqrt();
            if !norm.is_finite() || (norm - 1.0).abs() > 1e-3 {
                return Err(at(format!("rotation quaternion has norm {norm}, not 1")));
            }
            let set = self.decode_objects(&k.objects).map_err(|e| at(e.to_string()))?;
            let tile = TileKey::of(k.lat, k.lon);
            let (e, n) = tile.enu().to_enu(k.lat, k.lon);
            let objects =
                encode(&set, Codec::Compact(CompactParams::default())).map_err(|e: CodecError| at(e.to_string()))?;
            let t_tile_from_keyframe = Pose::from_parts(
                Translation3::new(e, n, k.height_m),
                UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
            );
            records.push((tile, StoredKeyframe { id: k.id, lat: k.lat, lon: k.lon, t_tile_from_keyframe, objects }));
        }
        let store = Arc::clone(&self.store);
        let tiles: Vec<TileKey> = records.iter().map(|r| r.0).collect();
        let outcome = tokio::task::spawn_blocking(move || -> Result<_, ServiceError> {
            if store.meta("label_set_version")?.is_none() && !records.is_empty() {
                store.set_meta("label_set_version", &LABEL_SET_VERSION.to_le_bytes())?;
            }
            if let Some(f) = batch_fingerprint.filter(|_| !records.is_empty()) {
                if store.meta(FINGERPRINT_KEY)?.is_none() {
                    store.set_meta(FINGERPRINT_KEY, &f.to_le_bytes())?;
                }
            }
            Ok(store.put(&records)?)
        })
        .await
        .map_err(|e| ServiceError::Store(crate::store::StoreError::Engine(e.to_string())))??;
        for t in tiles {
            self.invalidate(t);
        }
        metrics::counter!("objloc_keyframes_stored_total").increment(u64::from(outcome.stored));
        self.audit(
            actor,
            "upload",
            serde_json::json!({"keyframes": keyframes.len(), "stored": outcome.stored, "unchanged": outcome.unchanged}),
        );
        Ok(UploadOutcome {
            stored: outcome.stored,
            unchanged: outcome.unchanged,
            acknowledged: keyframes.iter().map(|k| k.id).collect(),
        })
    }

    /// Appends one JSON line to `<data_dir>/audit.log` (append-only; a failure
    /// to write it is logged, never hidden).
    fn audit(&self, actor: &Actor, op: &str, detail: serde_json::Value) {
        use std::io::Write as _;
        let ts = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64());
        let line = serde_json::json!({"ts": ts, "actor": actor.0, "op": op, "detail": detail});
        let path = self.settings.data_dir.join("audit.log");
        let written =
            std::fs::OpenOptions::new().create(true).append(true).open(&path).and_then(|mut f| writeln!(f, "{line}"));
        if let Err(e) = written {
            tracing::error!(path = %path.display(), error = %e, "cannot append to the audit log");
        }
        tracing::info!(actor = %actor.0, op, %detail, "audit");
    }

    /// Totals per tile.
    ///
    /// # Errors
    /// Store failure.
    pub fn tiles(&self) -> Result<Vec<TileStats>, ServiceError> {
        Ok(self.store.tiles()?)
    }

    /// One tile's keyframes.
    ///
    /// # Errors
    /// Unknown tile or store failure.
    pub fn tile(&self, key: TileKey) -> Result<(TileStats, Vec<StoredKeyframe>), ServiceError> {
        let kfs = self.store.tile(key)?;
        if kfs.is_empty() {
            return Err(ServiceError::NotFound(format!("tile {key}")));
        }
        let bytes = kfs.iter().map(|k| crate::store::encode_record(k).len() as u64).sum();
        Ok((TileStats { key, keyframes: kfs.len() as u32, bytes }, kfs))
    }

    /// Deletes a tile.
    ///
    /// # Errors
    /// Unknown tile or store failure.
    pub fn delete_tile(&self, actor: &Actor, key: TileKey) -> Result<u32, ServiceError> {
        let n = self.store.delete_tile(key)?;
        self.invalidate(key);
        self.audit(actor, "delete_tile", serde_json::json!({"tile": key.to_string(), "deleted": n}));
        if n == 0 {
            return Err(ServiceError::NotFound(format!("tile {key}")));
        }
        Ok(n)
    }

    /// Map totals.
    ///
    /// # Errors
    /// Store failure.
    pub fn stats(&self) -> Result<Stats, ServiceError> {
        let tiles = self.store.tiles()?;
        let s = Stats {
            tiles: tiles.len() as u64,
            keyframes: tiles.iter().map(|t| u64::from(t.keyframes)).sum(),
            bytes: tiles.iter().map(|t| t.bytes).sum(),
            label_set_version: self.map_label_set()?.unwrap_or(0),
            extraction_fingerprint: self.map_fingerprint()?,
        };
        metrics::gauge!("objloc_store_keyframes").set(s.keyframes as f64);
        metrics::gauge!("objloc_store_bytes").set(s.bytes as f64);
        Ok(s)
    }
}

/// Expresses a keyframe-frame covariance (translation, rotation blocks) in the tile frame.
fn rotate_covariance(c: &Matrix6<f64>, r_tile_from_keyframe: &UnitQuaternion<f64>) -> Matrix6<f64> {
    let r: Matrix3<f64> = *r_tile_from_keyframe.to_rotation_matrix().matrix();
    let mut big = Matrix6::zeros();
    big.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    big.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    big * c * big.transpose()
}
