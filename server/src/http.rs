//! HTTP (axum): the routes fixed in the design notes; each handler converts
//! the request into the service's terms, calls it, and converts back.
//! Errors are JSON `{"error": kind, "message": …}` (error.rs); every route
//! is timed and counted by one middleware (`observe_route`).

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::{Body, Bytes};
use axum::extract::{ConnectInfo, DefaultBodyLimit, MatchedPath, Path, Query, Request, State};
use axum::http::{header, HeaderMap};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use metrics_exporter_prometheus::PrometheusHandle;
use objloc_core::codec::answer::{encode_answer, ANSWER_CONTENT_TYPE};
use objloc_core::extract::ExtractParams;

use crate::error::ServiceError;
use crate::json::{
    AbortedJson, DeletedJson, LocalizeBody, LocalizeJson, ReadyJson, TileDetailJson, TileJson, TileListJson,
    UploadBody, UploadJson,
};
use crate::service::observe::{self, REQUEST_ID};
use crate::service::{
    validate, Attitude, Caller, Fix, KeyframeRequest, LocalizeRequest, ObjectsPayload, QueryWindow, Service,
};
use crate::settings::Settings;

/// Shared state of the HTTP routes.
#[derive(Clone)]
pub struct HttpState {
    /// The service.
    pub service: Arc<Service>,
    /// Prometheus renderer.
    pub metrics: PrometheusHandle,
}

/// The router.
pub fn router(state: HttpState) -> Router {
    Router::new()
        .route("/v1/localize", post(localize))
        .route("/v1/keyframes", post(upload))
        .route("/v1/tiles", get(list_tiles))
        .route("/v1/tiles/{key}", get(get_tile).delete(delete_tile))
        .route("/v1/drives/{name}", axum::routing::delete(abort_drive))
        .route("/healthz", get(healthz))
        .route("/readyz", get(ready))
        .route("/metrics", get(render_metrics))
        .route("/openapi.json", get(openapi))
        .merge(crate::console::routes())
        // Bodies are read by `read_body` against the service's limit, so an
        // oversized one gets the JSON error shape like every other error.
        .layer(DefaultBodyLimit::disable())
        .layer(axum::middleware::from_fn(observe_route))
        .layer(axum::middleware::from_fn(request_span))
        .with_state(state)
}

/// Times and counts every route (the one observe wrapper of HTTP).
async fn observe_route(path: Option<MatchedPath>, req: Request, next: Next) -> Response {
    let start = Instant::now();
    let route = path.as_ref().map_or("unmatched", MatchedPath::as_str).to_string();
    let response = next.run(req).await;
    observe::record("http", &route, response.status().is_success(), start.elapsed());
    response
}

/// Runs every request inside a span carrying its request id (the client's
/// `x-request-id`, else a new one), so each log line of the request names it;
/// the id is echoed in the response's `x-request-id`.
async fn request_span(req: Request, next: Next) -> Response {
    use tracing::Instrument as _;
    let id = observe::request_id_or_new(req.headers().get(REQUEST_ID).and_then(|v| v.to_str().ok()));
    let span = tracing::info_span!("http", method = %req.method(), path = %req.uri().path(), request_id = %id);
    let mut response = next.run(req).instrument(span).await;
    if let Ok(v) = header::HeaderValue::from_str(&id) {
        response.headers_mut().insert(REQUEST_ID, v);
    }
    response
}

pub(crate) fn caller(headers: &HeaderMap, peer: Option<SocketAddr>) -> Caller {
    Caller { authorization: headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()).map(str::to_string), peer }
}

/// The body, refused past `limit` bytes without reading further, or when it
/// has not all arrived within `http_body_read_timeout_ms`.
async fn read_body(body: Body, limit: usize, settings: &Settings) -> Result<Bytes, ServiceError> {
    let timeout = settings.http_body_read_timeout_ms;
    // `to_bytes` stops reading at `limit`: the body's real size is unknown
    // then, at least one byte more.
    match tokio::time::timeout(Duration::from_millis(timeout), axum::body::to_bytes(body, limit)).await {
        Ok(read) => read.map_err(|_| ServiceError::TooLarge { size: limit + 1, limit }),
        Err(_) => {
            metrics::counter!("objloc_body_timeouts_total").increment(1);
            Err(ServiceError::BodyTimeout(timeout))
        }
    }
}

fn json_body<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, ServiceError> {
    serde_json::from_slice(bytes).map_err(|e| ServiceError::InvalidArgument(format!("JSON body: {e}")))
}

