//! Drives in a landmark map: the unit of fusion.
//!
//! A named drive's keyframes are **staged** as they arrive — in any number
//! of requests, in any order, resumed, on any node of a cluster — and fused
//! as **one pass when the drive ends**: when an upload names it in
//! `close_drives` (what `objloc upload` does after its last batch), or after
//! `drive_quiet_s` without a keyframe of it (a vehicle that streams its
//! keyframes and goes quiet). The pass sorts the keyframes by id, so the
//! served map is the same whatever the batching was. Until the drive ends,
//! localisation sees the map without it (staged keyframes are not
//! served). Keyframes that arrive after their drive ended stage it again and
//! are fused, at its next end, as a further pass of it.
//!
//! Every keyframe is identified by (drive, id) first (`store::identify`): the
//! same content is `unchanged`, other content a conflict that writes nothing.

use std::collections::BTreeMap;

use objloc_core::geo::TileKey;
use objloc_core::landmark::FusionReport;

use super::upload::Written;
use super::{unix_ms, Service};
use crate::error::ServiceError;
use crate::store::{self, conflict, content_hash, encode_record, identify, identity, Identified, StoredKeyframe};

/// Meta key of the open-drive count (u32 LE).
const OPEN_DRIVES_KEY: &str = "open_drives";

/// A drive fused at its end.
#[derive(Debug, Clone, Copy)]
pub(super) struct Closed {
    /// Keyframes fused.
    pub keyframes: u32,
    /// What the pass did.
    pub report: FusionReport,
}

/// Open drives and what they hold, for the stats.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, utoipa::ToSchema)]
pub struct DriveTotals {
    /// Named drives with staged keyframes.
    pub open: u32,
    /// Keyframes staged in them.
    pub staged: u64,
    /// Named drives the map knows.
    pub known: u32,
}

impl Service {
    /// Identifies an upload's keyframes against the map and writes what is
    /// new: a named drive's keyframes staged (its record updated), the
    /// unnamed drive's fused now as one pass. Blocking, inside the upload's
    /// write section.
    ///
    /// # Errors
    /// A conflict, an open-drive or per-drive bound (nothing written), store failure.
    pub(super) fn stage_blocking(
        &self,
        records: Vec<(TileKey, StoredKeyframe)>,
    ) -> Result<(Written, Option<FusionReport>), ServiceError> {
        let store = self.store.as_ref();
        let mut w = Written::default();
        let mut conflicts = Vec::new();
        let mut unnamed = Vec::new();
        let mut by_drive: BTreeMap<String, Vec<(StoredKeyframe, Vec<u8>)>> = BTreeMap::new();
        for (tile, k) in records {
            if !k.drive.is_empty() && !w.drives.contains(&k.drive) {
                w.drives.push(k.drive.clone());
            }
            let value = encode_record(&k);
            match identify(store, &k, &value)? {
                Identified::Unchanged => w.unchanged += 1,
                Identified::Conflict(held) => conflicts.push((k, held)),
                Identified::New if k.drive.is_empty() => unnamed.push((tile, k, content_hash(&value))),
                Identified::New => by_drive.entry(k.drive.clone()).or_default().push((k, value)),
            }
        }
        if !conflicts.is_empty() {
            let named: Vec<(&StoredKeyframe, String)> = conflicts.iter().map(|(k, h)| (k, h.clone())).collect();
            return Err(conflict(&named).into());
        }
        let mut open = self.open_drives()? as usize;
        let opened_before = open;
        let now = unix_ms();
        let mut writes = Vec::new();
        for (name, ks) in &by_drive {
            let mut rec = store::drive(store, name)?.unwrap_or_default();
            if !rec.open() {
                if open >= self.settings.max_open_drives {
                    return Err(ServiceError::DriveLimit(format!(
                        "{open} drives are open (max_open_drives): end one (close_drives) or wait drive_quiet_s \
                         ({} s) before opening drive {name:?}; nothing was written",
                        self.settings.drive_quiet_s
                    )));
                }
                open += 1;
            }
            let staged = rec.staged as usize + ks.len();
            if staged > self.settings.max_keyframes_per_drive {
                return Err(ServiceError::DriveLimit(format!(
                    "drive {name:?} would stage {staged} keyframes, more than max_keyframes_per_drive ({}): end it \
                     (close_drives) and go on under another name; nothing was written",
                    self.settings.max_keyframes_per_drive
                )));
            }
            for (k, value) in ks {
                writes.push(store::Write::put(store::Tree::Staged, &identity(&k.drive, k.id), value));
            }
            rec.staged = staged as u32;
            rec.last_write_ms = now;
            writes.push(store::Write::put(store::Tree::Drives, name.as_bytes(), &rec.encode()));
            w.stored += ks.len() as u32;
        }
        if open != opened_before {
            self.store.set_meta(OPEN_DRIVES_KEY, &(open as u32).to_le_bytes())?;
        }
        store.put_records(writes)?;
        let mut report = None;
        if !unnamed.is_empty() {
            let n = unnamed.len() as u32;
            report = Some(self.fuse_blocking(unnamed, None)?);
            w.stored += n;
            w.fused += n;
        }
        Ok((w, report))
    }

