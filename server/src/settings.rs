//! Server settings: flags, environment and an optional TOML file override the
//! defaults written once in `impl Default`; `validate` does the sanity checks.

use std::path::PathBuf;

use serde::Deserialize;

/// Everything the server can be told.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Settings {
    /// Folder of the embedded sled store.
    pub data_dir: PathBuf,
    /// gRPC listen address.
    pub grpc_addr: String,
    /// HTTP listen address.
    pub http_addr: String,
    /// Operators' bearer tokens: writes (upload, delete) and every read.
    pub tokens: Vec<String>,
    /// Viewers' bearer tokens: reads only, among them those that follow
    /// vehicles (`/v1/recent`, `/v1/trajectory`, the console's live view),
    /// which need an operator's or a viewer's token always.
    pub viewer_tokens: Vec<String>,
    /// Require a token for reads too.
    pub auth_reads: bool,
    /// Largest request body, bytes.
    pub max_request_bytes: usize,
    /// Largest upload body (HTTP) or message (gRPC), bytes.
    pub max_upload_bytes: usize,
    /// Most objects in one query or keyframe set. Matching prepares an n×n
    /// table per set, so memory and time grow with its square: 512 (1 MiB
    /// of table; real scans give 3–80 objects) rather than registration's
    /// own backstop of 2 000 (16 MiB).
    pub max_objects: usize,
    /// Most keyframes in one upload request.
    pub max_keyframes_per_upload: usize,
    /// A landmark map fuses a named drive when it ends: when an upload says
    /// so (`close_drives`), or after this many seconds without a keyframe of
    /// it. Until then its keyframes are staged, not served.
    pub drive_quiet_s: u64,
    /// Named drives open (staged, not yet fused) at once; an upload that
    /// would open one more is refused until one ends.
    pub max_open_drives: usize,
    /// Keyframes one drive may stage before it ends.
    pub max_keyframes_per_drive: usize,
    /// Named drives one operator token may hold open at once (of
    /// `max_open_drives`): one token's 64 forgotten drives refused every
    /// other token's new drive.
    pub max_open_drives_per_token: usize,
    /// Keyframes one operator token's open drives may stage together.
    pub max_staged_keyframes_per_token: u64,
    /// Localisations admitted at once, running or waiting for a worker (a
    /// client within its share up to twice this); more are refused.
    pub max_in_flight: usize,
    /// A client's share of those (its verified token, else its address;
    /// default a quarter of `max_in_flight`): within it a client is admitted
    /// even when others fill `max_in_flight` (up to twice it in all), beyond
    /// it only into capacity no one else uses. Waiting jobs are served
    /// round-robin by client, on as many workers as cores.
    pub max_in_flight_per_client: Option<usize>,
    /// A localisation of at most this many query objects runs on the async
    /// worker that admitted it (the geometric matcher only); a larger one, or
    /// the learned matcher's, on the blocking pool. The pool's two thread
    /// hand-offs per request cost a quarter of a keyframe answer's CPU
    /// (measured, issue 32), while a scan-sized job is a fraction of a
    /// millisecond: short enough to hold a worker. A large job on the pool
    /// cannot hold the runtime's I/O for long; 0 sends every job there.
    pub inline_max_objects: usize,
    /// Deadline of one localisation, milliseconds.
    pub deadline_ms: u64,
    /// Fix accuracy assumed when the request gives none, metres.
    pub default_accuracy_m: f64,
    /// Keyframes are searched within accuracy + this, metres.
    pub search_margin_m: f64,
    /// Keyframes tried per query, nearest first.
    pub max_keyframes_tried: usize,
    /// Decoded tiles kept in memory, bytes (each map kind's cache; one is
    /// in use).
    pub cache_bytes: u64,
    /// Tiles known to be empty, remembered so that they are not read again
    /// (a few dozen bytes each).
    pub cache_empty_tiles: u64,
    /// A query's search area (its fix's circle, or a landmark region) may
    /// span at most this many tiles; a wider one is refused, naming the
    /// bound (tiles narrow with latitude: 1 km of accuracy is ~110 tiles at
    /// 49° N and ~1 500 at 80°).
    pub max_search_tiles: u64,
    /// Requests per second allowed per client (token fingerprint, else peer
    /// address); 0 turns rate limiting off.
    pub rate_limit_per_s: f64,
    /// Burst allowance of the rate limit, requests.
    pub rate_limit_burst: f64,
    /// Failed authentications allowed per second per peer address after
    /// the burst (0 turns the limit off); a network (/24, /64) gets 8× it.
    /// An address or network past its budget waits, right token or not.
    pub auth_failures_per_s: f64,
    /// Failed authentications a peer may make at once.
    pub auth_failure_burst: f64,
    /// Failed authentications checked and logged per second from all peers
    /// together (burst: 10 s of it; 0 turns the bound off); past it wrong
    /// tokens are refused as rate-limited. A right token is checked before
    /// it: nobody's failures lock an operator out.
    pub auth_failures_total_per_s: f64,
    /// Correspondence search: `geometric` (learning-free), `learned` (the
    /// paper's network on ONNX Runtime) or `hybrid` (learned scores checked by
    /// the geometric consistency graph).
    pub matcher: MatcherKind,
    /// σ of a fix's heading, degrees: an answer whose heading differs from
    /// the fix's by more than 3σ is refused ("heading disagrees").
    pub heading_sigma_deg: f64,
    /// The ONNX Runtime library for the learned matchers (else the search
    /// order of objloc-learned's runtime: ORT_DYLIB_PATH, `.ort/`, the
    /// python3 wheel).
    pub ort_library: Option<PathBuf>,
    /// What a new (empty) store becomes: a `keyframes` or a `landmarks`
    /// map. A store that has a kind keeps it; naming the other kind for it
    /// is a start-up error.
    pub map_kind: Option<MapKind>,
    /// How uploads are fused into a landmark map.
    pub fusion: objloc_core::landmark::FusionParams,
    /// In a landmark map the true position is taken to lie within this many
    /// fix σ of the fix (the correspondence ring and the answer check).
    pub fix_gate_sigmas: f64,
    /// A landmark map: when nothing within the fix's gate is significant,
    /// the search widens around the fix to these gates, metres, in order
    /// (a GNSS in an urban canyon states 3 m and is 15–50 m off). Each
    /// stage needs more support (its tests are counted), is skipped once it
    /// spans more than `max_search_tiles` or the matcher's object bound, and
    /// costs a registration; `[]` trusts the fix.
    pub fix_widening_m: Vec<f64>,
    /// A landmark map: the widest gate a fix's stated accuracy opens,
    /// metres (its `fix_gate_sigmas` × σ capped here; the answer says so). A
    /// fix stating more is no better than the widest widening, and the
    /// region (its cost) is the server's to bound, not the vehicle's to ask.
    pub max_fix_gate_m: f64,
    /// A landmark map: the most query objects × region landmarks one stage
    /// matches (the work grows with both). Past it the query's nearest
    /// objects are used, as many as fit (at least `MIN_OBJECTS_USED`).
    /// 131 072: 128 objects against 1 024 landmarks, 8× a scan's 40 × 400.
    pub max_search_pairs: u64,
    /// The prior share of fixes that lie beyond their gate, in (0, 1]: a
    /// widened answer must be significant at NFA ≤ ε × this (the false-alarm
    /// budget split between the fix's gate and beyond it). 0.01: one fix in
    /// a hundred off by more than 3.5 × what it states — for a Gaussian fix
    /// it would be 0.2 %; multipath in a street canyon makes it more.
    pub fix_outlier_prior: f64,
    /// The geometric matcher's bounds against a landmark region.
    pub region_matcher: objloc_core::registration::GeometricParams,
    /// Query objects beyond this horizontal range are not used against a
    /// landmark map, and the region around the fix reaches this far past
    /// the gate, metres.
    pub landmark_range_m: f64,
    /// An HTTP request's head must arrive within this, ms (and a TLS
    /// handshake, and on the gRPC port the HTTP/2 preface and SETTINGS): a
    /// client holding a connection with half a head, or none, is dropped.
    pub http_header_read_timeout_ms: u64,
    /// A cleartext HTTP/2 connection (gRPC, or h2c on the HTTP port) that
    /// opens no stream for this long is closed, ms (pings alone would keep
    /// it forever; a LocalizeStream sending items slower than this is cut
    /// too). Under TLS the frames are not visible: pings and the counts bound it.
    pub http2_idle_timeout_ms: u64,
    /// A cleartext HTTP/2 connection that opens no stream within this of
    /// its start is closed, ms: a handshake is not a request (4 096
    /// handshaken connections kept alive by pings held every place for the
    /// 5 min of `http2_idle_timeout_ms`).
    pub http2_first_stream_timeout_ms: u64,
    /// An HTTP request's body must arrive within this after its head, ms
    /// (408 `body_timeout` otherwise): a client trickling a body holds no
    /// buffer longer. Size it for the largest upload on the slowest link.
    pub http_body_read_timeout_ms: u64,
    /// Connections open at once, both transports together; more are closed
    /// as they are accepted.
    pub max_connections: usize,
    /// Connections open at once from one IP address (0: no bound; behind a
    /// load balancer every connection has its address).
    pub max_connections_per_client: usize,
    /// Connections open at once from one network, /24 (IPv6: /64) (0: no
    /// bound): 64 addresses of one network hold an eighth of the default
    /// table, not all of it.
    pub max_connections_per_network: usize,
    /// Concurrent gRPC streams (calls) on one HTTP/2 connection.
    pub grpc_max_streams_per_connection: u32,
    /// After a shutdown signal, open connections get this long to finish
    /// their requests, ms; then they are closed.
    pub shutdown_grace_ms: u64,
    /// Localisations the console's list keeps (a ring; 0 keeps none).
    pub recent_localisations: usize,
    /// TLS certificate chain (PEM) for both transports; with `tls_key`.
    pub tls_cert: Option<PathBuf>,
    /// TLS private key (PEM); with `tls_cert`.
    pub tls_key: Option<PathBuf>,
    /// Free space (bytes) a write must leave on the store's disk; below it
    /// uploads are refused with 507 / RESOURCE_EXHAUSTED, nothing written
    /// (deletes still run). Localisation goes on.
    pub min_free_bytes: u64,
    /// NATS servers of a cluster (`nats://HOST:PORT`); empty: this node's
    /// sled store alone is the map (the default). With them, the map is
    /// the JetStream bucket `cluster_bucket` and sled a copy (cluster/).
    pub cluster: Vec<String>,
    /// The bucket's name.
    pub cluster_bucket: String,
    /// JetStream replicas of the bucket when this node creates it (1, or
    /// 3 on a 3-node NATS cluster: an acknowledged write then survives the
    /// loss of any one NATS node).
    pub cluster_replicas: usize,
    /// This node's name in the write lease and NATS (default: host name and port).
    pub cluster_node: Option<String>,
    /// A node more records behind the stream than this is not ready.
    pub cluster_max_lag_records: u64,
    /// A write (lease, journal, records, acknowledgements) must finish within this, ms.
    pub cluster_write_timeout_ms: u64,
    /// A write lease whose holder died is taken over after this, ms.
    pub cluster_lease_ms: u64,
    /// A regional node's cells (`z/x/y`, slippy-map tiles of zoom 0–17):
    /// it follows, serves and stores only the map inside them and takes no
    /// writes (`cluster/region.rs`). Empty: the whole map.
    pub cluster_region: Vec<String>,
}