/// An extraction fingerprint in its text form: 16 hex digits.
fn fingerprint(text: Option<&str>) -> Result<Option<u64>, ServiceError> {
    text.map(ExtractParams::parse_fingerprint).transpose().map_err(ServiceError::InvalidArgument)
}

fn query_f64(q: &HashMap<String, String>, key: &str) -> Result<Option<f64>, ServiceError> {
    q.get(key)
        .map(|v| {
            v.parse::<f64>()
                .map_err(|_| ServiceError::InvalidArgument(format!("query parameter {key} = '{v}' is not a number")))
        })
        .transpose()
}

/// Query parameters of `POST /v1/localize`: the fix of an
/// `application/octet-stream` body (`lat` and `lon` required there). With a
/// JSON body (which carries its own fix) they are checked the same way and
/// otherwise ignored.
#[derive(utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[allow(dead_code)] // documents the parameters; read from a map to name bad values
struct LocalizeParams {
    /// WGS84 degrees (octet-stream bodies: required).
    #[param(schema_with = crate::schema::latitude)]
    lat: Option<f64>,
    /// WGS84 degrees (octet-stream bodies: required).
    #[param(schema_with = crate::schema::longitude)]
    lon: Option<f64>,
    /// Fix accuracy (1σ), metres.
    #[param(schema_with = crate::schema::accuracy)]
    accuracy_m: Option<f64>,
    /// Compass heading, degrees clockwise from north.
    #[param(schema_with = crate::schema::heading)]
    heading_deg: Option<f64>,
    /// Echoed in the answer.
    request_id: Option<String>,
    /// 16 hex digits.
    #[param(schema_with = crate::schema::fingerprint)]
    extraction_fingerprint: Option<String>,
    /// The vehicle's roll, degrees (with `pitch_deg`; ±45).
    #[param(schema_with = crate::schema::attitude_angle)]
    roll_deg: Option<f64>,
    /// The vehicle's pitch, degrees (with `roll_deg`; ±45).
    #[param(schema_with = crate::schema::attitude_angle)]
    pitch_deg: Option<f64>,
    /// 1σ of roll and pitch, degrees ([0.005, 10]; default 0.5).
    #[param(schema_with = crate::schema::attitude_sigma)]
    attitude_sigma_deg: Option<f64>,
    /// A local-map query: the travel its scans span, metres ((0, 200]; with
    /// `window_scans`).
    #[param(schema_with = crate::schema::window_m_param)]
    window_m: Option<f64>,
    /// A local-map query: the scans fused (≥ 1; with `window_m`).
    #[param(schema_with = crate::schema::scans_param)]
    window_scans: Option<u32>,
    /// A local-map query: its odometry's error, % of distance ([0, 10]; default 1).
    #[param(schema_with = crate::schema::odometry_pct)]
    odometry_sigma_pct: Option<f64>,
    /// Answer with the map landmarks the pose matched (`matches`; landmark maps).
    return_matches: Option<bool>,
}

/// The fix, request id and fingerprint of a query string, each checked.
struct QueryFix {
    lat: Option<f64>,
    lon: Option<f64>,
    accuracy_m: Option<f64>,
    heading_deg: Option<f64>,
    request_id: String,
    extraction_fingerprint: Option<u64>,
    attitude: Option<Attitude>,
    window: Option<QueryWindow>,
    return_matches: Option<bool>,
}

fn query_fix(q: &HashMap<String, String>) -> Result<QueryFix, ServiceError> {
    let f = QueryFix {
        lat: query_f64(q, "lat")?,
        lon: query_f64(q, "lon")?,
        accuracy_m: query_f64(q, "accuracy_m")?,
        heading_deg: query_f64(q, "heading_deg")?,
        request_id: q.get("request_id").cloned().unwrap_or_default(),
        extraction_fingerprint: fingerprint(q.get("extraction_fingerprint").map(String::as_str))?,
        attitude: validate::attitude_parts(
            query_f64(q, "roll_deg")?,
            query_f64(q, "pitch_deg")?,
            query_f64(q, "attitude_sigma_deg")?,
        )?,
        window: validate::window_parts(
            query_f64(q, "window_m")?,
            query_f64(q, "window_scans")?,
            query_f64(q, "odometry_sigma_pct")?,
        )?,
        return_matches: match q.get("return_matches").map(String::as_str) {
            None => None,
            Some("true") => Some(true),
            Some("false") => Some(false),
            Some(other) => {
                return Err(ServiceError::InvalidArgument(format!("return_matches={other:?}: true or false")))
            }
        },
    };
    validate::fix_parts(f.lat, f.lon, f.accuracy_m, f.heading_deg)?;
    Ok(f)
}

