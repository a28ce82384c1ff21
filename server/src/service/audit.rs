//! The append-only audit log of writes: one JSON line per upload or delete,
//! with the actor's token fingerprint (never a token).

use std::io::Write as _;
use std::path::PathBuf;

use super::auth::Actor;

/// `<data_dir>/audit.log`.
pub struct AuditLog {
    path: PathBuf,
}

impl AuditLog {
    /// A log at `path` (created on the first write).
    pub fn new(path: PathBuf) -> AuditLog {
        AuditLog { path }
    }

    /// Appends `{"ts", "actor", "op", "detail"}`. A failure to write is
    /// logged as an error, never hidden, and never fails the write it records
    /// (that write is already durable).
    pub fn record(&self, actor: &Actor, op: &str, detail: serde_json::Value) {
        let ts = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64());
        let line = serde_json::json!({"ts": ts, "actor": actor.0, "op": op, "detail": detail});
        let written = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.path)
            .and_then(|mut f| writeln!(f, "{line}"));
        if let Err(e) = written {
            tracing::error!(path = %self.path.display(), error = %e, "cannot append to the audit log");
        }
        tracing::info!(actor = %actor.0, op, %detail, "audit");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn appends_one_json_line_per_write() {
        let dir = tempfile::tempdir().unwrap();
        let log = AuditLog::new(dir.path().join("audit.log"));
        log.record(&Actor("token:1234abcd".into()), "upload", serde_json::json!({"stored": 3}));
        log.record(&Actor::system("demo"), "delete_tile", serde_json::json!({"tile": "17-1-2"}));
        let text = std::fs::read_to_string(dir.path().join("audit.log")).unwrap();
        let lines: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        assert_eq!(lines.len(), 2);
        assert_eq!(lines[0]["actor"], "token:1234abcd");
        assert_eq!(lines[0]["detail"]["stored"], 3);
        assert_eq!(lines[1]["op"], "delete_tile");
        assert_eq!(lines[1]["actor"], "system:demo");
    }

    #[test]
    fn an_unwritable_log_does_not_panic() {
        let log = AuditLog::new(PathBuf::from("/nonexistent-dir/audit.log"));
        log.record(&Actor::system("test"), "upload", serde_json::json!({}));
    }
}
