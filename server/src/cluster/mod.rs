//! Cluster mode: many server nodes share one map through NATS JetStream.
//!
//! The map's source of truth is a JetStream key-value bucket with one key
//! per store record (`keys.rs`; history 1, so the stream compacts to the
//! current map). Every node's sled store is a materialised copy: a follower
//! task (`follow.rs`) applies the bucket's entries in stream order and
//! records the last applied stream sequence in the same sled transaction,
//! so a node resumes from it after a restart (or kill -9) and applies each
//! record once. Any node takes writes: a write section (`store.rs`) holds
//! the bucket's write lease (`lease.rs`), catches its copy up, plans its
//! writes against it, publishes them as one journal message (the commit
//! point, applied atomically by every node) and then as records, and is
//! acknowledged when JetStream has acknowledged them all and this node has
//! applied the journal. Without NATS, localisation goes on from the local
//! copy and writes fail at once with "map store unavailable".

mod follow;
pub mod keys;
mod lease;
pub mod local;
mod store;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use anyhow::Context as _;
use async_nats::jetstream::{self, kv};
use objloc_core::geo::TileKey;

pub use store::ClusterStore;

use crate::settings::Settings;
use crate::store::{MapStore, Replication, SledStore, APPLIED_SEQUENCE_KEY};

/// Called with the tiles each applied batch changed (the service drops
/// them from its caches).
pub type OnApplied = Box<dyn Fn(&[TileKey]) + Send + Sync>;

/// What the follower knows, shared with the store and the readiness answer.
#[derive(Default)]
struct Progress {
    applied: AtomicU64,
    stream_last: AtomicU64,
    stream_records: AtomicU64,
    // Unix ms of the last applied entry's publication, while entries are
    // pending (0 when caught up).
    behind_since_ms: AtomicU64,
    connected: AtomicBool,
    applied_tx: OnceLock<tokio::sync::watch::Sender<u64>>,
}

impl Progress {
    fn applied(&self) -> u64 {
        self.applied.load(Ordering::Acquire)
    }

    fn replication(&self) -> Replication {
        let applied = self.applied();
        let stream = self.stream_last.load(Ordering::Acquire).max(applied);
        let since = self.behind_since_ms.load(Ordering::Acquire);
        let lag_seconds = if stream > applied && since > 0 {
            crate::service::unix_ms().saturating_sub(since) as f64 / 1e3
        } else {
            0.0
        };
        Replication {
            connected: self.connected.load(Ordering::Acquire),
            applied_sequence: applied,
            stream_sequence: stream,
            stream_records: self.stream_records.load(Ordering::Acquire),
            lag_records: stream - applied,
            lag_seconds,
        }
    }
}

/// Connects to NATS, opens (or creates) the map bucket, catches the local
/// copy up with it and starts following it.
///
/// # Errors
/// NATS unreachable at start, a bucket that cannot be opened or created,
/// or a local copy that fails.
pub async fn open(settings: &Settings, local: Arc<SledStore>) -> anyhow::Result<Arc<ClusterStore>> {
    let urls = settings.cluster.join(",");
    let client = async_nats::ConnectOptions::new()
        .name(format!("objloc-server {}", settings.cluster_node_name()))
        .retry_on_initial_connect()
        .connection_timeout(Duration::from_secs(2))
        .connect(urls.as_str());
    // A node needs the map's current state once to start: NATS must answer now.
    let client = tokio::time::timeout(Duration::from_secs(10), client)
        .await
        .map_err(|_| anyhow::anyhow!("no answer from NATS at {urls} within 10 s"))?
        .with_context(|| format!("connecting to NATS at {urls}"))?;
    let js = jetstream::ContextBuilder::new()
        .timeout(Duration::from_millis(settings.cluster_write_timeout_ms))
        .build(client.clone());
    let config = kv::Config {
        bucket: settings.cluster_bucket.clone(),
        description: "objloc map: one key per store record".into(),
        history: 1,
        storage: jetstream::stream::StorageType::File,
        num_replicas: settings.cluster_replicas,
        ..Default::default()
    };
    // JetStream can answer a little after NATS accepts connections (it
    // recovers its streams first), and nodes may start together: retry for
    // a while — a second node's create finds the first one's bucket.
    let give_up = std::time::Instant::now() + Duration::from_secs(30);
    let bucket = loop {
        let opened = match js.get_key_value(&settings.cluster_bucket).await {
            Ok(b) => Ok(b),
            Err(_) => js
                .create_key_value(config.clone())
                .await
                .with_context(|| format!("creating the JetStream bucket {}", settings.cluster_bucket)),
        };
        match opened {
            Ok(b) => break b,
            Err(e) if std::time::Instant::now() < give_up => {
                tracing::warn!(error = format!("{e:#}"), "cluster: JetStream not ready; retrying");
                tokio::time::sleep(Duration::from_millis(500)).await;
            }
            Err(e) => return Err(e),
        }
    };
    let applied = local.meta(APPLIED_SEQUENCE_KEY)?.and_then(|v| v.try_into().ok()).map_or(0, u64::from_le_bytes);
    let progress = Arc::new(Progress::default());
    progress.applied.store(applied, Ordering::Release);
    progress.connected.store(true, Ordering::Release);
    let (tx, _) = tokio::sync::watch::channel(applied);
    let _ = progress.applied_tx.set(tx);
    let store = Arc::new(ClusterStore::new(local, client, js, bucket, Arc::clone(&progress), settings));
    let last = loop {
        match store.stream_last().await {
            Ok(last) => break last,
            Err(e) if std::time::Instant::now() < give_up => {
                tracing::warn!(error = %e, "cluster: the map stream's state did not come; retrying");
                tokio::time::sleep(Duration::from_millis(500)).await;
            }
            Err(e) => return Err(anyhow::Error::new(e).context("reading the map stream's state")),
        }
    };
    tracing::info!(applied, stream = last, bucket = %settings.cluster_bucket, "cluster: catching up with the shared map");
    tokio::spawn(follow::follow(Arc::clone(&store)));
    tokio::spawn(follow::watch_stream(Arc::clone(&store)));
    store.wait_applied(last, Duration::from_secs(600)).await.context("catching up with the shared map")?;
    tracing::info!(applied = progress.applied(), "cluster: local copy caught up");
    Ok(store)
}
