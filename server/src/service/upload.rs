//! Upload: keyframes checked as they arrive (all of them, before anything
//! is written; a gRPC stream is refused at its first bad keyframe),
//! re-encoded with the compact codec, written in one durable batch (a
//! keyframe map) or fused into the landmarks (a landmark map, `fuse.rs`),
//! their tiles' cache entries dropped, the write audited.

use std::sync::Arc;

use nalgebra::{Quaternion, Translation3, UnitQuaternion};
use objloc_core::codec::{encode, Codec, CompactParams};
use objloc_core::geo::{valid_lat_lon, TileKey, MAX_ABS_HEIGHT_M};
use objloc_core::{Pose, LABEL_SET_VERSION};

use super::answer::UploadOutcome;
use super::auth::{Actor, Caller};
use super::request::{KeyframeRequest, MAX_KEYFRAME_ID};
use super::{blocking, unix_ms, validate, Service, FINGERPRINT_KEY, LABEL_SET_KEY};
use crate::error::ServiceError;
use crate::settings::MapKind;
use crate::store::{StoredKeyframe, MAP_ID_KEY};
use objloc_core::coverage;
use objloc_core::landmark::FusionReport;

/// Largest |quaternion norm − 1| accepted: a rotation, rounded, not a scale.
const QUATERNION_NORM_TOL: f64 = 1e-3;

impl Service {
    /// Checks an upload's write token. Transports call it **before** they
    /// read the upload's body or stream, so a caller without a token cannot
    /// make the server buffer an upload at all.
    ///
    /// # Errors
    /// A missing or wrong token (see `auth.rs`).
    pub fn authorize_upload(&self, caller: &Caller) -> Result<Actor, ServiceError> {
        self.auth.write(caller)
    }

    /// Stores keyframes (atomic, durable, idempotent) on behalf of `actor`:
    /// a caller [`Service::authorize_upload`] accepted, or an internal actor
    /// (the demo loader), then ends the drives `close_drives` names (a
    /// whole drive uploaded at once names its own: [`drives_of`]).
    ///
    /// # Errors
    /// As [`Service::upload_checked`], and every check of [`UploadCheck::push`].
    pub async fn upload_as(
        self: &Arc<Self>,
        actor: &Actor,
        keyframes: Vec<KeyframeRequest>,
        close_drives: Vec<String>,
    ) -> Result<UploadOutcome, ServiceError> {
        let mut check = self.upload_check()?;
        for k in keyframes {
            check.push(self, k)?;
        }
        check.close_drives(close_drives)?;
        self.upload_checked(actor, check).await
    }

    /// Aborts a named drive of a landmark map: its staged keyframes are
    /// dropped, not fused (an operator's token; audited). Returns how many.
    ///
    /// # Errors
    /// A missing or wrong token; no open drive of that name (a keyframe map
    /// has none); store failure.
    pub async fn abort_drive(self: &Arc<Self>, caller: &Caller, name: String) -> Result<u32, ServiceError> {
        let actor = self.auth.write(caller)?;
        if self.map_kind != MapKind::Landmarks {
            return Err(ServiceError::NotFound(format!(
                "no open drive {name:?}: a keyframe map stores each upload as it comes, it has no drives to abort"
            )));
        }
        let this = Arc::clone(self);
        let drive = name.clone();
        let dropped = blocking("abort drive", move || this.abort_drive_blocking(&drive)).await?;
        self.audit.record(&actor, "abort_drive", serde_json::json!({"drive": name, "dropped": dropped}));
        Ok(dropped)
    }

    /// A new upload to check as it arrives.
    ///
    /// # Errors
    /// Store failure (reading the map's label set).
    pub fn upload_check(&self) -> Result<UploadCheck, ServiceError> {
        Ok(UploadCheck {
            limits: self.set_limits()?,
            max_keyframes: self.settings.max_keyframes_per_upload,
            max_bytes: self.settings.max_upload_bytes,
            bytes: 0,
            records: Vec::new(),
            first_at: std::collections::HashMap::new(),
            fingerprint: None,
            close_drives: Vec::new(),
        })
    }

