//! objloc-client: a typed gRPC client for vehicles and operators. Calls carry
//! a deadline; idempotent calls (localise, upload of whole batches, reads)
//! are retried with exponential backoff on transient failures; errors carry
//! the server's reason.

pub mod upload;

pub use objloc_core::landmark::local_map::{self, LocalMap};

use std::time::Duration;

use objloc_core::codec::{encode, Codec};
use objloc_core::ObjectSet;
use objloc_proto::v1 as pb;
use objloc_proto::v1::localizer_client::LocalizerClient;
use objloc_proto::v1::map_admin_client::MapAdminClient;
use prost::Message;
use tonic::transport::{Channel, Endpoint};

/// Client failures.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The server could not be reached.
    #[error("cannot reach the server: {0}")]
    Connect(String),
    /// The server refused or failed the call.
    #[error("server said {code:?}: {message}")]
    Server {
        /// gRPC code.
        code: tonic::Code,
        /// The server's message.
        message: String,
    },
    /// The set could not be encoded.
    #[error("cannot encode the object set: {0}")]
    Encode(String),
    /// The server's answer does not decode.
    #[error("the server's answer does not decode: {0}")]
    BadAnswer(String),
}

impl From<tonic::Status> for ClientError {
    fn from(s: tonic::Status) -> Self {
        ClientError::Server { code: s.code(), message: s.message().to_string() }
    }
}

fn transient(code: tonic::Code) -> bool {
    matches!(code, tonic::Code::Unavailable | tonic::Code::ResourceExhausted | tonic::Code::DeadlineExceeded)
}

/// The protocol's form of a local map's window.
pub fn window_message(w: &objloc_core::landmark::Window) -> pb::QueryWindow {
    pb::QueryWindow { window_m: w.window_m, scans: w.scans, odometry_sigma_pct: w.odometry_sigma_pct }
}

/// A connection to one objloc server.
#[derive(Clone)]
pub struct ObjlocClient {
    localizer: LocalizerClient<Channel>,
    admin: MapAdminClient<Channel>,
    token: Option<String>,
    /// Retries of an idempotent call after the first attempt.
    pub retries: u32,
}

/// A localisation answer with what it cost on the wire.
pub struct Answer {
    /// The server's response (with `compact_answer`: only `compact` is set).
    pub response: pb::LocalizeResponse,
    /// The compact answer, decoded, when the request asked for it.
    pub compact: Option<objloc_core::codec::answer::CompactAnswer>,
    /// Bytes of the request message on the wire (protobuf + 5-byte gRPC frame).
    pub request_bytes: usize,
    /// Bytes of the response message (protobuf + 5-byte frame).
    pub response_bytes: usize,
}

impl ObjlocClient {
    /// Connects to `url` (the gRPC endpoint, e.g. `http://127.0.0.1:50051`).
    ///
    /// # Errors
    /// A bad URL or an unreachable server.
    pub async fn connect(url: &str, deadline: Duration) -> Result<ObjlocClient, ClientError> {
        let channel = Endpoint::from_shared(url.to_string())
            .map_err(|e| ClientError::Connect(format!("{url}: {e}")))?
            .timeout(deadline)
            .tcp_nodelay(true)
            .connect_timeout(Duration::from_secs(5))
            .connect()
            .await
            .map_err(|e| ClientError::Connect(format!("{url}: {e}")))?;
        Ok(ObjlocClient {
            localizer: LocalizerClient::new(channel.clone()),
            admin: MapAdminClient::new(channel),
            token: None,
            retries: 3,
        })
    }

    /// Uses `token` for writes.
    pub fn with_token(mut self, token: impl Into<String>) -> Self {
        self.token = Some(token.into());
        self
    }

    fn authed<T>(&self, msg: T) -> tonic::Request<T> {
        let mut r = tonic::Request::new(msg);
        if let Some(t) = &self.token {
            if let Ok(v) = format!("Bearer {t}").parse() {
                r.metadata_mut().insert("authorization", v);
            }
        }
        r
    }

    /// The request message for `set` at `fix`.
    ///
    /// # Errors
    /// A set that cannot be encoded (NaN, out of range…).
    pub fn localize_request(
        set: &ObjectSet,
        codec: Codec,
        fix: pb::GpsFix,
        request_id: String,
    ) -> Result<pb::LocalizeRequest, ClientError> {
        let payload = encode(set, codec).map_err(|e| ClientError::Encode(e.to_string()))?;
        Ok(pb::LocalizeRequest {
            objects: Some(pb::ObjectSet { payload: payload.into() }),
            fix: Some(fix),
            request_id,
            timestamp_ns: None,
            extraction_fingerprint: None,
            compact_answer: false,
            attitude: None,
            window: None,
            odometry: None,
            return_matches: false,
        })
    }

    /// The request message for a local map's query at `fix`: its fused set
    /// and the window it was built from (the answer is the latest scan's pose).
    ///
    /// # Errors
    /// A set that cannot be encoded.
    pub fn local_map_request(
        map: &LocalMap,
        codec: Codec,
        fix: pb::GpsFix,
        request_id: String,
    ) -> Result<pb::LocalizeRequest, ClientError> {
        let mut req = Self::localize_request(&map.query(), codec, fix, request_id)?;
        req.window = Some(window_message(&map.window()));
        Ok(req)
    }

