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

/// Meta key of an owner's open drives and staged keyframes (u32 · u64 LE).
fn owner_key(owner: u32) -> String {
    format!("drives_by/{owner:08x}")
}

/// What one owner's open drives hold.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct Held {
    open: u32,
    staged: u64,
}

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
        owner: u32,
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
        let mut held: BTreeMap<u32, Held> = BTreeMap::new();
        for (name, ks) in &by_drive {
            let mut rec = store::drive(store, name)?.unwrap_or_default();
            if !rec.open() {
                if open >= self.settings.max_open_drives {
                    return Err(ServiceError::DriveLimit(format!(
                        "{open} drives are open (max_open_drives): end one (close_drives), abort one, or wait \
                         drive_quiet_s ({} s) before opening drive {name:?}; nothing was written",
                        self.settings.drive_quiet_s
                    )));
                }
                open += 1;
                rec.owner = owner;
            }
            let mine = match held.entry(rec.owner) {
                std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
                std::collections::btree_map::Entry::Vacant(e) => e.insert(self.held_by(rec.owner)?),
            };
            if !rec.open() {
                if mine.open as usize >= self.settings.max_open_drives_per_token && rec.owner != 0 {
                    return Err(ServiceError::DriveLimit(format!(
                        "this token holds {} open drives (max_open_drives_per_token): end one (close_drives) or \
                         abort one before opening drive {name:?}; nothing was written",
                        mine.open
                    )));
                }
                mine.open += 1;
            }
            mine.staged += ks.len() as u64;
            if mine.staged > self.settings.max_staged_keyframes_per_token && rec.owner != 0 {
                return Err(ServiceError::DriveLimit(format!(
                    "the open drives of drive {name:?}'s token would stage {} keyframes, more than \
                     max_staged_keyframes_per_token ({}): end or abort some; nothing was written",
                    mine.staged, self.settings.max_staged_keyframes_per_token
                )));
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
        for (owner, h) in held {
            self.set_held_by(owner, h)?;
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
            self.no_longer_open(&rec)?;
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

    /// Aborts drive `name`: its staged keyframes are dropped, not fused
    /// (a drive opened by mistake, or junk), in a write section of its own;
    /// a drive never fused is forgotten, its name free again. Returns the
    /// keyframes dropped.
    ///
    /// # Errors
    /// No such drive, or one with nothing staged ([`ServiceError::NotFound`]);
    /// store failure.
    pub(super) fn abort_drive_blocking(&self, name: &str) -> Result<u32, ServiceError> {
        self.in_section(|| {
            let store = self.store.as_ref();
            let rec = store::drive(store, name)?.filter(store::DriveRecord::open).ok_or_else(|| {
                ServiceError::NotFound(format!("no open drive {name:?} on this map: nothing to abort"))
            })?;
            let staged = store::staged_keys(store, name)?;
            let dropped = staged.len() as u32;
            let mut writes: Vec<store::Write> =
                staged.iter().map(|k| store::Write::remove(store::Tree::Staged, k)).collect();
            self.no_longer_open(&rec)?;
            if rec.passes == 0 {
                writes.push(store::Write::remove(store::Tree::Drives, name.as_bytes()));
            } else {
                let kept = store::DriveRecord { staged: 0, ..rec };
                writes.push(store::Write::put(store::Tree::Drives, name.as_bytes(), &kept.encode()));
            }
            store.put_records(writes)?;
            tracing::info!(drive = name, dropped, "drive aborted: its staged keyframes dropped");
            metrics::counter!("objloc_drives_aborted_total").increment(1);
            Ok(dropped)
        })
    }

    /// An open drive ends (fused or aborted): the open counts, in all and
    /// its owner's, drop by it (inside the section that ends it).
    fn no_longer_open(&self, rec: &store::DriveRecord) -> Result<(), ServiceError> {
        let open = self.open_drives()?.saturating_sub(1);
        self.store.set_meta(OPEN_DRIVES_KEY, &open.to_le_bytes())?;
        let h = self.held_by(rec.owner)?;
        let left = Held { open: h.open.saturating_sub(1), staged: h.staged.saturating_sub(u64::from(rec.staged)) };
        self.set_held_by(rec.owner, left)
    }

    /// What `owner`'s open drives hold.
    fn held_by(&self, owner: u32) -> Result<Held, ServiceError> {
        Ok(self.store.meta(&owner_key(owner))?.filter(|v| v.len() == 12).map_or(Held::default(), |v| Held {
            open: u32::from_le_bytes(v[..4].try_into().expect("4 bytes")),
            staged: u64::from_le_bytes(v[4..].try_into().expect("8 bytes")),
        }))
    }

    fn set_held_by(&self, owner: u32, h: Held) -> Result<(), ServiceError> {
        let mut v = h.open.to_le_bytes().to_vec();
        v.extend_from_slice(&h.staged.to_le_bytes());
        Ok(self.store.set_meta(&owner_key(owner), &v)?)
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