    /// Writes an upload every keyframe of which passed its checks: in a
    /// keyframe map, the keyframes; in a landmark map, a named drive's
    /// keyframes are staged until the drive ends (`drives.rs`), the unnamed
    /// drive's fused now, and the drives the upload closes fused after.
    /// Nothing is written when a keyframe's identity is held with other
    /// content.
    ///
    /// # Errors
    /// A conflict, a drive bound, store or fusion failure.
    pub async fn upload_checked(
        self: &Arc<Self>,
        actor: &Actor,
        check: UploadCheck,
    ) -> Result<UploadOutcome, ServiceError> {
        let UploadCheck { records, fingerprint, close_drives, .. } = check;
        let owner = actor.owner();
        let acknowledged: Vec<u64> = records.iter().map(|r| r.1.id).collect();
        let this = Arc::clone(self);
        let tiles: Vec<TileKey> = records.iter().map(|r| r.0).collect();
        let (outcome, fusion) = blocking("upload", move || {
            // A request that fails writes nothing: every drive it ends is
            // known (on the map, or opened by this upload) before anything is
            // staged or fused.
            if this.map_kind == MapKind::Landmarks {
                for name in &close_drives {
                    let uploading = records.iter().any(|(_, k)| &k.drive == name);
                    if !uploading && crate::store::drive(this.store.as_ref(), name)?.is_none() {
                        return Err(ServiceError::NotFound(format!(
                            "no drive {name:?} on this map: nothing to close (nothing of this upload was written)"
                        )));
                    }
                }
            }
            let (mut outcome, mut fusion) = this.in_section(|| {
                if !records.is_empty() {
                    this.first_write_meta(fingerprint)?;
                }
                match this.map_kind {
                    MapKind::Keyframes => {
                        let batch: Vec<(u64, f64, f64)> = records.iter().map(|(_, k)| (k.id, k.lat, k.lon)).collect();
                        let before = this.positions_before(&batch)?;
                        let written: Vec<TileKey> = records.iter().map(|r| r.0).collect();
                        let outcome = this.store.put(&records)?;
                        if outcome.stored > 0 {
                            this.served_changed(&before, &batch, &written)?;
                        }
                        Ok((
                            Written { stored: outcome.stored, unchanged: outcome.unchanged, ..Written::default() },
                            None,
                        ))
                    }
                    MapKind::Landmarks => this.stage_blocking(records, owner),
                }
            })?;
            if this.map_kind == MapKind::Landmarks {
                // Each drive the upload ends, in a section of its own (a
                // fusion reads what the last one wrote).
                for name in &close_drives {
                    if let Some(closed) = this.close_drive_blocking(name, false)? {
                        outcome.fused += closed.keyframes;
                        fusion = Some(fusion.map_or(closed.report, |f: FusionReport| f.plus(&closed.report)));
                    }
                }
                outcome.staged = this.staged_in(&outcome.drives)?;
            }
            Ok((outcome, fusion))
        })
        .await?;
        if let Some(r) = &fusion {
            tracing::info!(?r, "fused into the landmark map");
            metrics::counter!("objloc_landmarks_added_total").increment(r.added as u64);
            metrics::counter!("objloc_landmarks_removed_total").increment(r.removed as u64);
        }
        // Again after the commit: a localisation may have cached a tile
        // between the plan and the commit.
        self.tiles_changed(&tiles);
        metrics::counter!("objloc_keyframes_stored_total").increment(u64::from(outcome.stored));
        self.audit.record(
            actor,
            "upload",
            serde_json::json!({"keyframes": acknowledged.len(), "stored": outcome.stored, "unchanged": outcome.unchanged, "fused": outcome.fused, "drives": outcome.drives, "fusion": fusion}),
        );
        let map_sequence = self.store.replication().map(|r| r.applied_sequence);
        Ok(UploadOutcome {
            stored: outcome.stored,
            unchanged: outcome.unchanged,
            acknowledged,
            map_sequence,
            fused: outcome.fused,
            staged: outcome.staged,
            map_id: self.map_id()?,
        })
    }

