//! [`ClusterStore`]: the local sled copy for reads, the shared bucket for
//! writes. A write section takes the cluster's write lease, waits until
//! the copy has applied everything before the lease (so what the section
//! reads is the map as it is), plans its writes against the copy, and at
//! commit publishes them: first the whole section as one journal message
//! (in parts before it when it is too big for one: `journal.rs`) — the
//! commit point, which every node applies in one sled transaction —
//! then each record under its own key (what the bucket compacts to), then
//! removes the journal. A writer that dies between leaves the journal; the
//! next lease holder publishes its records again (they are values, so
//! twice is once) before writing its own.

use std::future::Future;
use std::sync::{Arc, Mutex, OnceLock, PoisonError};
use std::time::{Duration, Instant};

use async_nats::jetstream::stream::RawMessageErrorKind;
use async_nats::jetstream::{self, kv};
use objloc_core::geo::TileKey;

use super::journal::{self, Journal};
use super::keys::{self, JOURNAL};
use super::region::Region;
use super::{lease, OnApplied, Progress};
use crate::settings::Settings;
use crate::store::{
    LandmarkWrite, MapBytes, MapStore, PutOutcome, Record, Replication, SledStore, StoreError, StoredKeyframe,
    TileStats, Tree, Write,
};

/// A node's view of the shared map.
pub struct ClusterStore {
    pub(super) local: Arc<SledStore>,
    pub(super) client: async_nats::Client,
    js: jetstream::Context,
    pub(super) bucket: kv::Store,
    pub(super) progress: Arc<Progress>,
    runtime: tokio::runtime::Handle,
    node: String,
    hold: Duration,
    write_timeout: Duration,
    // The lease this node holds, inside a section.
    lease: Mutex<Option<lease::Held>>,
    pub(super) on_applied: OnceLock<OnApplied>,
    // The part of the map this node follows (`None`: all of it).
    pub(super) region: Option<Region>,
}

/// Publications awaiting their acknowledgement at once, at most. The
/// JetStream context lets 5 000 be in flight and then makes the next publish
/// wait for one to be acknowledged — which, with every acknowledgement
/// awaited after the last publish, never comes: a write of more records
/// than that hung until its timeout.
const ACK_WINDOW: usize = 1000;

/// The headers of a KV operation other than a put.
fn kv_operation(op: &'static str) -> async_nats::HeaderMap {
    let mut headers = async_nats::HeaderMap::new();
    headers.insert("KV-Operation", op);
    headers
}

fn unavailable(what: &str, e: impl std::fmt::Display) -> StoreError {
    StoreError::Unavailable(format!("map store unavailable: {what}: {e}"))
}

impl ClusterStore {
    pub(super) fn new(
        local: Arc<SledStore>,
        client: async_nats::Client,
        js: jetstream::Context,
        bucket: kv::Store,
        progress: Arc<Progress>,
        region: Option<Region>,
        settings: &Settings,
    ) -> ClusterStore {
        ClusterStore {
            local,
            client,
            js,
            bucket,
            progress,
            runtime: tokio::runtime::Handle::current(),
            node: settings.cluster_node_name(),
            hold: Duration::from_millis(settings.cluster_lease_ms),
            write_timeout: Duration::from_millis(settings.cluster_write_timeout_ms),
            lease: Mutex::new(None),
            on_applied: OnceLock::new(),
            region,
        }
    }

    /// Sets what runs after each applied batch (once).
    pub fn on_applied(&self, f: OnApplied) {
        let _ = self.on_applied.set(f);
    }

    /// Whether the NATS connection is up.
    pub fn connected(&self) -> bool {
        self.client.connection_state() == async_nats::connection::State::Connected
    }

    /// The stream's last sequence, asked now.
    ///
    /// # Errors
    /// NATS unreachable.
    pub async fn stream_last(&self) -> Result<u64, StoreError> {
        let info = self.bucket.stream.get_info().await.map_err(|e| unavailable("reading the stream", e))?;
        Ok(info.state.last_sequence)
    }

    /// Waits until the local copy has applied `sequence`.
    ///
    /// # Errors
    /// Not within `timeout`.
    pub async fn wait_applied(&self, sequence: u64, timeout: Duration) -> Result<(), StoreError> {
        let mut rx = self.progress.applied_tx.get().expect("set at open").subscribe();
        let reached = tokio::time::timeout(timeout, rx.wait_for(|&a| a >= sequence)).await.is_ok_and(|r| r.is_ok());
        if reached {
            return Ok(());
        }
        Err(StoreError::Unavailable(format!(
            "map store unavailable: this node's copy did not reach sequence {sequence} within {} ms (it is at {})",
            timeout.as_millis(),
            self.progress.applied()
        )))
    }

