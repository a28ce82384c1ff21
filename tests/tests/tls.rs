//! TLS on both transports with a real (self-signed, made here) certificate:
//! HTTPS and gRPC-over-TLS answer, plaintext is refused, a key that does not
//! fit the certificate stops the server at start with a message naming it.

mod common;

use std::sync::Arc;

use common::{pb_keyframes, with_token, Server, TOKEN};
use objloc_core::codec::{encode, Codec, CompactParams};
use objloc_demo::Demo;
use objloc_proto::v1 as pb;
use objloc_server::service::Service;
use objloc_server::settings::Settings;
use objloc_server::store::SledStore;
use tonic::transport::{Certificate, Channel, ClientTlsConfig};

fn self_signed(dir: &std::path::Path, name: &str) -> (std::path::PathBuf, std::path::PathBuf, String) {
    let ck = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let (cert, key) = (dir.join(format!("{name}.crt")), dir.join(format!("{name}.key")));
    std::fs::write(&cert, ck.cert.pem()).unwrap();
    std::fs::write(&key, ck.key_pair.serialize_pem()).unwrap();
    (cert, key, ck.cert.pem())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn both_transports_serve_tls_and_refuse_plaintext() {
    let dir = tempfile::tempdir().unwrap();
    let certs = tempfile::tempdir().unwrap();
    let (cert, key, pem) = self_signed(certs.path(), "server");
    let s = Server::start(dir.path(), |st| (st.tls_cert, st.tls_key) = (Some(cert), Some(key))).await;

    // HTTPS, trusting only our certificate.
    let https = reqwest::Client::builder()
        .add_root_certificate(reqwest::Certificate::from_pem(pem.as_bytes()).unwrap())
        .resolve("localhost", s.http)
        .build()
        .unwrap();
    let url = format!("https://localhost:{}/healthz", s.http.port());
    assert_eq!(https.get(&url).send().await.unwrap().text().await.unwrap(), "ok");
    // Plain HTTP to the TLS port gets no answer.
    assert!(reqwest::get(format!("http://{}/healthz", s.http)).await.is_err());
    // A client that does not trust the certificate refuses it.
    assert!(reqwest::Client::builder()
        .tls_built_in_root_certs(false)
        .resolve("localhost", s.http)
        .build()
        .unwrap()
        .get(&url)
        .send()
        .await
        .is_err());

    // gRPC over TLS: upload the demo map and localise a real query.
    let tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&pem)).domain_name("localhost");
    let channel = Channel::from_shared(format!("https://{}", s.grpc)).unwrap().tls_config(tls).unwrap();
    let channel = channel.connect().await.unwrap();
    let demo = Demo::load();
    let upload = with_token(futures::stream::iter(pb_keyframes(&demo)), TOKEN);
    pb::map_admin_client::MapAdminClient::new(channel.clone()).upload_keyframes(upload).await.unwrap();
    let q = &demo.queries[0];
    let answer = pb::localizer_client::LocalizerClient::new(channel)
        .localize(pb::LocalizeRequest {
            objects: Some(pb::ObjectSet {
                payload: encode(&q.objects, Codec::Compact(CompactParams::default())).unwrap().into(),
            }),
            fix: Some(pb::GpsFix { lat: q.lat, lon: q.lon, accuracy_m: Some(10.0), heading_deg: None }),
            request_id: "tls-1".into(),
            timestamp_ns: None,
            extraction_fingerprint: None,
            compact_answer: false,
            attitude: None,
            window: None,
            odometry: None,
            return_matches: false,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(answer.status, pb::localize_response::Status::Localised as i32, "{}", answer.reason);
    // Plaintext gRPC to the TLS port fails.
    let plain = Channel::from_shared(format!("http://{}", s.grpc)).unwrap().connect().await;
    if let Ok(c) = plain {
        assert!(pb::map_admin_client::MapAdminClient::new(c).stats(pb::StatsRequest {}).await.is_err());
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_key_that_does_not_fit_the_certificate_stops_the_start() {
    let dir = tempfile::tempdir().unwrap();
    let certs = tempfile::tempdir().unwrap();
    let (cert, _, _) = self_signed(certs.path(), "one");
    let (_, other_key, _) = self_signed(certs.path(), "two");
    let settings = Settings {
        data_dir: dir.path().to_owned(),
        tls_cert: Some(cert),
        tls_key: Some(other_key.clone()),
        ..Settings::default()
    };
    let service = Arc::new(Service::new(Arc::new(SledStore::open(dir.path()).unwrap()), settings).unwrap());
    let g = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let h = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let err = objloc_server::run(g, h, service, async {}).await.unwrap_err();
    let msg = format!("{err:#}");
    assert!(msg.contains("does not fit") && msg.contains(&other_key.display().to_string()), "{msg}");
    // Half a TLS configuration is refused by validation.
    let half = Settings { tls_key: Some(other_key), ..Settings::default() };
    assert!(half.validate().unwrap_err().contains("tls_cert and tls_key"));
}
