//! The OpenAPI 3.0 document of the HTTP routes, written beside the handlers
//! it describes (`http.rs`); `tests/` check that the routes it lists answer.

use serde_json::{json, Value};

/// The document served at `/openapi.json`.
pub fn document() -> Value {
    let object = json!({"type": "object", "required": ["x", "y", "z", "class"], "additionalProperties": false,
        "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"},
                       "class": {"type": "integer", "description": "SemanticKITTI id (e.g. 80 pole)"}}});
    let error = json!({"type": "object", "properties": {"error": {"type": "string"}, "message": {"type": "string"}}});
    let errors = json!({
        "400": {"description": "invalid request", "content": {"application/json": {"schema": error}}},
        "401": {"description": "missing or wrong bearer token"},
        "409": {"description": "label set differs from the map's"},
        "413": {"description": "body too large"},
        "429": {"description": "client over its rate limit"},
        "503": {"description": "overloaded"}
    });
    let answer = json!({"type": "object", "properties": {
        "status": {"type": "string", "enum": ["localised", "not_localised"]},
        "reason": {"type": "string", "nullable": true},
        "t_keyframe_from_vehicle": {"type": "array", "items": {"type": "number"}, "minItems": 16, "maxItems": 16, "nullable": true},
        "t_tile_from_vehicle": {"type": "array", "items": {"type": "number"}, "minItems": 16, "maxItems": 16, "nullable": true},
        "lat": {"type": "number", "nullable": true}, "lon": {"type": "number", "nullable": true},
        "heading_deg": {"type": "number", "nullable": true},
        "covariance": {"type": "array", "items": {"type": "number"}, "nullable": true, "description": "6×6 row-major over x, y, z, roll, pitch, yaw (tile frame)"},
        "confidence": {"type": "number"}, "inliers": {"type": "integer"}, "keyframe": {"type": "integer", "nullable": true},
        "tile": {"type": "string", "nullable": true}, "server_ms": {"type": "number"}, "request_id": {"type": "string"}}});
    json!({
        "openapi": "3.0.3",
        "info": {"title": "objloc", "version": env!("CARGO_PKG_VERSION"), "description": "Localisation from compact object sets; map administration."},
        "components": {"securitySchemes": {"bearer": {"type": "http", "scheme": "bearer"}}},
        "paths": {
            "/v1/localize": {"post": {
                "summary": "Localise a vehicle from its object set and a rough GPS fix",
                "parameters": [
                    {"name": "lat", "in": "query", "schema": {"type": "number"}, "description": "octet-stream bodies only"},
                    {"name": "lon", "in": "query", "schema": {"type": "number"}},
                    {"name": "accuracy_m", "in": "query", "schema": {"type": "number"}},
                    {"name": "heading_deg", "in": "query", "schema": {"type": "number"}},
                    {"name": "request_id", "in": "query", "schema": {"type": "string"}},
                    {"name": "extraction_fingerprint", "in": "query", "schema": {"type": "string"}},
                    {"name": "x-request-id", "in": "header", "schema": {"type": "string"}, "description": "names the request in the server's logs; echoed"}],
                "requestBody": {"required": true, "content": {
                    "application/json": {"schema": {"type": "object", "required": ["lat", "lon", "objects"], "additionalProperties": false, "properties": {
                        "lat": {"type": "number"}, "lon": {"type": "number"}, "accuracy_m": {"type": "number", "nullable": true},
                        "heading_deg": {"type": "number", "nullable": true}, "request_id": {"type": "string"},
                        "timestamp_ns": {"type": "integer", "nullable": true}, "extraction_fingerprint": {"type": "string", "pattern": "^[0-9a-f]{16}$", "nullable": true, "description": "extraction-parameter fingerprint; checked against the map's when both are known (409 extraction_mismatch)"}, "objects": {"type": "array", "items": object}}}},
                    "application/octet-stream": {"schema": {"type": "string", "format": "binary", "description": "encoded object set (core/src/codec)"}}}},
                "responses": {"200": {"description": "an answer (localised or not)", "content": {"application/json": {"schema": answer}}}}
            }},
            "/v1/keyframes": {"post": {
                "summary": "Upload map keyframes (atomic, idempotent)", "security": [{"bearer": []}],
                "requestBody": {"required": true, "content": {"application/json": {"schema": {"type": "object", "required": ["keyframes"], "properties": {
                    "keyframes": {"type": "array", "items": {"type": "object", "required": ["id", "lat", "lon", "height_m", "q_wxyz", "objects"], "additionalProperties": false, "properties": {
                        "id": {"type": "integer"}, "lat": {"type": "number"}, "lon": {"type": "number"}, "height_m": {"type": "number"},
                        "q_wxyz": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4, "description": "rotation ENU-from-LiDAR"},
                        "extraction_fingerprint": {"type": "string", "pattern": "^[0-9a-f]{16}$", "nullable": true, "description": "extraction-parameter fingerprint; checked against the map's when both are known (409 extraction_mismatch)"},
                        "objects": {"type": "array", "items": object}}}}}}}}},
                "responses": {"200": {"description": "stored"}}
            }},
            "/v1/tiles": {"get": {"summary": "List tiles", "responses": {"200": {"description": "tiles"}}}},
            "/v1/tiles/{key}": {
                "parameters": [{"name": "key", "in": "path", "required": true, "schema": {"type": "string"}, "description": "z-x-y"}],
                "get": {"summary": "One tile's keyframes", "responses": {"200": {"description": "tile"}, "404": {"description": "no such tile"}}},
                "delete": {"summary": "Delete a tile", "security": [{"bearer": []}], "responses": {"200": {"description": "deleted"}, "404": {"description": "no such tile"}}}
            },
            "/healthz": {"get": {"summary": "Liveness", "responses": {"200": {"description": "ok"}}}},
            "/readyz": {"get": {"summary": "Readiness (store reachable)", "responses": {"200": {"description": "ready"}}}},
            "/metrics": {"get": {"summary": "Prometheus metrics", "responses": {"200": {"description": "text exposition"}}}},
            "/openapi.json": {"get": {"summary": "This document", "responses": {"200": {"description": "OpenAPI 3"}}}}
        },
        "x-errors": errors
    })
}
