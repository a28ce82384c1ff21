//! Uploading drives as an operator does: in batches, resumable, each drive
//! ended after its last batch. The one upload path of `objloc upload`,
//! `objloc eval-map --upload-batch` and `objloc bench-city`.
//!
//! Resumption is kept **per map**: every acknowledged keyframe is logged as
//! `map_id \t drive \t id`, and only lines of the map the server serves now
//! (its `map_id`, `Stats`) count. A new or wiped server has another map id,
//! so it gets everything again; the same server skips what it acknowledged.

use std::collections::HashSet;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use objloc_proto::v1 as pb;

use super::{ClientError, ObjlocClient};

/// What was acknowledged, per map: a file (or nothing, for a one-off upload).
pub struct AckLog {
    file: Option<PathBuf>,
    // (map id, drive, id) of every acknowledged keyframe read or written.
    acked: HashSet<(String, String, u64)>,
    /// Lines of the file from before map ids (ignored).
    pub legacy_lines: usize,
}

impl AckLog {
    /// A log kept only in memory.
    pub fn in_memory() -> AckLog {
        AckLog { file: None, acked: HashSet::new(), legacy_lines: 0 }
    }

    /// The log at `path` (created on the first acknowledgement).
    ///
    /// # Errors
    /// A file that exists but does not read.
    pub fn open(path: &Path) -> std::io::Result<AckLog> {
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
            Err(e) => return Err(e),
        };
        let mut log = AckLog { file: Some(path.to_path_buf()), acked: HashSet::new(), legacy_lines: 0 };
        for line in text.lines().filter(|l| !l.trim().is_empty()) {
            let mut parts = line.split('\t');
            match (parts.next(), parts.next(), parts.next().and_then(|id| id.trim().parse().ok())) {
                (Some(map), Some(drive), Some(id)) => {
                    log.acked.insert((map.to_string(), drive.to_string(), id));
                }
                _ => log.legacy_lines += 1,
            }
        }
        Ok(log)
    }

    /// Whether map `map_id` acknowledged (drive, id).
    pub fn has(&self, map_id: &str, drive: &str, id: u64) -> bool {
        !map_id.is_empty() && self.acked.contains(&(map_id.to_string(), drive.to_string(), id))
    }

    fn record(&mut self, map_id: &str, keyframes: &[pb::Keyframe]) -> std::io::Result<()> {
        let mut lines = String::new();
        for k in keyframes {
            if self.acked.insert((map_id.to_string(), k.drive.clone(), k.id)) {
                lines.push_str(&format!("{map_id}\t{}\t{}\n", k.drive, k.id));
            }
        }
        if let Some(path) = &self.file {
            let mut f = std::fs::OpenOptions::new().create(true).append(true).open(path)?;
            f.write_all(lines.as_bytes())?;
            f.flush()?;
        }
        Ok(())
    }
}

/// What an upload of drives did.
#[derive(Debug, Clone, Default)]
pub struct DriveUpload {
    /// The map uploaded to.
    pub map_id: String,
    /// Keyframes in the input.
    pub keyframes: usize,
    /// Keyframes this map had acknowledged before (not sent).
    pub already_acknowledged: usize,
    /// Keyframes sent.
    pub sent: usize,
    /// Upload requests made.
    pub requests: usize,
    /// Keyframes the server stored (new).
    pub stored: u64,
    /// Keyframes it held already, the same.
    pub unchanged: u64,
    /// Keyframes fused into the landmarks (the drives ended).
    pub fused: u64,
    /// The drives named in the input.
    pub drives: Vec<String>,
    /// Whether they were ended (not when a batch conflicted).
    pub ended: bool,
    /// The server's words on each batch refused as a conflict (nothing of
    /// that batch was written).
    pub conflicts: Vec<String>,
}

/// Uploads `keyframes` in requests of `batch`, skipping what `log` says this
/// map acknowledged, and ends every drive they name with the last request
/// (or a request of its own when nothing is left to send). A batch refused
/// as a conflict is reported and the rest goes on; the drives are then left
/// open (they end after the server's `drive_quiet_s`). `progress` is called
/// with the keyframes of each request done.
///
/// # Errors
/// Any other refusal (a bad keyframe, a token), a transport failure, an ack
/// log that cannot be written.
pub async fn upload_drives(
    client: &mut ObjlocClient,
    keyframes: &[pb::Keyframe],
    batch: usize,
    log: &mut AckLog,
    mut progress: impl FnMut(usize),
) -> Result<DriveUpload, ClientError> {
    let batch = batch.max(1);
    let mut map_id = client.stats().await?.map_id;
    let mut report = DriveUpload { keyframes: keyframes.len(), ..DriveUpload::default() };
    for k in keyframes {
        if !k.drive.is_empty() && !report.drives.contains(&k.drive) {
            report.drives.push(k.drive.clone());
        }
    }
    let todo: Vec<&pb::Keyframe> = keyframes.iter().filter(|k| !log.has(&map_id, &k.drive, k.id)).collect();
    report.already_acknowledged = keyframes.len() - todo.len();
    let chunks: Vec<&[&pb::Keyframe]> = todo.chunks(batch).collect();
    let io = |e: std::io::Error| ClientError::Encode(format!("the acknowledgement log: {e}"));
    for (i, chunk) in chunks.iter().enumerate() {
        let last = i + 1 == chunks.len();
        let close = if last && report.conflicts.is_empty() { report.drives.clone() } else { Vec::new() };
        let msgs: Vec<pb::Keyframe> = chunk.iter().map(|k| (*k).clone()).collect();
        report.requests += 1;
        match client.upload(msgs.clone(), close.clone()).await {
            Ok(r) => {
                map_id.clone_from(&r.map_id);
                log.record(&map_id, &msgs).map_err(io)?;
                report.stored += u64::from(r.stored);
                report.unchanged += u64::from(r.unchanged);
                report.fused += u64::from(r.fused);
                report.ended |= !close.is_empty();
            }
            Err(ClientError::Server { code: tonic::Code::AlreadyExists, message }) => report.conflicts.push(message),
            Err(e) => return Err(e),
        }
        report.sent += chunk.len();
        progress(chunk.len());
    }
    if chunks.is_empty() && !report.drives.is_empty() {
        // Everything was acknowledged before: end the drives (a no-op for
        // drives that ended then).
        report.requests += 1;
        let r = client.upload(Vec::new(), report.drives.clone()).await?;
        report.fused += u64::from(r.fused);
        report.ended = true;
        map_id = r.map_id;
    }
    report.map_id = map_id;
    Ok(report)
}