    /// Waits until the follower has delivered everything its consumer had
    /// (a regional node's catch-up).
    ///
    /// # Errors
    /// Not within `timeout`.
    pub async fn wait_current(&self, timeout: Duration) -> Result<(), StoreError> {
        let mut rx = self.progress.current_tx.get().expect("set at open").subscribe();
        if tokio::time::timeout(timeout, rx.wait_for(|&c| c)).await.is_ok_and(|r| r.is_ok()) {
            return Ok(());
        }
        Err(StoreError::Unavailable(format!(
            "map store unavailable: this node's copy of its region did not catch up within {} ms (at sequence {})",
            timeout.as_millis(),
            self.progress.applied()
        )))
    }

    /// Runs async work from the store's synchronous interface (called on
    /// the blocking pool or, for short writes, a runtime worker).
    fn block<T>(&self, f: impl Future<Output = T>) -> T {
        match tokio::runtime::Handle::try_current() {
            Ok(_) => tokio::task::block_in_place(|| self.runtime.block_on(f)),
            Err(_) => self.runtime.block_on(f),
        }
    }

    fn subject(&self, key: &str) -> String {
        format!("{}{key}", self.bucket.put_prefix.as_ref().unwrap_or(&self.bucket.prefix))
    }

    /// Publishes each write under its record key.
    async fn publish_records(&self, writes: &[Write]) -> Result<(), StoreError> {
        let messages = writes.iter().map(|w| {
            let key = keys::record(w.tree, &w.key);
            match &w.value {
                Some(v) => (key, None, v.clone().into()),
                None => (key, Some(kv_operation("DEL")), bytes::Bytes::new()),
            }
        });
        self.publish_windowed(messages.collect(), "a record").await.map(drop)
    }

    /// Purges bucket keys: their messages rolled up into one purge marker
    /// each (`migrate.rs`).
    ///
    /// # Errors
    /// NATS failed.
    pub(super) async fn purge_names(&self, names: &[String]) -> Result<(), StoreError> {
        let messages = names.iter().map(|name| {
            let mut headers = kv_operation("PURGE");
            headers.insert("Nats-Rollup", "sub");
            (name.clone(), Some(headers), bytes::Bytes::new())
        });
        self.publish_windowed(messages.collect(), "a purge").await.map(drop)
    }

    /// Publishes (bucket key, headers, payload) messages, pipelined: a window
    /// of [`ACK_WINDOW`] sent, then its acknowledgements awaited. Inside a
    /// write section each is fenced with the lease (`lease.rs`): refused by
    /// JetStream once another node has taken it over. Returns their stream
    /// sequences.
    async fn publish_windowed(
        &self,
        messages: Vec<(String, Option<async_nats::HeaderMap>, bytes::Bytes)>,
        what: &str,
    ) -> Result<Vec<u64>, StoreError> {
        let fence = self.lease.lock().unwrap_or_else(PoisonError::into_inner).as_ref().map(lease::Held::fence);
        let lease_subject = self.subject(keys::LEASE);
        let mut sequences = Vec::with_capacity(messages.len());
        for window in messages.chunks(ACK_WINDOW) {
            // The lease's revision cannot change (by a renewal) while the window is out.
            let revision = match &fence {
                Some(f) => Some(f.lock().await),
                None => None,
            };
            let mut acks = Vec::with_capacity(window.len());
            for (key, headers, payload) in window {
                let subject = self.subject(key);
                let mut headers = headers.clone();
                if let Some(revision) = &revision {
                    let h = headers.get_or_insert_with(async_nats::HeaderMap::new);
                    h.insert("Nats-Expected-Last-Subject-Sequence", revision.to_string().as_str());
                    h.insert("Nats-Expected-Last-Subject-Sequence-Subject", lease_subject.as_str());
                }
                let sent = match headers {
                    Some(h) => self.js.publish_with_headers(subject, h, payload.clone()).await,
                    None => self.js.publish(subject, payload.clone()).await,
                };
                acks.push(sent.map_err(|e| unavailable(&format!("publishing {what}"), e))?);
            }
            for ack in acks {
                let ack = ack.await.map_err(|e| match e.kind() {
                    jetstream::context::PublishErrorKind::WrongLastSequence => StoreError::Unavailable(
                        "map store unavailable for this write: another node took the write lease over while it ran \
                         (this node could not renew it in time); JetStream refused the rest of it: try again"
                            .into(),
                    ),
                    _ => unavailable(&format!("{what}'s acknowledgement"), e),
                })?;
                sequences.push(ack.sequence);
            }
            drop(revision);
        }
        Ok(sequences)
    }