    /// What the first write to a map records: its label set, extraction
    /// fingerprint and identity, each once.
    fn first_write_meta(&self, fingerprint: Option<u64>) -> Result<(), ServiceError> {
        if self.store.meta(LABEL_SET_KEY)?.is_none() {
            self.store.set_meta(LABEL_SET_KEY, &LABEL_SET_VERSION.to_le_bytes())?;
        }
        if let Some(f) = fingerprint {
            if self.store.meta(FINGERPRINT_KEY)?.is_none() {
                self.store.set_meta(FINGERPRINT_KEY, &f.to_le_bytes())?;
            }
        }
        if self.store.meta(MAP_ID_KEY)?.is_none() {
            self.store.set_meta(MAP_ID_KEY, new_map_id().as_bytes())?;
        }
        Ok(())
    }

    /// The map's identity (empty until its first write).
    ///
    /// # Errors
    /// Store failure.
    pub fn map_id(&self) -> Result<String, ServiceError> {
        Ok(self.store.meta(MAP_ID_KEY)?.map(|v| String::from_utf8_lossy(&v).into_owned()).unwrap_or_default())
    }

    /// The positions mapped before near a batch (lat, lon of its keyframes):
    /// those within `SAME_ROAD_M` of it are all the mapped length needs, read
    /// from the tiles there (an upload costs what it touches, not the map).
    pub(super) fn positions_before(&self, batch: &[(u64, f64, f64)]) -> Result<Vec<(f64, f64)>, ServiceError> {
        let tiles: std::collections::BTreeSet<TileKey> =
            batch.iter().flat_map(|&(_, lat, lon)| TileKey::within(lat, lon, coverage::SAME_ROAD_M)).collect();
        Ok(crate::store::positions_near(self.store.as_ref(), &tiles)?)
    }

    /// After a write that changed what is served: the mapped length, the
    /// map version, the tiles' last update, the caches.
    pub(super) fn served_changed(
        &self,
        before: &[(f64, f64)],
        batch: &[(u64, f64, f64)],
        written: &[TileKey],
    ) -> Result<(), ServiceError> {
        self.add_mapped(&coverage::added_by_tile(before, batch))?;
        let version = self.bump_map_version()?;
        self.mark_updated(written, version)?;
        self.tiles_changed(written);
        Ok(())
    }
}

/// The named drives of keyframes, each once, in order.
pub fn drives_of(keyframes: &[KeyframeRequest]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for k in keyframes {
        if !k.drive.is_empty() && !out.contains(&k.drive) {
            out.push(k.drive.clone());
        }
    }
    out
}

/// A random map identity: 128 bits, hex (std's hasher keys are seeded
/// from the OS's randomness).
fn new_map_id() -> String {
    use std::hash::{BuildHasher, Hasher};
    let half = || {
        let mut h = std::collections::hash_map::RandomState::new().build_hasher();
        h.write_u64(unix_ms());
        h.finish()
    };
    format!("{:016x}{:016x}", half(), half())
}

/// What an upload's write did, before its answer is made.
#[derive(Debug, Default)]
pub(super) struct Written {
    pub stored: u32,
    pub unchanged: u32,
    pub fused: u32,
    pub staged: u32,
    /// The named drives the upload's keyframes belong to (new or unchanged).
    pub drives: Vec<String>,
}

/// An upload checked as it arrives: each keyframe is checked and made into
/// its store record as it comes (a gRPC stream message by message), and the
/// upload is refused at the first bad keyframe or bound — before the rest
/// is read, so a rejected upload is never buffered whole. What it holds is
/// bounded: `max_keyframes_per_upload` records of at most
/// `max_upload_bytes` of objects in all.
pub struct UploadCheck {
    limits: validate::SetLimits,
    max_keyframes: usize,
    max_bytes: usize,
    bytes: usize,
    records: Vec<(TileKey, StoredKeyframe)>,
    first_at: std::collections::HashMap<(String, u64), usize>,
    fingerprint: Option<u64>,
    close_drives: Vec<String>,
}