    /// Ends drive `name`: fuses its staged keyframes as one pass, in a write
    /// section of its own. With `only_if_quiet`, only when its last keyframe
    /// is `drive_quiet_s` old (re-read inside the section: another node may
    /// have ended it, or a keyframe arrived). `None`: nothing was staged.
    ///
    /// # Errors
    /// No such drive (when not `only_if_quiet`); store or fusion failure.
    pub(super) fn close_drive_blocking(&self, name: &str, only_if_quiet: bool) -> Result<Option<Closed>, ServiceError> {
        self.in_section(|| {
            let store = self.store.as_ref();
            let Some(mut rec) = store::drive(store, name)? else {
                if only_if_quiet {
                    return Ok(None);
                }
                return Err(ServiceError::NotFound(format!("no drive {name:?} on this map: nothing to close")));
            };
            let quiet_ms = self.settings.drive_quiet_s.saturating_mul(1000);
            if !rec.open() || (only_if_quiet && unix_ms().saturating_sub(rec.last_write_ms) < quiet_ms) {
                return Ok(None);
            }
            let staged = store::staged(store, name)?;
            let keyframes = staged.len() as u32;
            let open = self.open_drives()?.saturating_sub(1);
            self.store.set_meta(OPEN_DRIVES_KEY, &open.to_le_bytes())?;
            rec.fused = rec.fused.saturating_add(keyframes);
            rec.passes = rec.passes.saturating_add(1);
            rec.staged = 0;
            let report = self.fuse_blocking(staged, Some((name.to_string(), rec)))?;
            tracing::info!(drive = name, keyframes, pass = rec.passes, ?report, "drive ended: fused");
            metrics::counter!("objloc_drives_fused_total").increment(1);
            Ok(Some(Closed { keyframes, report }))
        })
    }

    /// Ends every drive quiet for `drive_quiet_s` (the server calls it
    /// periodically). Blocking.
    ///
    /// # Errors
    /// Store or fusion failure (the drive stays open and is tried again).
    pub fn close_quiet_drives_blocking(&self) -> Result<u32, ServiceError> {
        let quiet_ms = self.settings.drive_quiet_s.saturating_mul(1000);
        let now = unix_ms();
        let mut ended = 0;
        for (name, rec) in store::drives(self.store.as_ref())? {
            if rec.open() && now.saturating_sub(rec.last_write_ms) >= quiet_ms {
                ended += u32::from(self.close_drive_blocking(&name, true)?.is_some());
            }
        }
        Ok(ended)
    }

    /// Ends quiet drives every quarter of `drive_quiet_s` (1 to 60 s), until
    /// dropped: the server runs it beside its transports (a landmark map).
    pub async fn end_quiet_drives(self: std::sync::Arc<Self>) {
        let period = std::time::Duration::from_secs((self.settings.drive_quiet_s / 4).clamp(1, 60));
        loop {
            tokio::time::sleep(period).await;
            let this = std::sync::Arc::clone(&self);
            match tokio::task::spawn_blocking(move || this.close_quiet_drives_blocking()).await {
                Ok(Ok(n)) if n > 0 => tracing::info!(drives = n, "ended quiet drives"),
                Ok(Err(e)) => tracing::warn!(error = %e, "ending quiet drives failed; tried again next round"),
                _ => {}
            }
        }
    }

    /// Named drives open now: a count kept with the drive records (each
    /// upload reads it instead of every drive the map ever had).
    fn open_drives(&self) -> Result<u32, ServiceError> {
        Ok(self.store.meta(OPEN_DRIVES_KEY)?.and_then(|v| v.try_into().ok()).map_or(0, u32::from_le_bytes))
    }

    /// Keyframes still staged in `drives` (the drives an upload touched).
    pub(super) fn staged_in(&self, drives: &[String]) -> Result<u32, ServiceError> {
        let mut n = 0u32;
        for name in drives {
            n = n.saturating_add(store::drive(self.store.as_ref(), name)?.map_or(0, |r| r.staged));
        }
        Ok(n)
    }

    /// The map's drives: open, staged, known.
    ///
    /// # Errors
    /// Store failure.
    pub fn drive_totals(&self) -> Result<DriveTotals, ServiceError> {
        let mut t = DriveTotals::default();
        for (_, r) in store::drives(self.store.as_ref())? {
            t.known += 1;
            if r.open() {
                t.open += 1;
                t.staged += u64::from(r.staged);
            }
        }
        Ok(t)
    }
}
