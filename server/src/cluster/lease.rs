//! The write lease: one key of the bucket, taken with a create (fails if
//! it exists) or, once its holder's time is up, taken over with an update
//! against the revision read (fails if anyone else took it meanwhile).
//! JetStream orders both, so at most one node holds it. A holder that dies
//! keeps it for `cluster_lease_ms` at most; a live one renews it every
//! third of that while its section runs ([`Held`]), so a long section (the
//! end of a long drive) is not taken over half-way. And the lease fences
//! its holder's writes: each is published expecting the lease's last
//! revision to be the holder's ([`Held::fence`], `store.rs`), so once
//! another node has taken it over (the holder could not renew it for two
//! thirds of the lease: NATS away, the process paused) JetStream refuses
//! the old holder's every write.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use async_nats::jetstream::kv;

use super::keys::LEASE;
use crate::store::StoreError;

/// The lease's value: who holds it and until when (Unix ms).
#[derive(serde::Serialize, serde::Deserialize)]
struct Holder {
    node: String,
    until_ms: u64,
}

/// Takes the lease; returns its revision (the stream sequence of the take).
///
/// # Errors
/// [`StoreError::Unavailable`]: NATS failed, or another node held the
/// lease until `deadline`.
pub async fn take(bucket: &kv::Store, node: &str, hold: Duration, deadline: Instant) -> Result<u64, StoreError> {
    let unavailable = |what: &str, e: &dyn std::fmt::Display| StoreError::Unavailable(format!("{what}: {e}"));
    loop {
        let now = crate::service::unix_ms();
        let mine = holder(node, hold);
        match bucket.create(LEASE, mine.clone().into()).await {
            Ok(revision) => return Ok(revision),
            Err(e) if e.kind() == kv::CreateErrorKind::AlreadyExists => {}
            Err(e) => return Err(unavailable("taking the write lease", &e)),
        }
        let entry = bucket.entry(LEASE).await.map_err(|e| unavailable("reading the write lease", &e))?;
        if let Some(entry) = entry.filter(|e| e.operation == kv::Operation::Put) {
            let expired = serde_json::from_slice::<Holder>(&entry.value).map_or(true, |h| h.until_ms < now);
            if expired {
                match bucket.update(LEASE, mine.into(), entry.revision).await {
                    Ok(revision) => {
                        tracing::warn!("cluster: took over an expired write lease");
                        return Ok(revision);
                    }
                    Err(e) if e.kind() == kv::UpdateErrorKind::WrongLastRevision => {}
                    Err(e) => return Err(unavailable("taking over the write lease", &e)),
                }
            }
        }
        if Instant::now() >= deadline {
            return Err(StoreError::Unavailable(
                "map store busy: another node held the write lease until the write's deadline".into(),
            ));
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

/// The lease's value for `node`, held for `hold` from now.
fn holder(node: &str, hold: Duration) -> Vec<u8> {
    let until_ms = crate::service::unix_ms() + hold.as_millis() as u64;
    serde_json::to_vec(&Holder { node: node.into(), until_ms }).expect("a holder serialises")
}

/// The lease's current revision, locked while a write fenced with it is
/// under way (a renewal waits for it: renewed meanwhile, the revision the
/// write expects would be stale).
pub type Fence = Arc<tokio::sync::Mutex<u64>>;

/// A lease taken and kept: a task renews it every third of its hold until
/// [`Held::give_back`].
pub struct Held {
    revision: Fence,
    lost: Arc<AtomicBool>,
    stop: tokio::sync::oneshot::Sender<()>,
    renewer: tokio::task::JoinHandle<()>,
}

impl Held {
    /// Keeps the lease taken at `revision`.
    pub fn keep(bucket: &kv::Store, node: &str, hold: Duration, revision: u64) -> Held {
        let (stop, mut stopped) = tokio::sync::oneshot::channel();
        let current = Arc::new(tokio::sync::Mutex::new(revision));
        let lost = Arc::new(AtomicBool::new(false));
        let (bucket, node) = (bucket.clone(), node.to_string());
        let (at, gone) = (Arc::clone(&current), Arc::clone(&lost));
        let renewer = tokio::spawn(async move {
            loop {
                tokio::select! {
                    _ = &mut stopped => return,
                    () = tokio::time::sleep(hold / 3) => {}
                }
                let mut current = at.lock().await;
                match bucket.update(LEASE, holder(&node, hold).into(), *current).await {
                    Ok(revision) => *current = revision,
                    Err(e) if e.kind() == kv::UpdateErrorKind::WrongLastRevision => {
                        tracing::error!("cluster: the write lease was taken over during this node's write");
                        gone.store(true, Ordering::Release);
                        return;
                    }
                    // NATS is away: the next tick tries again (the write fails
                    // on its own when it cannot publish).
                    Err(e) => tracing::warn!(error = %e, "cluster: could not renew the write lease"),
                }
            }
        });
        Held { revision: current, lost, stop, renewer }
    }

    /// What the holder's writes are fenced with.
    pub fn fence(&self) -> Fence {
        Arc::clone(&self.revision)
    }

    /// Whether another node took the lease over meanwhile.
    pub fn lost(&self) -> bool {
        self.lost.load(Ordering::Acquire)
    }

    /// Stops renewing (after a renewal under way has landed, so its revision
    /// is the one given back) and gives the lease back.
    pub async fn give_back(self, bucket: &kv::Store) {
        let Held { revision, lost, stop, renewer } = self;
        let _ = stop.send(());
        let _ = renewer.await;
        if !lost.load(Ordering::Acquire) {
            give_back(bucket, *revision.lock().await).await;
        }
    }
}

/// Gives the lease back (if it is still the one taken at `revision`).
async fn give_back(bucket: &kv::Store, revision: u64) {
    if let Err(e) = bucket.delete_expect_revision(LEASE, Some(revision)).await {
        // It expires on its own; the next writer takes it over then.
        tracing::warn!(error = %e, "cluster: could not give the write lease back");
    }
}