/// What a map holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize, Default, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum MapKind {
    /// Keyframes (object set + pose); a query registers against one at a time.
    #[default]
    Keyframes,
    /// Fused landmarks; a query registers against the region around its fix.
    Landmarks,
}

impl MapKind {
    /// The name, as in settings and answers.
    pub fn as_str(self) -> &'static str {
        match self {
            MapKind::Keyframes => "keyframes",
            MapKind::Landmarks => "landmarks",
        }
    }

    /// Parses [`MapKind::as_str`].
    pub fn parse(text: &str) -> Option<MapKind> {
        [MapKind::Keyframes, MapKind::Landmarks].into_iter().find(|k| k.as_str() == text)
    }
}

/// Which matcher the server localises with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum MatcherKind {
    /// Signatures + consistency graph + maximum clique.
    #[default]
    Geometric,
    /// The learned network, top-k scores.
    Learned,
    /// Learned scores verified by the consistency graph.
    Hybrid,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            data_dir: PathBuf::from("./objloc-data"),
            grpc_addr: "127.0.0.1:50051".into(),
            http_addr: "127.0.0.1:8080".into(),
            tokens: Vec::new(),
            viewer_tokens: Vec::new(),
            auth_reads: false,
            max_request_bytes: 1 << 20,
            max_upload_bytes: 64 << 20,
            max_objects: 512,
            max_keyframes_per_upload: 10_000,
            // A mapping car's drive is minutes of keyframes; ten minutes
            // without one is a drive that ended (or a link that broke:
            // what arrives later is fused as a continuation).
            drive_quiet_s: 600,
            max_open_drives: 64,
            // 200 km of keyframes at one per metre: a day's drive.
            max_keyframes_per_drive: 200_000,
            max_open_drives_per_token: 16,
            // Five of the longest drives.
            max_staged_keyframes_per_token: 1_000_000,
            max_in_flight: 64,
            max_in_flight_per_client: None,
            // Real scans give 3–80 objects, a kitti00 scan ~30; a 30 m
            // local map about twice that (and more often the pool's).
            inline_max_objects: 64,
            deadline_ms: 2_000,
            default_accuracy_m: 15.0,
            search_margin_m: 5.0,
            max_keyframes_tried: 3,
            cache_bytes: 256 << 20,
            cache_empty_tiles: 65_536,
            max_search_tiles: 256,
            rate_limit_per_s: 0.0,
            rate_limit_burst: 50.0,
            auth_failures_per_s: 1.0,
            auth_failure_burst: 10.0,
            auth_failures_total_per_s: 20.0,
            matcher: MatcherKind::Geometric,
            heading_sigma_deg: 30.0,
            ort_library: None,
            map_kind: None,
            fusion: objloc_core::landmark::FusionParams::default(),
            fix_gate_sigmas: 3.5,
            fix_widening_m: vec![30.0, 100.0],
            max_fix_gate_m: 100.0,
            max_search_pairs: 131_072,
            fix_outlier_prior: 0.01,
            landmark_range_m: objloc_core::landmark::local_map::QUERY_RANGE_M,
            region_matcher: objloc_core::registration::GeometricParams::region(),
            http_header_read_timeout_ms: 10_000,
            http_body_read_timeout_ms: 60_000,
            http2_idle_timeout_ms: 300_000,
            http2_first_stream_timeout_ms: 10_000,
            max_connections: 4_096,
            max_connections_per_client: 64,
            max_connections_per_network: 512,
            grpc_max_streams_per_connection: 64,
            shutdown_grace_ms: 10_000,
            recent_localisations: 200,
            min_free_bytes: crate::store::DEFAULT_MIN_FREE_BYTES,
            cluster: Vec::new(),
            cluster_bucket: "objloc_map".into(),
            cluster_replicas: 1,
            cluster_node: None,
            cluster_max_lag_records: 1000,
            cluster_write_timeout_ms: 5000,
            cluster_lease_ms: 10_000,
            cluster_region: Vec::new(),
            tls_cert: None,
            tls_key: None,
        }
    }
}

