//! Renames a bucket written before regions (tile records without their
//! cells, `keys.rs`) to this layout, so regional nodes can follow it. A
//! full node does it in the background after it has caught up, when the
//! bucket has records but no `layout` key:
//!
//! 1. every tiled record of its copy is published again under its cells'
//!    name, in chunks, each chunk under the write lease after the copy has
//!    applied everything before it (so a value read is the map's current
//!    one and no writer interleaves with it);
//! 2. the old name of every tiled record, and any other old name the bucket
//!    lists with a value, is purged (a KV purge: the subject's messages are
//!    rolled up into one marker). Followers read a purge of an old tiled name
//!    as "moved", never as a delete (`follow.rs`);
//! 3. `layout` is written.
//!
//! Stopped half-way it is done again from the start at the next start (each
//! step is idempotent). Every node must run a build that knows the layout
//! before a bucket is migrated: an older one would read the purges as deletes.

use std::sync::Arc;

use futures::StreamExt;

use super::keys;
use super::ClusterStore;
use crate::store::{MapStore, StoreError, Tree, Write};

/// Bytes of records republished per write section (its journal must fit in
/// NATS's max_payload, 1 MiB by default).
const SECTION_BYTES: usize = 256 * 1024;

/// Migrates the bucket if it needs it (see the module's doc); logs what it did.
pub async fn run(store: Arc<ClusterStore>) {
    match migrate(&store).await {
        Ok(Some((moved, purged))) => {
            tracing::info!(moved, purged, "cluster: the bucket's tile records now carry their cells (layout 2)");
        }
        Ok(None) => {}
        Err(e) => {
            tracing::error!(error = %e, "cluster: renaming the bucket's tile records failed; tried again at the next start")
        }
    }
}

/// The bucket's layout version (`keys::LAYOUT`), `None` before regions.
///
/// # Errors
/// NATS failed.
pub async fn layout(
    bucket: &async_nats::jetstream::kv::Store,
) -> Result<Option<bytes::Bytes>, async_nats::jetstream::kv::EntryError> {
    let entry = bucket.entry(keys::LAYOUT).await?;
    Ok(entry.filter(|e| e.operation == async_nats::jetstream::kv::Operation::Put).map(|e| e.value))
}

/// (records republished, old names purged), or `None` when nothing was to do.
async fn migrate(store: &Arc<ClusterStore>) -> Result<Option<(usize, usize)>, StoreError> {
    let failed = |what: &str, e: &dyn std::fmt::Display| StoreError::Unavailable(format!("{what}: {e}"));
    // Any layout named: this build's, or a later one it must not undo.
    if layout(&store.bucket).await.map_err(|e| failed("reading the layout", &e))?.is_some() {
        return Ok(None);
    }
    tracing::warn!("cluster: the bucket is from before regions; naming its tile records under their cells");
    let this = Arc::clone(store);
    let (moved, mut old) = tokio::task::spawn_blocking(move || republish(&this))
        .await
        .map_err(|e| failed("the republishing task", &e))??;
    // The old names of the copy's records, and any other old name the bucket
    // lists (a record removed under its new name only): a listing alone is
    // not enough, its consumer may count nothing pending and end at once.
    let mut known: std::collections::HashSet<String> = old.iter().cloned().collect();
    let mut listed = store.bucket.keys().await.map_err(|e| failed("listing the bucket", &e))?;
    while let Some(name) = listed.next().await {
        let name = name.map_err(|e| failed("listing the bucket", &e))?;
        if keys::is_old_tiled_name(&name) && known.insert(name.clone()) {
            old.push(name);
        }
    }
    store.purge_names(&old).await?;
    store.bucket.put(keys::LAYOUT, keys::LAYOUT_VERSION.into()).await.map_err(|e| failed("writing the layout", &e))?;
    Ok(Some((moved, old.len())))
}

/// Step 1: every tiled record of the copy written again (the same value,
/// now under its cells' name), a write section of ≤ [`SECTION_BYTES`] at a
/// time; the values are read inside the section, after the copy applied
/// everything before its lease. Returns the records written and the old
/// names of every tiled record of the copy.
fn republish(store: &ClusterStore) -> Result<(usize, Vec<String>), StoreError> {
    let (mut moved, mut old) = (0, Vec::new());
    for tree in Tree::ALL.into_iter().filter(|t| t.is_tiled()) {
        let names: Vec<Vec<u8>> = store.local.scan(tree, &[])?.into_iter().map(|(key, _)| key).collect();
        old.extend(names.iter().map(|k| keys::untiled_record(tree, k)));
        let mut at = 0;
        while at < names.len() {
            store.begin()?;
            let section = (|| {
                let (mut writes, mut bytes) = (Vec::new(), 0);
                while at < names.len() && bytes < SECTION_BYTES {
                    let key = &names[at];
                    at += 1;
                    if let Some(value) = store.local.get(tree, key)? {
                        bytes += key.len() + value.len();
                        writes.push(Write { tree, key: key.clone(), value: Some(value) });
                    }
                }
                moved += writes.len();
                store.put_records(writes)
            })();
            match section {
                Ok(()) => store.commit()?,
                Err(e) => {
                    store.abort();
                    return Err(e);
                }
            }
        }
    }
    Ok((moved, old))
}