    /// Localises; retried with backoff on transient failures.
    ///
    /// # Errors
    /// The server's refusal, or exhausted retries.
    pub async fn localize(&mut self, req: pb::LocalizeRequest) -> Result<Answer, ClientError> {
        let request_bytes = req.encoded_len() + 5;
        let mut backoff = Duration::from_millis(20);
        let mut attempt = 0;
        loop {
            match self.localizer.localize(self.authed(req.clone())).await {
                Ok(r) => {
                    let response = r.into_inner();
                    let response_bytes = response.encoded_len() + 5;
                    let compact = if req.compact_answer {
                        Some(
                            objloc_core::codec::answer::decode_answer(&response.compact)
                                .map_err(|e| ClientError::BadAnswer(e.to_string()))?,
                        )
                    } else {
                        None
                    };
                    return Ok(Answer { response, compact, request_bytes, response_bytes });
                }
                Err(s) if transient(s.code()) && attempt < self.retries => {
                    attempt += 1;
                    tokio::time::sleep(backoff).await;
                    backoff *= 2;
                }
                Err(s) => return Err(s.into()),
            }
        }
    }

    /// Uploads keyframes in one atomic request, then ends the drives
    /// `close_drives` names (retried: uploads are idempotent). An upload
    /// that is a whole drive names its drive; see [`upload::upload_drives`]
    /// for a drive in batches, resumable.
    ///
    /// # Errors
    /// The server's refusal (e.g. a wrong token, a conflict), or exhausted retries.
    pub async fn upload(
        &mut self,
        keyframes: Vec<pb::Keyframe>,
        close_drives: Vec<String>,
    ) -> Result<pb::UploadResponse, ClientError> {
        let mut backoff = Duration::from_millis(50);
        let mut attempt = 0;
        loop {
            let msg = pb::UploadRequest { keyframes: keyframes.clone(), close_drives: close_drives.clone() };
            let req = self.authed(futures::stream::iter(vec![msg]));
            match self.admin.upload_keyframes(req).await {
                Ok(r) => return Ok(r.into_inner()),
                Err(s) if transient(s.code()) && attempt < self.retries => {
                    attempt += 1;
                    tokio::time::sleep(backoff).await;
                    backoff *= 2;
                }
                Err(s) => return Err(s.into()),
            }
        }
    }

    /// Opens a `LocalizeStream`: requests go one by one, each answered in
    /// order; an item with `odometry` is added to the window the server
    /// keeps for the stream (the answer is that scan's pose). Not retried: a
    /// stream's window is the server's state.
    ///
    /// # Errors
    /// The server's refusal to open it (e.g. a wrong token).
    pub async fn open_stream(&mut self) -> Result<LocalizeStream, ClientError> {
        // A small buffer: the stream waits for each answer before the next request anyway.
        let (requests, rx) = futures::channel::mpsc::channel(4);
        let answers = self.localizer.localize_stream(self.authed(rx)).await?.into_inner();
        Ok(LocalizeStream { requests, answers })
    }

    /// Map totals.
    ///
    /// # Errors
    /// The server's refusal.
    pub async fn stats(&mut self) -> Result<pb::StatsResponse, ClientError> {
        Ok(self.admin.stats(self.authed(pb::StatsRequest {})).await?.into_inner())
    }
}

/// An open `LocalizeStream` (see [`ObjlocClient::open_stream`]).
pub struct LocalizeStream {
    requests: futures::channel::mpsc::Sender<pb::LocalizeRequest>,
    answers: tonic::Streaming<pb::LocalizeResponse>,
}

impl LocalizeStream {
    /// Sends one request and waits for its answer. An item the server
    /// refused comes back as an answer with `error` set (the stream goes on).
    ///
    /// # Errors
    /// The stream ended or failed.
    pub async fn localize(&mut self, req: pb::LocalizeRequest) -> Result<pb::LocalizeResponse, ClientError> {
        use futures::SinkExt;
        self.requests
            .send(req)
            .await
            .map_err(|_| ClientError::Connect("the stream is closed (the server ended it)".into()))?;
        self.answers.message().await?.ok_or_else(|| ClientError::BadAnswer("the server ended the stream".into()))
    }
}

/// The wire form of an uploaded keyframe.
pub fn keyframe_message(k: &objloc_core::keyframe::KeyframeUpload) -> pb::Keyframe {
    pb::Keyframe {
        drive: k.drive.clone(),
        id: k.id,
        objects: Some(pb::ObjectSet { payload: k.objects.clone().into() }),
        lat: k.lat,
        lon: k.lon,
        height_m: k.height_m,
        qw: k.q_wxyz[0],
        qx: k.q_wxyz[1],
        qy: k.q_wxyz[2],
        qz: k.q_wxyz[3],
        extraction_fingerprint: k.extraction_fingerprint,
    }
}
