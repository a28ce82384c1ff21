//! HTTP (axum): the routes fixed in DESIGN.md; each handler converts, calls
//! the service, converts back. Errors are JSON `{"error": kind, "message": …}`.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

use axum::body::Bytes;
use axum::extract::{ConnectInfo, DefaultBodyLimit, Path, Query, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use metrics_exporter_prometheus::PrometheusHandle;
use serde::Deserialize;

use objloc_core::extract::ExtractParams;

use crate::convert;
use crate::error::ServiceError;
use crate::service::{client_key, Fix, KeyframeInput, LocalizeInput, Service};
use crate::tiles::TileKey;

/// Shared state of the HTTP routes.
#[derive(Clone)]
pub struct HttpState {
    /// The service.
    pub service: Arc<Service>,
    /// Prometheus renderer.
    pub metrics: PrometheusHandle,
}

impl IntoResponse for ServiceError {
    fn into_response(self) -> Response {
        (self.http_status(), Json(serde_json::json!({"error": self.kind(), "message": self.to_string()})))
            .into_response()
    }
}

fn authorization(h: &HeaderMap) -> Option<&str> {
    h.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok())
}

fn observe(route: &'static str, start: Instant, status: StatusCode) {
    let outcome = if status.is_success() { "ok" } else { "error" };
    metrics::counter!("objloc_requests_total", "transport" => "http", "route" => route, "outcome" => outcome)
        .increment(1);
    metrics::histogram!("objloc_request_seconds", "transport" => "http", "route" => route)
        .record(start.elapsed().as_secs_f64());
}

/// Runs every request inside a span carrying its request id (the client's
/// `x-request-id`, else a new one), so each log line of the request names it;
/// the id is echoed in the response's `x-request-id`.
async fn request_span(req: axum::extract::Request, next: axum::middleware::Next) -> Response {
    use tracing::Instrument as _;
    let id = crate::service::request_id_or_new(req.headers().get(REQUEST_ID).and_then(|v| v.to_str().ok()));
    let span = tracing::info_span!("http", method = %req.method(), path = %req.uri().path(), request_id = %id);
    let mut response = next.run(req).instrument(span).await;
    if let Ok(v) = header::HeaderValue::from_str(&id) {
        response.headers_mut().insert(REQUEST_ID, v);
    }
    response
}

/// Header naming a request in logs (both transports).
pub const REQUEST_ID: &str = "x-request-id";

/// The router.
pub fn router(state: HttpState) -> Router {
    let limit = state.service.settings().max_request_bytes;
    Router::new()
        .route("/v1/localize", post(localize))
        .route("/v1/keyframes", post(upload))
        .route("/v1/tiles", get(list_tiles))
        .route("/v1/tiles/{key}", get(get_tile).delete(delete_tile))
        .route("/healthz", get(|| async { "ok" }))
        .route("/readyz", get(ready))
        .route("/metrics", get(render_metrics))
        .route("/openapi.json", get(|| async { Json(crate::openapi::document()) }))
        .layer(DefaultBodyLimit::max(limit))
        .layer(axum::middleware::from_fn(request_span))
        .with_state(state)
}

/// One object of a JSON request.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JsonObject {
    x: f64,
    y: f64,
    z: f64,
    /// SemanticKITTI id.
    class: u16,
}

/// JSON body of `POST /v1/localize`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JsonLocalize {
    lat: f64,
    lon: f64,
    accuracy_m: Option<f64>,
    heading_deg: Option<f64>,
    #[serde(default)]
    request_id: String,
    timestamp_ns: Option<i64>,
    /// 16 hex digits (see the proto's `extraction_fingerprint`).
    extraction_fingerprint: Option<String>,
    objects: Vec<JsonObject>,
}

/// An extraction fingerprint in its text form: 16 hex digits.
fn parse_fingerprint(text: Option<&str>) -> Result<Option<u64>, ServiceError> {
    text.map(ExtractParams::parse_fingerprint).transpose().map_err(ServiceError::InvalidArgument)
}

