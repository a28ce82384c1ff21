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
    paths(localize, upload, list_tiles, get_tile, delete_tile, abort_drive, healthz, ready, render_metrics, openapi,
        index, asset, tile_view, trajectory, recent),
    modifiers(&Bearer),
)]
struct Api;

/// The document served at `/openapi.json`.
pub fn document() -> utoipa::openapi::OpenApi {
    Api::openapi()
}

#[cfg(test)]
mod tests {
    /// The answers every operation must declare, from what its handler can
    /// answer: a token check (401, and 429 once a peer spent its failures),
    /// input it validates (400), a body it reads (408 and 413 too).
    #[test]
    fn every_operation_declares_the_errors_its_checks_can_answer() {
        let doc = serde_json::to_value(super::document()).unwrap();
        let mut checked = 0;
        for (path, ops) in doc["paths"].as_object().unwrap() {
            for (method, op) in ops.as_object().unwrap() {
                let declared: Vec<&str> = op["responses"].as_object().unwrap().keys().map(String::as_str).collect();
                let need = |code: &str, why: &str| {
                    assert!(declared.contains(&code), "{method} {path} does not declare {code} ({why}): {declared:?}");
                };
                let token = op.get("security").is_some() || declared.contains(&"401");
                if token {
                    need("401", "a token check");
                    need("429", "failed authentications are limited per peer");
                }
                let validated = op.get("requestBody").is_some()
                    || op["parameters"].as_array().is_some_and(|ps| ps.iter().any(|p| p["in"] == "query"))
                    || path.contains("{key}");
                if validated {
                    need("400", "input it validates");
                }
                if op.get("requestBody").is_some() {
                    need("408", "a body read in time");
                    need("413", "a body read within its size");
                }
                checked += 1;
            }
        }
        assert!(checked >= 14, "{checked} operations");
        // The routes that read data take a token when `auth_reads` is on.
        for path in
            ["/v1/localize", "/v1/tiles", "/v1/tiles/{key}", "/v1/tiles/{key}/view", "/v1/trajectory", "/v1/recent"]
        {
            let get_or_post = doc["paths"][path].as_object().unwrap().values().next().unwrap();
            assert!(get_or_post["responses"].get("401").is_some(), "{path} declares no 401");
        }
    }
}
