//! The write lease: one key of the bucket, taken with a create (fails if
//! it exists) or, once its holder's time is up, taken over with an update
//! against the revision read (fails if anyone else took it meanwhile).
//! JetStream orders both, so at most one node holds it. A holder that dies
//! keeps it for `cluster_lease_ms` at most.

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
        let mine = serde_json::to_vec(&Holder { node: node.into(), until_ms: now + hold.as_millis() as u64 })
            .expect("a holder serialises");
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

/// Gives the lease back (if it is still the one taken at `revision`).
pub async fn give_back(bucket: &kv::Store, revision: u64) {
    if let Err(e) = bucket.delete_expect_revision(LEASE, Some(revision)).await {
        // It expires on its own; the next writer takes it over then.
        tracing::warn!(error = %e, "cluster: could not give the write lease back");
    }
}