fn json_set(service: &Service, objects: &[JsonObject]) -> Result<objloc_core::ObjectSet, ServiceError> {
    let raw: Vec<([f64; 3], u16)> = objects.iter().map(|o| ([o.x, o.y, o.z], o.class)).collect();
    service.objects_from_json(&raw)
}

fn parse_query_f64(q: &HashMap<String, String>, key: &str) -> Result<Option<f64>, ServiceError> {
    q.get(key)
        .map(|v| {
            v.parse::<f64>()
                .map_err(|_| ServiceError::InvalidArgument(format!("query parameter {key} = '{v}' is not a number")))
        })
        .transpose()
}

async fn localize(
    State(s): State<HttpState>,
    ConnectInfo(peer): ConnectInfo<std::net::SocketAddr>,
    headers: HeaderMap,
    Query(q): Query<HashMap<String, String>>,
    body: Bytes,
) -> Response {
    let start = Instant::now();
    let client = client_key(authorization(&headers), Some(peer));
    let r = localize_inner(&s, &headers, &q, &body, start, client).await;
    let resp = match r {
        Ok(v) => (StatusCode::OK, Json(v)).into_response(),
        Err(e) => e.into_response(),
    };
    observe("localize", start, resp.status());
    resp
}

async fn localize_inner(
    s: &HttpState,
    headers: &HeaderMap,
    q: &HashMap<String, String>,
    body: &[u8],
    start: Instant,
    client: String,
) -> Result<serde_json::Value, ServiceError> {
    s.service.authorize_read(authorization(headers))?;
    let content_type = headers.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("");
    let input = if content_type.starts_with("application/octet-stream") {
        let lat = parse_query_f64(q, "lat")?
            .ok_or_else(|| ServiceError::InvalidArgument("missing query parameter lat".into()))?;
        let lon = parse_query_f64(q, "lon")?
            .ok_or_else(|| ServiceError::InvalidArgument("missing query parameter lon".into()))?;
        LocalizeInput {
            objects: s.service.decode_objects(body)?,
            fix: Fix {
                lat,
                lon,
                accuracy_m: parse_query_f64(q, "accuracy_m")?,
                heading_deg: parse_query_f64(q, "heading_deg")?,
            },
            request_id: q.get("request_id").cloned().unwrap_or_default(),
            timestamp_ns: None,
            extraction_fingerprint: parse_fingerprint(q.get("extraction_fingerprint").map(String::as_str))?,
            decode_ms: start.elapsed().as_secs_f64() * 1e3,
            client,
            prior: None,
        }
    } else if content_type.starts_with("application/json") {
        let req: JsonLocalize =
            serde_json::from_slice(body).map_err(|e| ServiceError::InvalidArgument(format!("JSON body: {e}")))?;
        LocalizeInput {
            objects: json_set(&s.service, &req.objects)?,
            fix: Fix { lat: req.lat, lon: req.lon, accuracy_m: req.accuracy_m, heading_deg: req.heading_deg },
            request_id: req.request_id,
            timestamp_ns: req.timestamp_ns,
            extraction_fingerprint: parse_fingerprint(req.extraction_fingerprint.as_deref())?,
            decode_ms: start.elapsed().as_secs_f64() * 1e3,
            client,
            prior: None,
        }
    } else {
        return Err(ServiceError::InvalidArgument(format!(
            "Content-Type '{content_type}': use application/json or application/octet-stream"
        )));
    };
    let answer = s.service.localize(input).await?;
    Ok(convert::localize_json(&answer, start.elapsed().as_secs_f64() * 1e3))
}

/// One keyframe of `POST /v1/keyframes`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JsonKeyframe {
    id: u64,
    lat: f64,
    lon: f64,
    height_m: f64,
    /// Rotation ENU-from-LiDAR, (w, x, y, z).
    q_wxyz: [f64; 4],
    /// 16 hex digits (see the proto's `extraction_fingerprint`).
    extraction_fingerprint: Option<String>,
    objects: Vec<JsonObject>,
}

/// Body of `POST /v1/keyframes`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JsonUpload {
    keyframes: Vec<JsonKeyframe>,
}