/// The request from an octet-stream body and the fix in the query string.
fn octet_request(q: QueryFix, body: Bytes) -> Result<LocalizeRequest, ServiceError> {
    let missing = |key: &str| ServiceError::InvalidArgument(format!("missing query parameter {key}"));
    Ok(LocalizeRequest {
        fix: Some(Fix {
            lat: q.lat.ok_or_else(|| missing("lat"))?,
            lon: q.lon.ok_or_else(|| missing("lon"))?,
            accuracy_m: q.accuracy_m,
            heading_deg: q.heading_deg,
        }),
        objects: ObjectsPayload::Encoded(body),
        request_id: q.request_id,
        timestamp_ns: None,
        extraction_fingerprint: q.extraction_fingerprint,
        prior: None,
        attitude: q.attitude,
        window: q.window,
        odometry: None,
        return_matches: q.return_matches.unwrap_or(false),
    })
}

fn json_request(b: LocalizeBody) -> Result<LocalizeRequest, ServiceError> {
    Ok(LocalizeRequest {
        fix: Some(Fix { lat: b.lat, lon: b.lon, accuracy_m: b.accuracy_m, heading_deg: b.heading_deg }),
        extraction_fingerprint: fingerprint(b.extraction_fingerprint.as_deref())?,
        objects: ObjectsPayload::Json(b.objects),
        request_id: b.request_id,
        timestamp_ns: b.timestamp_ns,
        prior: None,
        attitude: validate::attitude_parts(b.roll_deg, b.pitch_deg, b.attitude_sigma_deg)?,
        window: b.window.map(QueryWindow::from),
        odometry: None,
        return_matches: b.return_matches,
    })
}

/// Localise a vehicle from its object set and a rough GPS fix.
#[utoipa::path(post, path = "/v1/localize", tag = "localisation",
    params(LocalizeParams, ("x-request-id" = Option<String>, Header, description = "names the request in the server's logs; echoed")),
    request_body(description = "JSON with the fix and the objects, or an encoded object set (core/src/codec) with the fix in the query string", content(
        (LocalizeBody = "application/json"),
        (Vec<u8> = "application/octet-stream")
    )),
    responses(
        (status = 200, description = "an answer, localised or not: JSON, or with `Accept: application/x-objloc-answer` the compact answer (core/src/codec/answer.rs)",
            content((LocalizeJson = "application/json"), (Vec<u8> = "application/x-objloc-answer"))),
        (status = 400, description = "invalid request", body = crate::error::ErrorBody),
        (status = 401, description = "reads need a token and it is missing or wrong", body = crate::error::ErrorBody),
        (status = 409, description = "label set or extraction parameters differ from the map's", body = crate::error::ErrorBody),
        (status = 408, description = "the body did not arrive within http_body_read_timeout_ms", body = crate::error::ErrorBody),
        (status = 413, description = "body too large", body = crate::error::ErrorBody),
        (status = 429, description = "over the client's rate limit, or too many failed authentications from this address", body = crate::error::ErrorBody),
        (status = 421, description = "a regional node whose region the search area leaves (`outside_region`): ask a node that follows it", body = crate::error::ErrorBody),
        (status = 503, description = "too many localisations in flight", body = crate::error::ErrorBody),
        (status = 504, description = "past the deadline", body = crate::error::ErrorBody),
    ))]
async fn localize(
    State(s): State<HttpState>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    headers: HeaderMap,
    Query(q): Query<HashMap<String, String>>,
    body: Body,
) -> Result<Response, ServiceError> {
    let body = read_body(body, s.service.settings().max_request_bytes, s.service.settings()).await?;
    let query = query_fix(&q)?;
    let content_type = headers.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("");
    let request = if content_type.starts_with("application/octet-stream") {
        octet_request(query, body)?
    } else if content_type.starts_with("application/json") {
        json_request(json_body(&body)?)?
    } else {
        return Err(ServiceError::InvalidArgument(format!(
            "Content-Type '{content_type}': use application/json or application/octet-stream"
        )));
    };
    let answer = s.service.localize(&caller(&headers, Some(peer)), request).await?;
    let accept = headers.get(header::ACCEPT).and_then(|v| v.to_str().ok()).unwrap_or("");
    if accept.contains(ANSWER_CONTENT_TYPE) {
        let bytes =
            encode_answer(&answer.compact()).map_err(|e| ServiceError::Internal(format!("compact answer: {e}")))?;
        return Ok(([(header::CONTENT_TYPE, ANSWER_CONTENT_TYPE)], bytes).into_response());
    }
    Ok(Json(LocalizeJson::from(&answer)).into_response())
}