    /// Publishes a leftover journal's records (its writer died before it
    /// removed the journal) and removes it.
    async fn finish_journal(&self) -> Result<(), StoreError> {
        let Some(entry) = self.bucket.entry(JOURNAL).await.map_err(|e| unavailable("reading the journal", e))? else {
            return Ok(());
        };
        if entry.operation != kv::Operation::Put {
            return Ok(());
        }
        // Its parts go after the journal's message: they are there.
        let Some((writes, parts)) = self.journal_writes(&entry.value).await? else {
            return Err(StoreError::Corrupt {
                key: JOURNAL.into(),
                detail: "a part of the journal its writer left is gone from the stream".into(),
            });
        };
        tracing::warn!(writes = writes.len(), parts, "cluster: finishing a journal its writer left");
        self.publish_records(&writes).await?;
        self.remove_journal(parts).await
    }

    /// The writes of a `journal` message, and how many parts they were read
    /// from (`journal.rs`): `None` when a part is gone from the stream —
    /// parts are removed after their section's records are published, and
    /// those follow the journal in the stream.
    ///
    /// # Errors
    /// NATS failed, or the journal is malformed.
    pub(super) async fn journal_writes(&self, message: &[u8]) -> Result<Option<(Vec<Write>, usize)>, StoreError> {
        let sequences = match journal::decode(message)? {
            Journal::Writes(writes) => return Ok(Some((writes, 0))),
            Journal::Parts(sequences) => sequences,
        };
        let mut writes = Vec::new();
        for (i, &sequence) in sequences.iter().enumerate() {
            let part = match self.bucket.stream.get_raw_message(sequence).await {
                Ok(part) => part,
                Err(e) if e.kind() == RawMessageErrorKind::NoMessageFound => return Ok(None),
                Err(e) => return Err(unavailable("reading a part of the journal", e)),
            };
            if part.subject.as_str() != self.subject(&journal::part_key(i)) {
                return Err(StoreError::Corrupt {
                    key: JOURNAL.into(),
                    detail: format!("its part {i} names sequence {sequence}, a message of {}", part.subject),
                });
            }
            writes.extend(journal::decode_writes(&part.payload)?);
        }
        Ok(Some((writes, sequences.len())))
    }

    /// Removes the journal, then its parts (published in that order: parts
    /// that nothing names are never read).
    async fn remove_journal(&self, parts: usize) -> Result<(), StoreError> {
        let keys = std::iter::once(JOURNAL.to_string()).chain((0..parts).map(journal::part_key));
        let removals = keys.map(|key| (key, Some(kv_operation("DEL")), bytes::Bytes::new()));
        self.publish_windowed(removals.collect(), "the journal's removal").await.map(drop)
    }

    async fn begin_async(&self) -> Result<(), StoreError> {
        if !self.connected() {
            return Err(StoreError::Unavailable(
                "map store unavailable: not connected to NATS; writes are refused (localisation goes on from this \
                 node's copy)"
                    .into(),
            ));
        }
        let deadline = Instant::now() + self.write_timeout;
        let revision = lease::take(&self.bucket, &self.node, self.hold, deadline).await?;
        let held = lease::Held::keep(&self.bucket, &self.node, self.hold, revision);
        *self.lease.lock().unwrap_or_else(PoisonError::into_inner) = Some(held);
        self.finish_journal().await?;
        self.wait_applied(revision, deadline.saturating_duration_since(Instant::now())).await
    }

    async fn commit_async(&self, writes: Vec<Write>) -> Result<(), StoreError> {
        if writes.is_empty() {
            return Ok(());
        }
        // Every node copies the map: a write this node has no room for
        // would stall its own copy, so it is refused before it is published.
        self.local.check_room(&writes)?;
        let lost = self.lease.lock().unwrap_or_else(PoisonError::into_inner).as_ref().is_some_and(lease::Held::lost);
        if lost {
            return Err(StoreError::Unavailable(
                "map store unavailable for this write: another node took the write lease over while it ran (this \
                 node could not renew it): nothing was written; try again"
                    .into(),
            ));
        }
        let messages = journal::split(&writes, self.client.server_info().max_payload)?;
        let put = |key: String, value: Vec<u8>| (key, None, bytes::Bytes::from(value));
        let journal = if let [whole] = &messages[..] {
            whole.clone()
        } else {
            let parts = messages.iter().enumerate().map(|(i, part)| put(journal::part_key(i), part.clone()));
            let sequences = self.publish_windowed(parts.collect(), "a journal part").await?;
            journal::parts_message(&sequences)
        };
        let committed = self.publish_windowed(vec![put(JOURNAL.into(), journal)], "the journal").await?[0];
        self.publish_records(&writes).await?;
        let parts = if messages.len() > 1 { messages.len() } else { 0 };
        self.remove_journal(parts).await?;
        metrics::counter!("objloc_cluster_writes_total").increment(1);
        self.wait_applied(committed, self.write_timeout).await
    }

