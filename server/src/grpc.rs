//! gRPC: each method converts the message into the service's terms, calls
//! it, and converts back — inside [`observed`], the one wrapper that times,
//! counts and maps errors (error.rs) for every RPC.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use futures::{Stream, StreamExt};
use objloc_proto::v1 as pb;
use tonic::{Request, Response, Status, Streaming};

use crate::convert;
use crate::error::ServiceError;
use crate::service::observe;
use crate::service::{Caller, Prior, Service};

/// The gRPC face of the service.
#[derive(Clone)]
pub struct GrpcApi {
    /// The service.
    pub service: Arc<Service>,
}

fn caller<T>(r: &Request<T>) -> Caller {
    Caller {
        authorization: r.metadata().get("authorization").and_then(|v| v.to_str().ok()).map(str::to_string),
        peer: r.remote_addr(),
    }
}

/// Runs one RPC or stream item, timing and counting it.
async fn timed<T>(route: &'static str, call: impl Future<Output = Result<T, ServiceError>>) -> Result<T, ServiceError> {
    let start = Instant::now();
    let r = call.await;
    observe::record("grpc", route, r.is_ok(), start.elapsed());
    r
}

/// Runs one RPC: timed, its error mapped to a status.
async fn observed<T>(route: &'static str, call: impl Future<Output = Result<T, ServiceError>>) -> Result<T, Status> {
    timed(route, call).await.map_err(Status::from)
}

impl GrpcApi {
    /// One localisation; `prior` is a stream's previous position. Returns the
    /// answer and the prior it gives the next query of a stream.
    async fn localize_one(
        &self,
        caller: &Caller,
        req: pb::LocalizeRequest,
        prior: Option<Prior>,
    ) -> Result<(pb::LocalizeResponse, Option<Prior>), ServiceError> {
        let compact = req.compact_answer;
        self.localize_item(caller, convert::localize_request(req, prior), compact, prior).await
    }

    /// [`Self::localize_one`] of a converted request.
    async fn localize_item(
        &self,
        caller: &Caller,
        req: crate::service::LocalizeRequest,
        compact: bool,
        prior: Option<Prior>,
    ) -> Result<(pb::LocalizeResponse, Option<Prior>), ServiceError> {
        let answer = self.service.localize(caller, req).await?;
        let response = if compact { convert::compact_response(&answer)? } else { convert::localize_response(&answer) };
        Ok((response, answer.prior(prior)))
    }
}

#[tonic::async_trait]
impl pb::localizer_server::Localizer for GrpcApi {
    async fn localize(&self, request: Request<pb::LocalizeRequest>) -> Result<Response<pb::LocalizeResponse>, Status> {
        let caller = caller(&request);
        let answer = observed("localize", self.localize_one(&caller, request.into_inner(), None)).await?;
        Ok(Response::new(answer.0))
    }

    type LocalizeStreamStream = Pin<Box<dyn Stream<Item = Result<pb::LocalizeResponse, Status>> + Send>>;

    async fn localize_stream(
        &self,
        request: Request<Streaming<pb::LocalizeRequest>>,
    ) -> Result<Response<Self::LocalizeStreamStream>, Status> {
        let caller = caller(&request);
        let api = self.clone();
        // The stream's last localised position; `then` runs one item at a
        // time, so the lock is never contended.
        let last = Arc::new(std::sync::Mutex::new(None::<Prior>));
        // The stream's local map, for items that carry odometry.
        let window = Arc::new(std::sync::Mutex::new(None::<objloc_core::landmark::LocalMap>));
        let out = request.into_inner().then(move |item| {
            let (api, caller, last, window) = (api.clone(), caller.clone(), last.clone(), window.clone());
            async move {
                // A broken transport ends the stream; a bad item gets an
                // error item and the stream (and its prior) goes on.
                let item = item?;
                let prior = *last.lock().expect("prior lock");
                let compact = item.compact_answer;
                let req = api
                    .service
                    .stream_window(&mut window.lock().expect("window lock"), convert::localize_request(item, prior));
                let answered = match req {
                    Ok(req) => timed("localize_stream", api.localize_item(&caller, req, compact, prior)).await,
                    Err(e) => Err(e),
                };
                match answered {
                    Ok((answer, next)) => {
                        *last.lock().expect("prior lock") = next;
                        Ok(answer)
                    }
                    Err(e) => Ok(convert::item_error(&e)),
                }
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
        let caller = caller(&request);
        let mut stream = request.into_inner();
        observed("upload", async {
            // The token first: nothing of the stream is read without one.
            let actor = self.service.authorize_upload(&caller)?;
            // Checked message by message: a bad keyframe or a bound ends the
            // upload there, the rest of the stream unread.
            let mut check = self.service.upload_check()?;
            while let Some(msg) = stream.next().await {
                let msg = msg.map_err(|s| ServiceError::InvalidArgument(format!("upload stream: {}", s.message())))?;
                for k in msg.keyframes {
                    check.push(&self.service, convert::keyframe_request(k))?;
                }
                check.close_drives(msg.close_drives)?;
            }
            let o = self.service.upload_checked(&actor, check).await?;
            Ok(Response::new(pb::UploadResponse {
                stored: o.stored,
                unchanged: o.unchanged,
                acknowledged: o.acknowledged,
                map_sequence: o.map_sequence.unwrap_or(0),
                fused: o.fused,
                staged: o.staged,
                map_id: o.map_id,
            }))
        })
        .await
    }

    async fn list_tiles(
        &self,
        request: Request<pb::ListTilesRequest>,
    ) -> Result<Response<pb::ListTilesResponse>, Status> {
        observed("list_tiles", async {
            let tiles = self.service.tiles(&caller(&request))?;
            Ok(Response::new(pb::ListTilesResponse { tiles: tiles.iter().map(convert::tile_summary).collect() }))
        })
        .await
    }

    async fn get_tile(&self, request: Request<pb::GetTileRequest>) -> Result<Response<pb::GetTileResponse>, Status> {
        observed("get_tile", async {
            let d = self.service.tile(&caller(&request), &request.get_ref().key)?;
            Ok(Response::new(pb::GetTileResponse {
                tile: Some(convert::tile_summary(&d.stats)),
                keyframes: d.keyframes.iter().map(convert::keyframe_summary).collect(),
            }))
        })
        .await
    }

    async fn delete_tile(
        &self,
        request: Request<pb::DeleteTileRequest>,
    ) -> Result<Response<pb::DeleteTileResponse>, Status> {
        observed("delete_tile", async {
            let deleted = self.service.delete_tile(&caller(&request), &request.get_ref().key)?;
            Ok(Response::new(pb::DeleteTileResponse { deleted }))
        })
        .await
    }

    async fn abort_drive(
        &self,
        request: Request<pb::AbortDriveRequest>,
    ) -> Result<Response<pb::AbortDriveResponse>, Status> {
        observed("abort_drive", async {
            let who = caller(&request);
            let dropped = self.service.abort_drive(&who, request.into_inner().drive).await?;
            Ok(Response::new(pb::AbortDriveResponse { dropped }))
        })
        .await
    }

    async fn stats(&self, request: Request<pb::StatsRequest>) -> Result<Response<pb::StatsResponse>, Status> {
        observed("stats", async {
            let s = self.service.stats(&caller(&request))?;
            Ok(Response::new(convert::stats(&s)))
        })
        .await
    }
}
