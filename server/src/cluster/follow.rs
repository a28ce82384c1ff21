//! The follower: applies the bucket's entries to the local copy in stream
//! order, a batch per sled transaction with the last applied sequence in
//! it, so a restart resumes exactly after the last applied entry (nothing
//! applied twice, nothing skipped). A broken watch is opened again from the
//! last applied sequence. A regional node's consumer delivers only its
//! region's subjects (`region.rs`), and the writes of journals outside it are
//! dropped here.

use std::pin::Pin;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use async_nats::jetstream::{consumer, kv};
use futures::{FutureExt, Stream, StreamExt};

use super::keys::{self, Key};
use super::ClusterStore;
use crate::store::{StoreError, Write};

/// Entries applied in one transaction at most.
const BATCH: usize = 512;

/// Follows the bucket for ever.
pub async fn follow(store: Arc<ClusterStore>) {
    loop {
        let from = store.progress.applied() + 1;
        match watch(&store, from).await {
            Ok(mut watch) => loop {
                let first = match watch.next().await {
                    Some(Ok(e)) => e,
                    Some(Err(e)) => {
                        tracing::warn!(error = %e, "cluster: the map watch failed; opening it again");
                        break;
                    }
                    None => break,
                };
                let mut batch = vec![first];
                let mut broken = false;
                while batch.len() < BATCH && batch.last().is_some_and(|e| e.delta > 0) {
                    match watch.next().now_or_never() {
                        Some(Some(Ok(e))) => batch.push(e),
                        Some(Some(Err(_)) | None) => {
                            broken = true;
                            break;
                        }
                        None => break,
                    }
                }
                if let Err(e) = apply(&store, batch).await {
                    tracing::error!(error = %e, "cluster: applying the map's records failed; retrying");
                    break;
                }
                if broken {
                    break;
                }
            },
            Err(e) => tracing::warn!(error = %e, "cluster: cannot watch the map bucket"),
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// The bucket's entries from sequence `from` on: all of them, or a regional
/// node's (its cells' subjects, `meta` and the journal).
type Entries = Pin<Box<dyn Stream<Item = Result<kv::Entry, String>> + Send>>;

async fn watch(store: &ClusterStore, from: u64) -> Result<Entries, String> {
    let Some(region) = &store.region else {
        let w = store.bucket.watch_all_from_revision(from).await.map_err(|e| e.to_string())?;
        return Ok(Box::pin(w.map(|e| e.map_err(|e| e.to_string()))));
    };
    let prefix = store.bucket.prefix.clone();
    let config = consumer::push::OrderedConfig {
        deliver_subject: store.client.new_inbox(),
        description: Some(format!("objloc regional node {region}")),
        filter_subjects: region.filters().iter().map(|f| format!("{prefix}{f}")).collect(),
        replay_policy: consumer::ReplayPolicy::Instant,
        deliver_policy: consumer::DeliverPolicy::ByStartSequence { start_sequence: from },
        ..Default::default()
    };
    let c = store.bucket.stream.create_consumer(config).await.map_err(|e| e.to_string())?;
    if c.cached_info().num_pending == 0 {
        store.progress.set_current();
    }
    let messages = c.messages().await.map_err(|e| e.to_string())?;
    let bucket = store.bucket.name.clone();
    Ok(Box::pin(messages.map(move |m| {
        let m = m.map_err(|e| e.to_string())?;
        let info = m.info().map_err(|e| e.to_string())?;
        // What the kv watch makes of a message: its KV-Operation header.
        let operation = match m.headers.as_ref().and_then(|h| h.get("KV-Operation")).map(|v| v.as_str()) {
            Some("DEL") => kv::Operation::Delete,
            Some("PURGE") => kv::Operation::Purge,
            _ => kv::Operation::Put,
        };
        Ok(kv::Entry {
            bucket: bucket.clone(),
            key: m.subject.strip_prefix(prefix.as_str()).unwrap_or(&m.subject).to_string(),
            value: m.payload.clone(),
            revision: info.stream_sequence,
            delta: info.pending,
            created: info.published,
            operation,
            seen_current: info.pending == 0,
        })
    })))
}

/// Applies a batch of entries (those at or below the applied sequence are
/// skipped: a watch opened again may repeat some).
async fn apply(store: &Arc<ClusterStore>, batch: Vec<kv::Entry>) -> Result<(), StoreError> {
    let applied = store.progress.applied();
    let batch: Vec<kv::Entry> = batch.into_iter().filter(|e| e.revision > applied).collect();
    let Some(last) = batch.last() else { return Ok(()) };
    let (last_revision, pending, published_ms) = (last.revision, last.delta, unix_ms_of(last));
    let mut writes: Vec<Write> = Vec::new();
    for e in &batch {
        let put = e.operation == kv::Operation::Put;
        match keys::parse(&e.key) {
            // A purge of an old tiled name is the record's move to its cells'
            // name (`migrate.rs`), never a delete (ours are KV deletes).
            Some(Key::Record(..)) if e.operation == kv::Operation::Purge && keys::is_old_tiled_name(&e.key) => {}
            Some(Key::Record(tree, key)) => writes.push(Write { tree, key, value: put.then(|| e.value.to_vec()) }),
            Some(Key::Journal) if put => match store.journal_writes(&e.value).await? {
                Some((journal, _)) => writes.extend(journal),
                // Its section's records follow in the stream.
                None => tracing::debug!("cluster: a journal's parts are gone; applying its records as they come"),
            },
            Some(Key::Journal | Key::JournalPart | Key::Lease | Key::Layout) => {}
            None => tracing::warn!(key = %e.key, "cluster: a key this build does not know; skipped"),
        }
    }
    if let Some(region) = &store.region {
        writes.retain(|w| region.keeps(w.tree, &w.key));
    }
    let tiles: Vec<_> = writes.iter().filter_map(ClusterStore::tile_of).collect();
    let local = Arc::clone(&store.local);
    tokio::task::spawn_blocking(move || local.apply(&writes, Some(last_revision)))
        .await
        .map_err(|e| StoreError::Engine(format!("apply task failed: {e}")))??;
    let now = crate::service::unix_ms();
    for e in &batch {
        metrics::histogram!("objloc_replication_delay_seconds").record(now.saturating_sub(unix_ms_of(e)) as f64 / 1e3);
    }
    metrics::counter!("objloc_replication_records_total").increment(batch.len() as u64);
    let p = &store.progress;
    p.applied.store(last_revision, Ordering::Release);
    p.pending.store(pending, Ordering::Release);
    p.behind_since_ms.store(if pending > 0 { published_ms } else { 0 }, Ordering::Release);
    if pending == 0 {
        p.stream_last.fetch_max(last_revision, Ordering::AcqRel);
    }
    if let Some(tx) = p.applied_tx.get() {
        tx.send_replace(last_revision);
    }
    if pending == 0 {
        p.set_current();
    }
    if let Some(f) = store.on_applied.get() {
        f(&tiles);
    }
    Ok(())
}

/// When an entry was published, Unix ms.
fn unix_ms_of(e: &kv::Entry) -> u64 {
    u64::try_from(e.created.unix_timestamp_nanos() / 1_000_000).unwrap_or(0)
}

/// Asks the stream's last sequence and the connection state every 500 ms
/// (the lag the readiness answer and `/metrics` report).
pub async fn watch_stream(store: Arc<ClusterStore>) {
    loop {
        let connected = store.connected();
        store.progress.connected.store(connected, Ordering::Release);
        if connected {
            if let Ok(info) = store.bucket.stream.get_info().await {
                store.progress.stream_last.store(info.state.last_sequence, Ordering::Release);
                store.progress.stream_records.store(info.state.messages, Ordering::Release);
            }
        }
        let r = store.progress.replication();
        metrics::gauge!("objloc_map_sequence").set(r.applied_sequence as f64);
        metrics::gauge!("objloc_replication_lag_records").set(r.lag_records as f64);
        metrics::gauge!("objloc_replication_lag_seconds").set(r.lag_seconds);
        metrics::gauge!("objloc_cluster_connected").set(if connected { 1.0 } else { 0.0 });
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
}