/// Upload map keyframes (atomic, durable, idempotent). In a landmark map a
/// named drive's keyframes are staged and fused when the drive ends.
#[utoipa::path(post, path = "/v1/keyframes", tag = "map", security(("bearer" = [])),
    request_body(content = UploadBody, content_type = "application/json"),
    responses(
        (status = 200, description = "stored", body = UploadJson),
        (status = 400, description = "invalid keyframe (nothing stored)", body = crate::error::ErrorBody),
        (status = 401, description = "missing or wrong token", body = crate::error::ErrorBody),
        (status = 404, description = "close_drives names a drive this map does not know", body = crate::error::ErrorBody),
        (status = 409, description = "a keyframe's (drive, id) is held with other content (`keyframe_conflict`, both named, nothing stored), or the label set or extraction parameters differ from the map's", body = crate::error::ErrorBody),
        (status = 408, description = "the body did not arrive within http_body_read_timeout_ms", body = crate::error::ErrorBody),
        (status = 413, description = "body too large", body = crate::error::ErrorBody),
        (status = 429, description = "too many failed authentications from this address, or a drive bound (max_open_drives, max_keyframes_per_drive; nothing stored)", body = crate::error::ErrorBody),
        (status = 421, description = "a regional node, which takes no writes (`regional_read_only`, nothing stored): upload to a node that follows the whole map", body = crate::error::ErrorBody),
        (status = 503, description = "the cluster's map store (NATS) cannot take writes now (nothing stored)", body = crate::error::ErrorBody),
        (status = 507, description = "the store's disk is below min_free_bytes (nothing stored)", body = crate::error::ErrorBody),
    ))]
async fn upload(
    State(s): State<HttpState>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    headers: HeaderMap,
    body: Body,
) -> Result<Json<UploadJson>, ServiceError> {
    // The token first: the body is not read without one.
    let actor = s.service.authorize_upload(&caller(&headers, Some(peer)))?;
    let body = read_body(body, s.service.settings().max_upload_bytes, s.service.settings()).await?;
    let req: UploadBody = json_body(&body)?;
    let keyframes = req
        .keyframes
        .into_iter()
        .map(|k| {
            Ok(KeyframeRequest {
                drive: k.drive,
                id: k.id,
                extraction_fingerprint: fingerprint(k.extraction_fingerprint.as_deref())?,
                objects: ObjectsPayload::Json(k.objects),
                lat: k.lat,
                lon: k.lon,
                height_m: k.height_m,
                q_wxyz: k.q_wxyz,
            })
        })
        .collect::<Result<Vec<_>, ServiceError>>()?;
    Ok(Json(s.service.upload_as(&actor, keyframes, req.close_drives).await?))
}

/// List tiles.
#[utoipa::path(get, path = "/v1/tiles", tag = "map", responses(
    (status = 200, description = "every tile", body = TileListJson),
    (status = 401, description = "reads need a token and it is missing or wrong", body = crate::error::ErrorBody),
        (status = 429, description = "too many failed authentications from this address (when reads need a token)", body = crate::error::ErrorBody),
))]
async fn list_tiles(
    State(s): State<HttpState>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    headers: HeaderMap,
) -> Result<Json<TileListJson>, ServiceError> {
    let tiles = s.service.tiles(&caller(&headers, Some(peer)))?;
    Ok(Json(TileListJson { tiles: tiles.iter().map(TileJson::from).collect() }))
}

/// The tile key of a path.
#[derive(utoipa::IntoParams)]
#[into_params(parameter_in = Path)]
#[allow(dead_code)] // documents the parameter; axum extracts it as a String
pub(crate) struct TileKeyPath {
    /// Tile key `z-x-y` (or `z/x/y`), zoom 17, canonical decimal numbers.
    #[param(schema_with = crate::schema::tile_key)]
    key: String,
}

/// One tile's keyframes.
#[utoipa::path(get, path = "/v1/tiles/{key}", tag = "map",
    params(TileKeyPath),
    responses(
        (status = 200, description = "the tile", body = TileDetailJson),
        (status = 400, description = "malformed key", body = crate::error::ErrorBody),
        (status = 401, description = "reads need a token and it is missing or wrong", body = crate::error::ErrorBody),
        (status = 429, description = "too many failed authentications from this address (when reads need a token)", body = crate::error::ErrorBody),
        (status = 404, description = "no such tile", body = crate::error::ErrorBody),
    ))]