async fn upload(State(s): State<HttpState>, headers: HeaderMap, body: Bytes) -> Response {
    let start = Instant::now();
    let r: Result<_, ServiceError> = async {
        let actor = s.service.authorize_write(authorization(&headers))?;
        let req: JsonUpload =
            serde_json::from_slice(&body).map_err(|e| ServiceError::InvalidArgument(format!("JSON body: {e}")))?;
        let mut kfs = Vec::with_capacity(req.keyframes.len());
        for k in &req.keyframes {
            let set = json_set(&s.service, &k.objects)
                .map_err(|e| ServiceError::InvalidArgument(format!("keyframe {}: {e}", k.id)))?;
            let objects = objloc_core::codec::encode(&set, objloc_core::codec::Codec::Wire13)
                .map_err(|e| ServiceError::InvalidArgument(format!("keyframe {}: {e}", k.id)))?;
            kfs.push(KeyframeInput {
                id: k.id,
                objects,
                lat: k.lat,
                lon: k.lon,
                height_m: k.height_m,
                q_wxyz: k.q_wxyz,
                extraction_fingerprint: parse_fingerprint(k.extraction_fingerprint.as_deref())?,
            });
        }
        s.service.upload(&actor, kfs).await
    }
    .await;
    let resp = match r {
        Ok(o) => {
            Json(serde_json::json!({"stored": o.stored, "unchanged": o.unchanged, "acknowledged": o.acknowledged}))
                .into_response()
        }
        Err(e) => e.into_response(),
    };
    observe("upload", start, resp.status());
    resp
}

async fn list_tiles(State(s): State<HttpState>, headers: HeaderMap) -> Result<Json<serde_json::Value>, ServiceError> {
    s.service.authorize_read(authorization(&headers))?;
    let tiles: Vec<_> = s
        .service
        .tiles()?
        .iter()
        .map(|t| {
            let (lat, lon) = t.key.centre();
            serde_json::json!({"key": t.key.to_string(), "keyframes": t.keyframes, "bytes": t.bytes, "lat": lat, "lon": lon})
        })
        .collect();
    Ok(Json(serde_json::json!({"tiles": tiles})))
}

async fn get_tile(
    State(s): State<HttpState>,
    headers: HeaderMap,
    Path(key): Path<String>,
) -> Result<Json<serde_json::Value>, ServiceError> {
    s.service.authorize_read(authorization(&headers))?;
    let key = TileKey::parse(&key).map_err(ServiceError::InvalidArgument)?;
    let (stats, kfs) = s.service.tile(key)?;
    let (lat, lon) = key.centre();
    let kfs: Vec<_> = kfs
        .iter()
        .map(|k| {
            let summary = convert::keyframe_summary(k);
            serde_json::json!({"id": k.id, "lat": k.lat, "lon": k.lon, "objects": summary.objects, "t_tile_from_keyframe": summary.t_tile_from_keyframe})
        })
        .collect();
    Ok(Json(
        serde_json::json!({"key": key.to_string(), "keyframes": stats.keyframes, "bytes": stats.bytes, "lat": lat, "lon": lon, "keyframe_list": kfs}),
    ))
}

async fn delete_tile(
    State(s): State<HttpState>,
    headers: HeaderMap,
    Path(key): Path<String>,
) -> Result<Json<serde_json::Value>, ServiceError> {
    let actor = s.service.authorize_write(authorization(&headers))?;
    let key = TileKey::parse(&key).map_err(ServiceError::InvalidArgument)?;
    let deleted = s.service.delete_tile(&actor, key)?;
    Ok(Json(serde_json::json!({"deleted": deleted})))
}

async fn ready(State(s): State<HttpState>) -> Response {
    match s.service.stats() {
        Ok(st) => {
            Json(serde_json::json!({"ready": true, "keyframes": st.keyframes, "tiles": st.tiles})).into_response()
        }
        Err(e) => (StatusCode::SERVICE_UNAVAILABLE, e.to_string()).into_response(),
    }
}

async fn render_metrics(State(s): State<HttpState>) -> Response {
    let _ = s.service.stats(); // refresh the store gauges
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], s.metrics.render()).into_response()
}
