//! Structured logs: every line a request logs carries its request id (the
//! caller's `x-request-id`, on HTTP and gRPC), and the id comes back in the
//! response. Its own test binary: it installs the process's log subscriber.

mod common;

use std::io::Write;
use std::sync::{Arc, Mutex};

use common::{with_token, Server, TOKEN};
use objloc_core::codec::{encode, Codec, CompactParams};
use objloc_demo::Demo;
use objloc_proto::v1 as pb;

#[derive(Clone, Default)]
struct Captured(Arc<Mutex<Vec<u8>>>);

impl Write for Captured {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Captured {
    fn lines(&self) -> Vec<String> {
        String::from_utf8_lossy(&self.0.lock().unwrap()).lines().map(String::from).collect()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_log_line_of_a_request_names_its_request_id() {
    let logs = Captured::default();
    let writer = logs.clone();
    tracing_subscriber::fmt()
        .with_env_filter("objloc_server=debug")
        .with_ansi(false)
        .with_writer(move || writer.clone())
        .init();
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |_| {}).await;
    let demo = Demo::load();

    // gRPC upload with x-request-id metadata: its audit line names it.
    let mut req = with_token(futures::stream::iter(common::pb_keyframes(&demo)), TOKEN);
    req.metadata_mut().insert("x-request-id", "upload-7f3a".parse().unwrap());
    s.admin().await.upload_keyframes(req).await.unwrap();

    // HTTP localisation with x-request-id: echoed, and on its log line.
    let q = &demo.queries[0];
    let body = encode(&q.objects, Codec::Compact(CompactParams::default())).unwrap();
    let url = s.url(&format!("/v1/localize?lat={}&lon={}&accuracy_m=10", q.lat, q.lon));
    let r = reqwest::Client::new()
        .post(url)
        .header("content-type", "application/octet-stream")
        .header("x-request-id", "veh42-000017")
        .body(body)
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success());
    assert_eq!(r.headers()["x-request-id"], "veh42-000017");

    // gRPC localisation without metadata: a server-made id, still on the line.
    let msg = pb::LocalizeRequest {
        objects: Some(pb::ObjectSet { payload: encode(&q.objects, Codec::Wire13).unwrap().into() }),
        fix: Some(pb::GpsFix { lat: q.lat, lon: q.lon, accuracy_m: Some(10.0), heading_deg: None }),
        request_id: "body-id-1".into(),
        timestamp_ns: None,
        extraction_fingerprint: None,
        compact_answer: false,
        attitude: None,
        window: None,
        odometry: None,
        return_matches: false,
    };
    s.localizer().await.localize(msg).await.unwrap();
    s.stop().await;

    let lines = logs.lines();
    let audit: Vec<_> = lines.iter().filter(|l| l.contains("audit")).collect();
    assert!(!audit.is_empty(), "no audit line in {lines:#?}");
    assert!(audit.iter().all(|l| l.contains("request_id=upload-7f3a")), "{audit:#?}");
    let localize: Vec<_> = lines.iter().filter(|l| l.contains(" localize") && l.contains("status=")).collect();
    assert_eq!(localize.len(), 2, "{lines:#?}");
    assert!(localize[0].contains("request_id=veh42-000017"), "{}", localize[0]);
    assert!(localize[1].contains("request_id=srv-"), "{}", localize[1]);
    assert!(localize[1].contains("client_request_id=body-id-1"), "{}", localize[1]);
}
