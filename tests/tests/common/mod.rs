//! What the end-to-end tests share: a real server (gRPC + HTTP) on 127.0.0.1
//! port 0 over a real sled store, and the demo map's upload.
#![allow(dead_code)] // each test binary uses its own part

use std::net::SocketAddr;
use std::sync::Arc;

use objloc_client::keyframe_message;
use objloc_demo::Demo;
use objloc_proto::v1 as pb;
use objloc_proto::v1::localizer_client::LocalizerClient;
use objloc_proto::v1::map_admin_client::MapAdminClient;
use objloc_server::service::Service;
use objloc_server::settings::Settings;
use objloc_server::store::SledStore;
use tonic::transport::Channel;

pub const TOKEN: &str = "e2e-secret-token";

pub struct Server {
    pub grpc: SocketAddr,
    pub http: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<()>,
}

impl Server {
    pub async fn start(dir: &std::path::Path, tweak: impl FnOnce(&mut Settings)) -> Server {
        let mut settings = Settings { data_dir: dir.to_owned(), tokens: vec![TOKEN.into()], ..Settings::default() };
        tweak(&mut settings);
        let store = SledStore::open(dir).unwrap();
        let service = Arc::new(Service::new(Arc::new(store), settings).unwrap());
        let g = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let h = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let (grpc, http) = (g.local_addr().unwrap(), h.local_addr().unwrap());
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let task = tokio::spawn(async move {
            objloc_server::run(g, h, service, async move {
                let _ = rx.await;
            })
            .await
            .unwrap();
        });
        Server { grpc, http, stop: Some(tx), task }
    }

    pub async fn stop(mut self) {
        let _ = self.stop.take().unwrap().send(());
        self.task.await.unwrap();
    }

    pub async fn localizer(&self) -> LocalizerClient<Channel> {
        LocalizerClient::connect(format!("http://{}", self.grpc)).await.unwrap()
    }

    pub async fn admin(&self) -> MapAdminClient<Channel> {
        MapAdminClient::connect(format!("http://{}", self.grpc)).await.unwrap()
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.http)
    }
}

pub fn with_token<T>(msg: T, token: &str) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    r.metadata_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
    r
}

/// The demo drive as an upload stream of 60-keyframe messages, the last
/// ending the drive (a landmark map fuses it then).
pub fn pb_keyframes(demo: &Demo) -> Vec<pb::UploadRequest> {
    let mut msgs: Vec<pb::UploadRequest> = demo
        .keyframes()
        .chunks(60)
        .map(|c| pb::UploadRequest { keyframes: c.iter().map(keyframe_message).collect(), ..Default::default() })
        .collect();
    if let Some(last) = msgs.last_mut() {
        last.close_drives = vec![objloc_demo::DEMO_DRIVE.to_string()];
    }
    msgs
}

pub async fn upload_demo(s: &Server, demo: &Demo) -> pb::UploadResponse {
    let req = with_token(futures::stream::iter(pb_keyframes(demo)), TOKEN);
    s.admin().await.upload_keyframes(req).await.unwrap().into_inner()
}