impl UploadCheck {
    /// Checks the next keyframe and keeps its record.
    ///
    /// # Errors
    /// More keyframes or bytes than an upload may have; an id given twice
    /// (an id names one keyframe); an extraction fingerprint other than the
    /// upload's first or the map's; an invalid keyframe (named by id and
    /// index).
    pub fn push(&mut self, service: &Service, k: KeyframeRequest) -> Result<(), ServiceError> {
        let i = self.records.len();
        if i >= self.max_keyframes {
            return Err(ServiceError::InvalidArgument(format!(
                "more than {} keyframes in one upload (the limit per upload)",
                self.max_keyframes
            )));
        }
        if let Some(j) = self.first_at.insert((k.drive.clone(), k.id), i) {
            return Err(ServiceError::InvalidArgument(format!(
                "keyframe {} of drive {:?} appears twice in the upload (#{j} and #{i})",
                k.id, k.drive
            )));
        }
        if let Some(f) = k.extraction_fingerprint {
            match self.fingerprint {
                // The first that names one: the map's must agree (one store read per upload).
                None => {
                    service.check_fingerprint(Some(f), &format!("keyframe {} (#{i})", k.id))?;
                    self.fingerprint = Some(f);
                }
                Some(batch) if batch != f => {
                    return Err(ServiceError::ExtractionMismatch(format!(
                        "keyframe {} (#{i}) was extracted with other parameters than the rest of the upload",
                        k.id
                    )));
                }
                Some(_) => {}
            }
        }
        let r = record(i, &k, &self.limits)?;
        self.bytes += r.1.objects.len();
        if self.bytes > self.max_bytes {
            return Err(ServiceError::TooLarge { size: self.bytes, limit: self.max_bytes });
        }
        self.records.push(r);
        Ok(())
    }

    /// Names drives the upload ends (fused once its keyframes are written).
    ///
    /// # Errors
    /// A bad or unnamed drive name; more names than an upload may have keyframes.
    pub fn close_drives(&mut self, names: Vec<String>) -> Result<(), ServiceError> {
        for name in names {
            validate::drive_name(&name)?;
            if name.is_empty() {
                return Err(ServiceError::InvalidArgument(
                    "close_drives names the unnamed drive: it is fused with each upload".into(),
                ));
            }
            if self.close_drives.len() >= self.max_keyframes {
                return Err(ServiceError::InvalidArgument("more drives to close than an upload may name".into()));
            }
            if !self.close_drives.contains(&name) {
                self.close_drives.push(name);
            }
        }
        Ok(())
    }

    /// Keyframes checked so far.
    pub fn len(&self) -> usize {
        self.records.len()
    }

    /// Whether none has been checked.
    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }
}

/// Checks keyframe `i` and makes its store record.
fn record(
    i: usize,
    k: &KeyframeRequest,
    limits: &validate::SetLimits,
) -> Result<(TileKey, StoredKeyframe), ServiceError> {
    let at = |m: String| ServiceError::InvalidArgument(format!("keyframe {} (#{i}): {m}", k.id));
    validate::drive_name(&k.drive).map_err(|e| at(e.to_string()))?;
    if k.id > MAX_KEYFRAME_ID {
        return Err(at(format!("id is beyond {MAX_KEYFRAME_ID} (2⁶³ − 1, the API's int64 range)")));
    }
    if !valid_lat_lon(k.lat, k.lon) || !k.height_m.is_finite() {
        return Err(at(format!("lat {} lon {} height {} is not a valid position", k.lat, k.lon, k.height_m)));
    }
    if k.height_m.abs() > MAX_ABS_HEIGHT_M {
        return Err(at(format!("height {} m is beyond ±{MAX_ABS_HEIGHT_M} m of the ellipsoid", k.height_m)));
    }
    let [w, x, y, z] = k.q_wxyz;
    let norm = (w * w + x * x + y * y + z * z).sqrt();
    if !norm.is_finite() || (norm - 1.0).abs() > QUATERNION_NORM_TOL {
        return Err(at(format!("rotation quaternion has norm {norm}, not 1")));
    }
    let set = validate::object_set(&k.objects, limits).map_err(|e| match e {
        ServiceError::InvalidArgument(m) => at(m),
        other => other,
    })?;
    if set.is_empty() {
        return Err(at("has no objects: a keyframe without objects cannot be matched".into()));
    }
    let tile = TileKey::of(k.lat, k.lon);
    let (e, n) = tile.enu().to_enu(k.lat, k.lon);
    let objects = encode(&set, Codec::Compact(CompactParams::default())).map_err(|e| at(e.to_string()))?;
    let t_tile_from_keyframe = Pose::from_parts(
        Translation3::new(e, n, k.height_m),
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
    );
    Ok((
        tile,
        StoredKeyframe { drive: k.drive.clone(), id: k.id, lat: k.lat, lon: k.lon, t_tile_from_keyframe, objects },
    ))
}