async fn get_tile(
    State(s): State<HttpState>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    headers: HeaderMap,
    Path(key): Path<String>,
) -> Result<Json<TileDetailJson>, ServiceError> {
    let detail = s.service.tile(&caller(&headers, Some(peer)), &key)?;
    Ok(Json(TileDetailJson::from(&detail)))
}

/// Delete a tile.
#[utoipa::path(delete, path = "/v1/tiles/{key}", tag = "map", security(("bearer" = [])),
    params(TileKeyPath),
    responses(
        (status = 200, description = "deleted", body = DeletedJson),
        (status = 400, description = "malformed key", body = crate::error::ErrorBody),
        (status = 401, description = "missing or wrong token", body = crate::error::ErrorBody),
        (status = 404, description = "no such tile", body = crate::error::ErrorBody),
        (status = 421, description = "a regional node, which takes no writes (`regional_read_only`, nothing deleted)", body = crate::error::ErrorBody),
        (status = 429, description = "too many failed authentications from this address", body = crate::error::ErrorBody),
    ))]
async fn delete_tile(
    State(s): State<HttpState>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    headers: HeaderMap,
    Path(key): Path<String>,
) -> Result<Json<DeletedJson>, ServiceError> {
    let deleted = s.service.delete_tile(&caller(&headers, Some(peer)), &key)?;
    Ok(Json(DeletedJson { deleted }))
}

/// The drive name of a path.
#[derive(utoipa::IntoParams)]
#[into_params(parameter_in = Path)]
#[allow(dead_code)] // documents the parameter; axum extracts it as a String
pub(crate) struct DrivePath {
    /// The drive's name, as its keyframes carry it.
    #[param(max_length = 256)]
    name: String,
}

/// Abort an open drive of a landmark map: its staged keyframes are
/// dropped, never fused.
#[utoipa::path(delete, path = "/v1/drives/{name}", tag = "map", security(("bearer" = [])),
    params(DrivePath),
    responses(
        (status = 200, description = "aborted", body = AbortedJson),
        (status = 401, description = "missing or wrong token", body = crate::error::ErrorBody),
        (status = 404, description = "no open drive of that name (a keyframe map has none)", body = crate::error::ErrorBody),
        (status = 421, description = "a regional node, which takes no writes", body = crate::error::ErrorBody),
        (status = 429, description = "too many failed authentications from this address", body = crate::error::ErrorBody),
        (status = 503, description = "the cluster's map store (NATS) cannot take writes now", body = crate::error::ErrorBody),
    ))]
async fn abort_drive(
    State(s): State<HttpState>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    headers: HeaderMap,
    Path(name): Path<String>,
) -> Result<Json<AbortedJson>, ServiceError> {
    let dropped = s.service.abort_drive(&caller(&headers, Some(peer)), name).await?;
    Ok(Json(AbortedJson { dropped }))
}

/// Liveness.
#[utoipa::path(get, path = "/healthz", tag = "operations", responses(
    (status = 200, description = "the process answers", body = String, content_type = "text/plain")))]
async fn healthz() -> &'static str {
    "ok"
}

/// Readiness: the store answers.
#[utoipa::path(get, path = "/readyz", tag = "operations", responses(
    (status = 200, description = "ready", body = ReadyJson),
    (status = 503, description = "not ready (the reason inside)", body = ReadyJson)))]
async fn ready(State(s): State<HttpState>) -> Response {
    let r = s.service.readiness();
    let status = if r.ready { axum::http::StatusCode::OK } else { axum::http::StatusCode::SERVICE_UNAVAILABLE };
    (status, Json(r)).into_response()
}

/// Prometheus metrics.
#[utoipa::path(get, path = "/metrics", tag = "operations", responses(
    (status = 200, description = "Prometheus text exposition", body = String, content_type = "text/plain")))]
async fn render_metrics(State(s): State<HttpState>) -> Response {
    s.service.refresh_gauges();
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], s.metrics.render()).into_response()
}

/// This document.
#[utoipa::path(get, path = "/openapi.json", tag = "operations", responses(
    (status = 200, description = "the OpenAPI document", body = Object)))]
async fn openapi() -> Json<utoipa::openapi::OpenApi> {
    Json(crate::openapi::document())
}

/// The OpenAPI path items of these routes (collected by `openapi.rs`).
pub mod paths {
    pub use super::{
        __path_abort_drive, __path_delete_tile, __path_get_tile, __path_healthz, __path_list_tiles, __path_localize,
        __path_openapi, __path_ready, __path_render_metrics, __path_upload,
    };
}