impl Settings {
    /// This node's name in a cluster: `cluster_node`, else host and HTTP port.
    pub fn cluster_node_name(&self) -> String {
        self.cluster_node.clone().unwrap_or_else(|| {
            let host = std::fs::read_to_string("/etc/hostname").map(|h| h.trim().to_string()).unwrap_or_default();
            format!("{}:{}", if host.is_empty() { "node" } else { &host }, self.http_addr)
        })
    }

    /// Reads a TOML file over the defaults.
    ///
    /// # Errors
    /// An unreadable file or an unknown/malformed key, named.
    pub fn from_toml_file(path: &std::path::Path) -> Result<Settings, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))
    }

    /// Sanity checks.
    ///
    /// # Errors
    /// The first setting out of range.
    pub fn validate(&self) -> Result<(), String> {
        if !self.cluster.is_empty() {
            if self.cluster_replicas == 0 || self.cluster_write_timeout_ms == 0 || self.cluster_lease_ms == 0 {
                return Err("cluster_replicas, cluster_write_timeout_ms and cluster_lease_ms must be ≥ 1".into());
            }
            if self.cluster_lease_ms <= self.cluster_write_timeout_ms {
                return Err(
                    "cluster_lease_ms must exceed cluster_write_timeout_ms (a write finishes inside its lease)".into(),
                );
            }
        }
        if !self.cluster_region.is_empty() {
            if self.cluster.is_empty() {
                return Err(
                    "cluster_region (--region) needs cluster (--cluster): a region is a part of a shared map".into()
                );
            }
            crate::cluster::region::Region::parse(&self.cluster_region)?;
        }
        if self.max_in_flight_per_client == Some(0) {
            return Err("max_in_flight_per_client must be ≥ 1".into());
        }
        if self.max_in_flight == 0 || self.max_keyframes_tried == 0 || self.max_objects == 0 {
            return Err("max_in_flight, max_keyframes_tried and max_objects must be ≥ 1".into());
        }
        if self.max_open_drives_per_token == 0 || self.max_staged_keyframes_per_token == 0 {
            return Err("max_open_drives_per_token and max_staged_keyframes_per_token must be ≥ 1".into());
        }
        if self.drive_quiet_s == 0 || self.max_open_drives == 0 || self.max_keyframes_per_drive == 0 {
            return Err("drive_quiet_s, max_open_drives and max_keyframes_per_drive must be ≥ 1".into());
        }
        let backstop = objloc_core::registration::RegistrationParams::default().max_objects;
        if self.max_objects > backstop {
            return Err(format!("max_objects must be ≤ {backstop} (registration's own limit)"));
        }
        if self.cache_bytes == 0 || self.max_search_tiles == 0 {
            return Err("cache_bytes and max_search_tiles must be ≥ 1".into());
        }
        if !(self.default_accuracy_m > 0.0 && self.search_margin_m >= 0.0) {
            return Err("default_accuracy_m must be > 0 and search_margin_m ≥ 0".into());
        }
        if !(self.rate_limit_per_s >= 0.0 && self.rate_limit_burst >= 1.0) {
            return Err("rate_limit_per_s must be ≥ 0 and rate_limit_burst ≥ 1".into());
        }
        if !(self.auth_failures_total_per_s >= 0.0 && self.auth_failures_total_per_s.is_finite()) {
            return Err("auth_failures_total_per_s must be ≥ 0".into());
        }
        if !(self.auth_failures_per_s >= 0.0 && self.auth_failure_burst >= 1.0) {
            return Err("auth_failures_per_s must be ≥ 0 and auth_failure_burst ≥ 1".into());
        }
        if !(self.heading_sigma_deg.is_finite() && self.heading_sigma_deg > 0.0) {
            return Err("heading_sigma_deg must be > 0".into());
        }
        if self.max_request_bytes == 0 || self.max_upload_bytes == 0 {
            return Err("max_request_bytes and max_upload_bytes must be ≥ 1".into());
        }
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(self.fix_gate_sigmas) || !positive(self.landmark_range_m) {
            return Err("fix_gate_sigmas and landmark_range_m must be > 0".into());
        }
        if !(positive(self.max_fix_gate_m) && self.max_fix_gate_m <= 1_000.0) || self.max_search_pairs < 1_024 {
            return Err("max_fix_gate_m must be in (0, 1000] m and max_search_pairs ≥ 1024".into());
        }
        if self.fix_widening_m.len() > 8 || !self.fix_widening_m.iter().all(|w| positive(*w) && *w <= 1_000.0) {
            return Err("fix_widening_m: at most 8 gates, each > 0 and ≤ 1000 m".into());
        }
        if !(self.fix_outlier_prior > 0.0 && self.fix_outlier_prior <= 1.0) {
            return Err("fix_outlier_prior must be in (0, 1]".into());
        }
        self.fusion.validate()?;
        if !(0.0..=45.0).contains(&self.region_matcher.max_tilt_deg) {
            return Err("region_matcher.max_tilt_deg must be in [0, 45]".into());
        }
        if self.http_header_read_timeout_ms == 0 || self.http_body_read_timeout_ms == 0 {
            return Err("http_header_read_timeout_ms and http_body_read_timeout_ms must be ≥ 1".into());
        }
        if self.max_connections == 0 || self.grpc_max_streams_per_connection == 0 {
            return Err("max_connections and grpc_max_streams_per_connection must be ≥ 1".into());
        }
        if self.tls_cert.is_some() != self.tls_key.is_some() {
            return Err("tls_cert and tls_key go together: give both or neither".into());
        }
        if self.tokens.iter().chain(&self.viewer_tokens).any(|t| t.len() < 8) {
            return Err("tokens (operators' and viewers') must be at least 8 characters".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_deployed_settings_file_reads_and_validates() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/objloc.toml");
        let s = Settings::from_toml_file(&path).unwrap();
        s.validate().unwrap();
        assert_eq!(s.map_kind, Some(MapKind::Landmarks));
        let bad: Result<Settings, _> = toml::from_str("[fusion]\nmin_observations = 0\n");
        assert!(bad.unwrap().validate().unwrap_err().contains("min_observations"));
        let bad: Result<Settings, _> = toml::from_str("[fusion.viewpoint]\ngain = 2.0\n");
        assert!(bad.unwrap().validate().unwrap_err().contains("gain"));
        let bad: Result<Settings, _> = toml::from_str("[region_matcher]\nmax_tilt_deg = 90.0\n");
        assert!(bad.unwrap().validate().unwrap_err().contains("max_tilt_deg"));
    }

    #[test]
    fn the_cluster_manifests_settings_read_and_validate() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/k8s/cluster/objloc-cluster.yaml");
        let yaml = std::fs::read_to_string(path).unwrap();
        // The ConfigMap's objloc.toml: the indented block after its key.
        let block: String = yaml
            .split("objloc.toml: |\n")
            .nth(1)
            .unwrap()
            .lines()
            .take_while(|l| l.starts_with("    "))
            .map(|l| format!("{}\n", &l[4..]))
            .collect();
        let s: Settings = toml::from_str(&block).unwrap();
        s.validate().unwrap();
        assert_eq!(s.cluster, vec!["nats://nats:4222".to_string()]);
        assert_eq!(s.cluster_replicas, 3);
        let bad = Settings { cluster_lease_ms: 1000, ..s };
        assert!(bad.validate().unwrap_err().contains("cluster_lease_ms"));
    }
}
