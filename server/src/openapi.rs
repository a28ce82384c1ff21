//! The OpenAPI document of the HTTP routes, generated (utoipa) from the
//! handlers' annotations in `http.rs` and the JSON types in `json.rs` — not
//! kept by hand, so it lists what the server really sends.

use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};

use crate::console::paths::*;
use crate::http::paths::*;

struct Bearer;

impl Modify for Bearer {
    fn modify(&self, doc: &mut utoipa::openapi::OpenApi) {
        let components = doc.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
    }
}

#[derive(OpenApi)]
#[openapi(
    info(title = "objloc", description = "Localisation from compact object sets; map administration."),
    paths(localize, upload, list_tiles, get_tile, delete_tile, healthz, ready, render_metrics, openapi,
        index, asset, tile_view, trajectory, recent),
    modifiers(&Bearer),
)]
struct Api;

/// The document served at `/openapi.json`.
pub fn document() -> utoipa::openapi::OpenApi {
    Api::openapi()
}
