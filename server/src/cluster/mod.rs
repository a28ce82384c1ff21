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
//! point, applied atomically by every node; a section too big for one
//! message is written in parts before it, `journal.rs`) and then as records, and is
//! acknowledged when JetStream has acknowledged them all and this node has
//! applied the journal. Without NATS, localisation goes on from the local
//! copy and writes fail at once with "map store unavailable". A regional
//! node (`region.rs`) follows, serves and stores a part of the map only.

mod follow;
pub mod journal;
pub mod keys;
mod lease;
pub mod local;
mod migrate;
pub mod region;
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
use region::Region;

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
    // A regional node's lag is what its consumer has still to deliver (the
    // stream's other records never come to it).
    regional: AtomicBool,
    pending: AtomicU64,
    current_tx: OnceLock<tokio::sync::watch::Sender<bool>>,
}

impl Progress {
    fn applied(&self) -> u64 {
        self.applied.load(Ordering::Acquire)
    }

    /// The follower has delivered everything its consumer had when it opened.
    fn set_current(&self) {
        if let Some(tx) = self.current_tx.get() {
            tx.send_replace(true);
        }
    }

    fn replication(&self) -> Replication {
        let applied = self.applied();
        let stream = self.stream_last.load(Ordering::Acquire).max(applied);
        let since = self.behind_since_ms.load(Ordering::Acquire);
        let lag_records =
            if self.regional.load(Ordering::Acquire) { self.pending.load(Ordering::Acquire) } else { stream - applied };
        let lag_seconds = if lag_records > 0 && since > 0 {
            crate::service::unix_ms().saturating_sub(since) as f64 / 1e3
        } else {
            0.0
        };
        Replication {
            connected: self.connected.load(Ordering::Acquire),
            applied_sequence: applied,
            stream_sequence: stream,
            stream_records: self.stream_records.load(Ordering::Acquire),
            lag_records,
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
    // Connected now (the bucket answered): the server's INFO is in.
    check_server_version(&client.server_info().version)?;
    let region = if settings.cluster_region.is_empty() {
        None
    } else {
        Some(Region::parse(&settings.cluster_region).map_err(anyhow::Error::msg)?)
    };
    check_copy_region(&local, region.as_ref())?;
    check_layout(&bucket, region.as_ref(), &settings.cluster_bucket).await?;
    let applied = local.meta(APPLIED_SEQUENCE_KEY)?.and_then(|v| v.try_into().ok()).map_or(0, u64::from_le_bytes);
    let progress = Arc::new(Progress::default());
    progress.applied.store(applied, Ordering::Release);
    progress.connected.store(true, Ordering::Release);
    progress.regional.store(region.is_some(), Ordering::Release);
    let (tx, _) = tokio::sync::watch::channel(applied);
    let _ = progress.applied_tx.set(tx);
    let (tx, _) = tokio::sync::watch::channel(false);
    let _ = progress.current_tx.set(tx);
    let regional = region.is_some();
    if let Some(r) = &region {
        tracing::info!(region = %r, cells = r.cells().len(), "cluster: a regional node: following, serving and storing these cells only; no writes");
    }
    let store = Arc::new(ClusterStore::new(local, client, js, bucket, Arc::clone(&progress), region, settings));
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
    let catch_up = Duration::from_secs(600);
    if regional {
        // The stream's last records may lie outside the region: caught up is
        // when the filtered consumer has nothing left to deliver.
        store.wait_current(catch_up).await.context("catching up with the region of the shared map")?;
    } else {
        store.wait_applied(last, catch_up).await.context("catching up with the shared map")?;
    }
    tracing::info!(applied = progress.applied(), "cluster: local copy caught up");
    if !regional {
        tokio::spawn(migrate::run(Arc::clone(&store)));
    }
    Ok(store)
}

/// The oldest nats-server the cluster runs on: writes are fenced with
/// `Nats-Expected-Last-Subject-Sequence-Subject` (2.11, `lease.rs`), which an
/// older server ignores — it would then check each record's own subject and
/// refuse every write. (Regional nodes' subject filters need 2.10.)
const OLDEST_NATS: (u32, u32) = (2, 11);

/// Refuses a NATS server older than [`OLDEST_NATS`], saying so.
fn check_server_version(version: &str) -> anyhow::Result<()> {
    if version.is_empty() {
        tracing::warn!("cluster: NATS named no version; it must be 2.11 or later (fenced writes)");
        return Ok(());
    }
    let mut parts = version.split(|c: char| !c.is_ascii_digit()).map(|p| p.parse::<u32>().unwrap_or(0));
    let found = (parts.next().unwrap_or(0), parts.next().unwrap_or(0));
    if found < OLDEST_NATS {
        anyhow::bail!(
            "nats-server {version} is older than {}.{}, which the cluster's fenced writes need: upgrade it \
             (scripts/setup-nats.sh installs 2.15.1)",
            OLDEST_NATS.0,
            OLDEST_NATS.1
        );
    }
    Ok(())
}

/// The local meta key naming the region a copy holds (absent: the whole map).
const COPY_REGION_KEY: &str = "cluster_region";

/// Refuses a copy made for another part of the map: records of cells it
/// did not follow were skipped at sequences it has passed, so it cannot
/// grow into them (and a whole copy must not be served as a part). An
/// empty copy takes the region it is started with.
fn check_copy_region(local: &SledStore, region: Option<&Region>) -> anyhow::Result<()> {
    let name = |r: Option<&Region>| {
        r.map_or_else(String::new, |r| r.cells().iter().map(ToString::to_string).collect::<Vec<_>>().join(","))
    };
    let wanted = name(region);
    let held = local.meta(COPY_REGION_KEY)?.map(|v| String::from_utf8_lossy(&v).into_owned());
    let empty = local.meta(APPLIED_SEQUENCE_KEY)?.is_none();
    match held {
        Some(h) if h == wanted => Ok(()),
        None if wanted.is_empty() && !empty => Ok(()),
        _ if empty => Ok(local.set_meta(COPY_REGION_KEY, wanted.as_bytes())?),
        held => {
            let said = |s: &str| if s.is_empty() { "the whole map".to_string() } else { format!("region {s}") };
            anyhow::bail!(
                "this --data is a copy of {}, not of {}: start the node on an empty --data (it copies its part \
                 from the cluster) or with the region it was made for",
                said(held.as_deref().unwrap_or("")),
                said(&wanted)
            )
        }
    }
}

/// A new bucket is named in this layout from its first record on; a
/// regional node needs it (older buckets name tiled records without cells,
/// which no region filter selects, until a full node has renamed them:
/// `migrate.rs`).
async fn check_layout(bucket: &kv::Store, region: Option<&Region>, name: &str) -> anyhow::Result<()> {
    let layout = migrate::layout(bucket).await.context("reading the bucket's layout")?;
    if layout.as_deref() == Some(keys::LAYOUT_VERSION.as_bytes()) {
        return Ok(());
    }
    let info = bucket.stream.get_info().await.context("reading the map stream's state")?;
    if info.state.messages == 0 {
        bucket.put(keys::LAYOUT, keys::LAYOUT_VERSION.into()).await.context("writing the bucket's layout")?;
        return Ok(());
    }
    if region.is_some() {
        anyhow::bail!(
            "the bucket {name} was written before regional nodes (its tile records carry no cells to filter on): \
             a regional node cannot follow it until a full node of this build has renamed them (it does after \
             catching up; see its log)"
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_nats_server_older_than_the_fence_is_refused() {
        for ok in ["2.11.0", "2.15.1", "3.0.0-beta", ""] {
            assert!(super::check_server_version(ok).is_ok(), "{ok}");
        }
        for old in ["2.10.24", "2.9.0", "1.4.1"] {
            assert!(super::check_server_version(old).unwrap_err().to_string().contains("older than 2.11"), "{old}");
        }
    }
}
