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

/// The counter `name` of the server's `/metrics` (0 when absent): every line
/// starting with it summed, so a name with its labels reads one series.
pub async fn counter(s: &Server, name: &str) -> f64 {
    let text = reqwest::get(s.url("/metrics")).await.unwrap().text().await.unwrap();
    text.lines().filter(|l| l.starts_with(name)).filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok()).sum()
}

/// A Localize request of `objects` (wire13) at demo query `q`'s true fix, stated 10 m.
pub fn demo_request(
    q: &objloc_demo::DemoQuery,
    objects: &objloc_core::ObjectSet,
    request_id: String,
) -> pb::LocalizeRequest {
    use objloc_core::codec::{encode, Codec};
    pb::LocalizeRequest {
        objects: Some(pb::ObjectSet { payload: encode(objects, Codec::Wire13).unwrap().into() }),
        fix: Some(pb::GpsFix { lat: q.lat, lon: q.lon, accuracy_m: Some(10.0), heading_deg: None }),
        request_id,
        ..Default::default()
    }
}