#[cfg(test)]
mod tests {
    use super::super::request::{JsonObject, ObjectsPayload};
    use super::*;

    const LIMITS: validate::SetLimits =
        validate::SetLimits { max_bytes: 1 << 20, max_objects: 100, map_label_set: None };

    fn keyframe() -> KeyframeRequest {
        KeyframeRequest {
            drive: String::new(),
            id: 7,
            objects: ObjectsPayload::Json(vec![JsonObject { x: 1.0, y: 2.0, z: 0.5, class: 80 }]),
            lat: 49.011,
            lon: 8.4237,
            height_m: 113.0,
            q_wxyz: [1.0, 0.0, 0.0, 0.0],
            extraction_fingerprint: None,
        }
    }

    #[test]
    fn a_record_sits_in_its_tile_frame_with_compact_objects() {
        let (tile, r) = record(0, &keyframe(), &LIMITS).unwrap();
        assert_eq!(tile, TileKey::of(49.011, 8.4237));
        let (e, n) = tile.enu().to_enu(49.011, 8.4237);
        let t = r.t_tile_from_keyframe.translation.vector;
        assert!((t.x - e).abs() < 1e-9 && (t.y - n).abs() < 1e-9 && (t.z - 113.0).abs() < 1e-9);
        let (header, _) = objloc_core::codec::decode_header(&r.objects).unwrap();
        assert_eq!(header.count, 1);
    }

    #[test]
    fn bad_keyframes_are_named_by_id_and_index() {
        for (bad, what) in [
            (KeyframeRequest { lat: f64::NAN, ..keyframe() }, "not a valid position"),
            (KeyframeRequest { height_m: f64::INFINITY, ..keyframe() }, "not a valid position"),
            (KeyframeRequest { height_m: 1e300, ..keyframe() }, "beyond ±20000 m"),
            (KeyframeRequest { objects: ObjectsPayload::Json(Vec::new()), ..keyframe() }, "has no objects"),
            (KeyframeRequest { q_wxyz: [2.0, 0.0, 0.0, 0.0], ..keyframe() }, "norm 2"),
            (
                KeyframeRequest {
                    objects: ObjectsPayload::Json(vec![JsonObject { x: 0.0, y: 0.0, z: 0.0, class: 7 }]),
                    ..keyframe()
                },
                "objects[0]: class 7",
            ),
        ] {
            let e = record(3, &bad, &LIMITS).unwrap_err().to_string();
            assert!(e.contains("keyframe 7 (#3)") && e.contains(what), "{e}");
        }
        // One id range on every transport: the OpenAPI document's int64.
        let e = record(0, &KeyframeRequest { id: 1 << 63, ..keyframe() }, &LIMITS).unwrap_err().to_string();
        assert!(e.contains("beyond 9223372036854775807"), "{e}");
        assert!(record(0, &KeyframeRequest { id: MAX_KEYFRAME_ID, ..keyframe() }, &LIMITS).is_ok());
    }
}