    async fn give_back(&self) {
        let held = self.lease.lock().unwrap_or_else(PoisonError::into_inner).take();
        if let Some(held) = held {
            held.give_back(&self.bucket).await;
        }
    }

    fn write<T>(&self, plan: impl FnOnce() -> Result<(Vec<Write>, T), StoreError>) -> Result<T, StoreError> {
        self.local.section().write(|| self.begin(), plan, || self.commit())
    }

    /// The tiles a record write changes (for the caches).
    pub fn tile_of(w: &Write) -> Option<TileKey> {
        match w.tree {
            Tree::Keyframes | Tree::Landmarks | Tree::Book => TileKey::from_bytes(&w.key),
            _ => None,
        }
    }
}

impl MapStore for ClusterStore {
    fn put(&self, keyframes: &[(TileKey, StoredKeyframe)]) -> Result<PutOutcome, StoreError> {
        self.write(|| self.local.plan_put(keyframes))
    }

    fn tile(&self, key: TileKey) -> Result<Vec<StoredKeyframe>, StoreError> {
        self.local.tile(key)
    }

    fn tiles(&self) -> Result<Vec<TileStats>, StoreError> {
        self.local.tiles()
    }

    fn delete_tile(&self, key: TileKey) -> Result<u32, StoreError> {
        self.write(|| self.local.plan_delete_tile(key))
    }

    fn meta(&self, name: &str) -> Result<Option<Vec<u8>>, StoreError> {
        self.local.meta(name)
    }

    fn set_meta(&self, name: &str, value: &[u8]) -> Result<(), StoreError> {
        self.write(|| Ok((vec![Write::put(Tree::Meta, name.as_bytes(), value)], ())))
    }

    fn landmark_record(&self, key: TileKey, book: bool) -> Result<Option<Vec<u8>>, StoreError> {
        self.local.landmark_record(key, book)
    }

    fn put_landmarks(&self, write: &LandmarkWrite) -> Result<(), StoreError> {
        self.write(|| Ok((SledStore::plan_landmarks(write), ())))
    }

    fn get(&self, tree: Tree, key: &[u8]) -> Result<Option<Vec<u8>>, StoreError> {
        self.local.get(tree, key)
    }

    fn scan(&self, tree: Tree, prefix: &[u8]) -> Result<Vec<Record>, StoreError> {
        self.local.scan(tree, prefix)
    }

    fn put_records(&self, writes: Vec<Write>) -> Result<(), StoreError> {
        self.write(|| Ok((writes, ())))
    }

    fn map_bytes(&self) -> Result<MapBytes, StoreError> {
        self.local.map_bytes()
    }

    fn mapped_positions(&self) -> Result<Vec<(f64, f64)>, StoreError> {
        self.local.mapped_positions()
    }

    fn begin(&self) -> Result<(), StoreError> {
        // Every write begins a section: the one place a regional node refuses them.
        if let Some(region) = &self.region {
            return Err(StoreError::Regional(format!(
                "this node follows only region {region} of the map and takes no writes (fusion and conflict checks \
                 read the whole map): upload to a node that follows the whole map"
            )));
        }
        // Waiting for this process's section blocks too: on a runtime worker
        // it must not hold the worker (the section's holder needs the runtime
        // to reach NATS).
        let wait = || self.local.section().begin();
        match tokio::runtime::Handle::try_current() {
            Ok(_) => tokio::task::block_in_place(wait)?,
            Err(_) => wait()?,
        }
        let begun = self.block(self.begin_async());
        if begun.is_err() {
            self.block(self.give_back());
            self.local.section().end();
        }
        begun
    }

    fn commit(&self) -> Result<(), StoreError> {
        let writes = self.local.section().take();
        let done = match writes {
            Ok(writes) => self.block(async {
                let done = self.commit_async(writes).await;
                self.give_back().await;
                done
            }),
            Err(e) => Err(e),
        };
        self.local.section().end();
        done
    }

    fn abort(&self) {
        self.block(self.give_back());
        self.local.section().end();
    }

    fn replication(&self) -> Option<Replication> {
        Some(self.progress.replication())
    }

    fn region(&self) -> Option<&Region> {
        self.region.as_ref()
    }
}
