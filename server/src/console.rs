//! The operator console over HTTP: its static files (embedded in the
//! binary: it works offline, nothing comes from a CDN) and the read routes
//! it draws from. Handlers only convert; the service decides (map_view.rs).

use std::net::SocketAddr;

use axum::extract::{ConnectInfo, Path, Query, State};
use axum::http::{header, HeaderMap};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::error::ServiceError;
use crate::http::{caller, HttpState};
use crate::service::map_view::TileView;
use crate::service::recent::RecentPage;

const INDEX_HTML: &str = include_str!("../console/index.html");
const APP_JS: &str = include_str!("../console/app.js");
const STYLE_CSS: &str = include_str!("../console/style.css");

/// Only our own files, scripts and styles; data from this origin only.
const CSP: &str =
    "default-src 'self'; img-src 'self' data:; object-src 'none'; base-uri 'none'; frame-ancestors 'none'";

/// The console's routes (merged into the HTTP router).
pub fn routes() -> Router<HttpState> {
    Router::new()
        .route("/", get(index))
        .route("/console/{file}", get(asset))
        .route("/v1/tiles/{key}/view", get(tile_view))
        .route("/v1/trajectory", get(trajectory))
        .route("/v1/recent", get(recent))
}

/// The operator console.
#[utoipa::path(get, path = "/", tag = "console", responses(
    (status = 200, description = "the console's page", body = String, content_type = "text/html")))]
async fn index() -> Response {
    ([(header::CONTENT_TYPE, "text/html; charset=utf-8"), (header::CONTENT_SECURITY_POLICY, CSP)], INDEX_HTML)
        .into_response()
}

/// The console's file name in a path.
#[derive(utoipa::IntoParams)]
#[into_params(parameter_in = Path)]
#[allow(dead_code)] // documents the parameter; axum extracts it as a String
struct AssetPath {
    /// `app.js` or `style.css`.
    #[param(pattern = r"^(app\.js|style\.css)$")]
    file: String,
}

/// The console's script and style sheet.
#[utoipa::path(get, path = "/console/{file}", tag = "console", params(AssetPath), responses(
    (status = 200, description = "the file", content((String = "text/javascript"), (String = "text/css"))),
    (status = 404, description = "no such file", body = crate::error::ErrorBody)))]
async fn asset(Path(file): Path<String>) -> Result<Response, ServiceError> {
    let (body, kind) = match file.as_str() {
        "app.js" => (APP_JS, "text/javascript; charset=utf-8"),
        "style.css" => (STYLE_CSS, "text/css; charset=utf-8"),
        _ => return Err(ServiceError::NotFound("console file".into())),
    };
    Ok(([(header::CONTENT_TYPE, kind), (header::CACHE_CONTROL, "no-cache")], body).into_response())
}

/// One tile as the console draws it: its landmarks (or keyframe objects)
/// as class glyphs and its keyframes' positions, in the tile's ENU frame
/// (metres from its centre), and its last write.
#[utoipa::path(get, path = "/v1/tiles/{key}/view", tag = "console",
    params(crate::http::TileKeyPath),
    responses(
        (status = 200, description = "the tile's content", body = TileView),
        (status = 400, description = "malformed key", body = crate::error::ErrorBody),
        (status = 401, description = "reads need a token and it is missing or wrong", body = crate::error::ErrorBody),
        (status = 429, description = "too many failed authentications from this address (when reads need a token)", body = crate::error::ErrorBody),
        (status = 404, description = "no such tile", body = crate::error::ErrorBody),
    ))]
async fn tile_view(
    State(s): State<HttpState>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    headers: HeaderMap,
    Path(key): Path<String>,
) -> Result<Json<TileView>, ServiceError> {
    Ok(Json(s.service.tile_view(&caller(&headers, Some(peer)), &key)?))
}

/// `GET /v1/trajectory`.
#[derive(Debug, Serialize, ToSchema)]
pub struct TrajectoryJson {
    /// The mapped positions, `[lat, lon]` (thinned evenly to at most 20 000).
    pub points: Vec<[f64; 2]>,
}

/// The mapped trajectory: where the map's keyframes (or fused frames) were.
#[utoipa::path(get, path = "/v1/trajectory", tag = "console", responses(
    (status = 200, description = "the positions", body = TrajectoryJson),
    (status = 401, description = "reads need a token and it is missing or wrong", body = crate::error::ErrorBody),
        (status = 429, description = "too many failed authentications from this address (when reads need a token)", body = crate::error::ErrorBody)))]
async fn trajectory(
    State(s): State<HttpState>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    headers: HeaderMap,
) -> Result<Json<TrajectoryJson>, ServiceError> {
    let points = s.service.trajectory(&caller(&headers, Some(peer)))?;
    Ok(Json(TrajectoryJson { points }))
}

/// `GET /v1/recent` parameters.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct RecentQuery {
    /// Only entries numbered after this (the last page's `latest_seq`).
    #[param(minimum = 0, maximum = 9_223_372_036_854_775_807_i64)]
    pub after: Option<u64>,
}

/// The last localisations (a bounded ring), oldest first.
#[utoipa::path(get, path = "/v1/recent", tag = "console", params(RecentQuery), responses(
    (status = 200, description = "entries after `after`", body = RecentPage),
    (status = 400, description = "a malformed parameter", body = crate::error::ErrorBody),
    (status = 401, description = "reads need a token and it is missing or wrong", body = crate::error::ErrorBody),
        (status = 429, description = "too many failed authentications from this address (when reads need a token)", body = crate::error::ErrorBody)))]
async fn recent(
    State(s): State<HttpState>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    headers: HeaderMap,
    query: Result<Query<RecentQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<RecentPage>, ServiceError> {
    let Query(q) = query.map_err(|e| ServiceError::InvalidArgument(e.body_text()))?;
    let after = q.after.unwrap_or(0);
    if i64::try_from(after).is_err() {
        return Err(ServiceError::InvalidArgument(format!("after must be ≤ {}", i64::MAX)));
    }
    Ok(Json(s.service.recent(&caller(&headers, Some(peer)), after)?))
}

/// The OpenAPI path items of these routes (collected by `openapi.rs`).
pub mod paths {
    pub use super::{__path_asset, __path_index, __path_recent, __path_tile_view, __path_trajectory};
}
