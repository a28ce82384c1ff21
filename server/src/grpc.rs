//! gRPC: each method converts, calls the service, converts back.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use futures::{Stream, StreamExt};
use objloc_proto::v1 as pb;
use tonic::{Request, Response, Status, Streaming};

use crate::convert;
use crate::service::{client_key, Fix, LocalizeInput, Prior, Service};
use crate::tiles::TileKey;

/// The gRPC face of the service.
#[derive(Clone)]
pub struct GrpcApi {
    /// The service.
    pub service: Arc<Service>,
}

fn bearer<T>(r: &Request<T>) -> Option<String> {
    r.metadata().get("authorization").and_then(|v| v.to_str().ok()).map(str::to_string)
}

fn observe(route: &'static str, start: Instant, ok: bool) {
    let outcome = if ok { "ok" } else { "error" };
    metrics::counter!("objloc_requests_total", "transport" => "grpc", "route" => route, "outcome" => outcome)
        .increment(1);
    metrics::histogram!("objloc_request_seconds", "transport" => "grpc", "route" => route)
        .record(start.elapsed().as_secs_f64());
}

impl GrpcApi {
    /// One localisation; `prior` is a stream's previous position. Returns the
    /// answer and the prior it gives the next query of a stream.
    async fn localize_one(
        &self,
        req: pb::LocalizeRequest,
        client: String,
        prior: Option<Prior>,
    ) -> Result<(pb::LocalizeResponse, Option<Prior>), Status> {
        let start = Instant::now();
        let fix = req.fix.ok_or_else(|| Status::invalid_argument("missing fix"))?;
        let payload = req.objects.map(|o| o.payload).unwrap_or_default();
        let objects = self.service.decode_objects(&payload).map_err(|e| e.to_status())?;
        let input = LocalizeInput {
            objects,
            fix: Fix { lat: fix.lat, lon: fix.lon, accuracy_m: fix.accuracy_m, heading_deg: fix.heading_deg },
            request_id: req.request_id,
            timestamp_ns: req.timestamp_ns,
            extraction_fingerprint: req.extraction_fingerprint,
            decode_ms: start.elapsed().as_secs_f64() * 1e3,
            client,
            prior,
        };
        let answer = self.service.localize(input).await.map_err(|e| e.to_status())?;
        Ok((convert::localize_response(&answer, start.elapsed().as_secs_f64() * 1e3), answer.prior(prior)))
    }
}

#[tonic::async_trait]
impl pb::localizer_server::Localizer for GrpcApi {
    async fn localize(&self, request: Request<pb::LocalizeRequest>) -> Result<Response<pb::LocalizeResponse>, Status> {
        let start = Instant::now();
        self.service.authorize_read(bearer(&request).as_deref()).map_err(|e| e.to_status())?;
        let client = client_key(bearer(&request).as_deref(), request.remote_addr());
        let r = self.localize_one(request.into_inner(), client, None).await.map(|(answer, _)| answer);
        observe("localize", start, r.is_ok());
        r.map(Response::new)
    }

    type LocalizeStreamStream = Pin<Box<dyn Stream<Item = Result<pb::LocalizeResponse, Status>> + Send>>;

    async fn localize_stream(
        &self,
        request: Request<Streaming<pb::LocalizeRequest>>,
    ) -> Result<Response<Self::LocalizeStreamStream>, Status> {
        self.service.authorize_read(bearer(&request).as_deref()).map_err(|e| e.to_status())?;
        let client = client_key(bearer(&request).as_deref(), request.remote_addr());
        let api = self.clone();
        // The stream's last localised position; `then` runs one item at a
        // time, so the lock is never contended.
        let last = std::sync::Arc::new(std::sync::Mutex::new(None::<Prior>));
        let out = request.into_inner().then(move |item| {
            let (api, client, last) = (api.clone(), client.clone(), last.clone());
            async move {
                let start = Instant::now();
                let prior = *last.lock().expect("prior lock");
                let r = api.localize_one(item?, client, prior).await;
                observe("localize_stream", start, r.is_ok());
                let (answer, next) = r?;
                if next.is_some() {
                    *last.lock().expect("prior lock") = next;
                }
                Ok(answer)
            }
        });
        Ok(Response::new(Box::pin(out)))
    }
}

#[tonic::async_trait]
impl pb::map_admin_server::MapAdmin for GrpcApi {
    async fn upload_keyframes(
        &self,
        request: Request<Streaming<pb::UploadRequest>>,
    ) -> Result<Response<pb::UploadResponse>, Status> {
        let start = Instant::now();
        let actor = self.service.authorize_write(bearer(&request).as_deref()).map_err(|e| e.to_status())?;
        let mut stream = request.into_inner();
        let mut keyframes = Vec::new();
        while let Some(msg) = stream.next().await {
            keyframes.extend(msg?.keyframes.into_iter().map(convert::keyframe_input));
        }
        let r = self.service.upload(&actor, keyframes).await.map_err(|e| e.to_status());
        observe("upload", start, r.is_ok());
        let o = r?;
        Ok(Response::new(pb::UploadResponse { stored: o.stored, unchanged: o.unchanged, acknowledged: o.acknowledged }))
    }

    async fn list_tiles(
        &self,
        request: Request<pb::ListTilesRequest>,
    ) -> Result<Response<pb::ListTilesResponse>, Status> {
        self.service.authorize_read(bearer(&request).as_deref()).map_err(|e| e.to_status())?;
        let tiles = self.service.tiles().map_err(|e| e.to_status())?;
        Ok(Response::new(pb::ListTilesResponse { tiles: tiles.iter().map(convert::tile_summary).collect() }))
    }

    async fn get_tile(&self, request: Request<pb::GetTileRequest>) -> Result<Response<pb::GetTileResponse>, Status> {
        self.service.authorize_read(bearer(&request).as_deref()).map_err(|e| e.to_status())?;
        let key = TileKey::parse(&request.get_ref().key).map_err(Status::invalid_argument)?;
        let (stats, kfs) = self.service.tile(key).map_err(|e| e.to_status())?;
        Ok(Response::new(pb::GetTileResponse {
            tile: Some(convert::tile_summary(&stats)),
            keyframes: kfs.iter().map(convert::keyframe_summary).collect(),
        }))
    }

    async fn delete_tile(
        &self,
        request: Request<pb::DeleteTileRequest>,
    ) -> Result<Response<pb::DeleteTileResponse>, Status> {
        let actor = self.service.authorize_write(bearer(&request).as_deref()).map_err(|e| e.to_status())?;
        let key = TileKey::parse(&request.get_ref().key).map_err(Status::invalid_argument)?;
        let deleted = self.service.delete_tile(&actor, key).map_err(|e| e.to_status())?;
        Ok(Response::new(pb::DeleteTileResponse { deleted }))
    }

    async fn stats(&self, request: Request<pb::StatsRequest>) -> Result<Response<pb::StatsResponse>, Status> {
        self.service.authorize_read(bearer(&request).as_deref()).map_err(|e| e.to_status())?;
        let s = self.service.stats().map_err(|e| e.to_status())?;
        Ok(Response::new(convert::stats(&s)))
    }
}
