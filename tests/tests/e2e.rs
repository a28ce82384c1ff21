//! End to end: one real server (gRPC + HTTP) on 127.0.0.1 port 0 over a real
//! sled store, the bundled real KITTI demo map uploaded over gRPC, real
//! queries localised over gRPC and HTTP and checked against ground truth.

mod common;

use std::sync::Arc;

use common::{pb_keyframes, upload_demo, with_token, Server, TOKEN};
use objloc_core::codec::{encode, Codec, CompactParams};
use objloc_core::io::pose_from_row_major;
use objloc_core::metrics::pose_error;
use objloc_core::metrics::WRONG_ANSWER_M_DEG;
use objloc_demo::{Demo, DemoQuery};
use objloc_proto::v1 as pb;
use objloc_proto::v1::localizer_client::LocalizerClient;
use tonic::transport::Channel;

/// A GPS fix a few metres off the truth (deterministic per query).
fn fix_of(q: &DemoQuery, i: usize) -> pb::GpsFix {
    let (de, dn) = (((i * 37) % 7) as f64 - 3.0, ((i * 53) % 7) as f64 - 3.0);
    let enu = objloc_core::geo::Enu { lat0: q.lat, lon0: q.lon };
    let (lat, lon) = enu.to_geodetic(de, dn);
    pb::GpsFix { lat, lon, accuracy_m: Some(10.0), heading_deg: None }
}

fn localize_req(q: &DemoQuery, i: usize, codec: Codec) -> pb::LocalizeRequest {
    pb::LocalizeRequest {
        objects: Some(pb::ObjectSet { payload: encode(&q.objects, codec).unwrap().into() }),
        fix: Some(fix_of(q, i)),
        request_id: format!("q{}", q.frame),
        timestamp_ns: Some(i as i64),
        extraction_fingerprint: None,
        compact_answer: false,
        attitude: None,
        window: None,
        odometry: None,
        return_matches: false,
    }
}

/// Planar error (m, yaw °) of an answer against the demo's ground truth.
fn check(demo: &Demo, q: &DemoQuery, t16: &[f64], keyframe: u64) -> (f64, f64) {
    let est = pose_from_row_major(t16).unwrap();
    let truth = demo.t_keyframe_from_query(q, keyframe as u32).unwrap();
    let e = pose_error(&est, &truth);
    (e.rte_planar_m, e.rre_yaw_deg)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn upload_then_localise_real_queries_over_grpc_and_http() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |_| {}).await;
    let demo = Demo::load();
    let up = upload_demo(&s, &demo).await;
    assert_eq!(up.stored as usize, demo.map.len());
    // Idempotent re-upload.
    let again = upload_demo(&s, &demo).await;
    assert_eq!((again.stored, again.unchanged as usize), (0, demo.map.len()));

    let mut client = s.localizer().await;
    let (mut good, mut wrong, mut n) = (0, 0, 0);
    for (i, q) in demo.queries.iter().enumerate() {
        let codec = if i % 2 == 0 { Codec::Compact(CompactParams::default()) } else { Codec::Wire13 };
        let r = client.localize(localize_req(q, i, codec)).await.unwrap().into_inner();
        assert_eq!(r.request_id, format!("q{}", q.frame));
        assert_eq!(r.timestamp_ns, Some(i as i64));
        n += 1;
        if r.status == pb::localize_response::Status::Localised as i32 {
            assert_eq!(r.t_tile_from_vehicle.len(), 16);
            assert_eq!(r.covariance.len(), 36);
            let (dxy, dyaw) = check(&demo, q, &r.t_keyframe_from_vehicle, r.keyframe);
            if dxy < 0.5 && dyaw < 2.0 {
                good += 1;
            } else if dxy > WRONG_ANSWER_M_DEG.0 || dyaw > WRONG_ANSWER_M_DEG.1 {
                wrong += 1;
            }
        } else {
            assert!(!r.reason.is_empty());
        }
    }
    eprintln!("gRPC: {good}/{n} within 0.5 m / 2° planar, {wrong} wrong-confident");
    assert!(good as f64 >= 0.9 * n as f64, "{good}/{n}");
    assert_eq!(wrong, 0);

    // HTTP, JSON and octet-stream, on a few queries.
    let http = reqwest::Client::new();
    for (i, q) in demo.queries.iter().enumerate().step_by(10) {
        let fix = fix_of(q, i);
        let objects = objloc_core::io::http_json::objects(&q.objects);
        let body = serde_json::json!({"lat": fix.lat, "lon": fix.lon, "accuracy_m": 10, "heading_deg": null, "request_id": "h", "objects": objects});
        let v: serde_json::Value =
            http.post(s.url("/v1/localize")).json(&body).send().await.unwrap().json().await.unwrap();
        assert_eq!(v["request_id"], "h");
        if v["status"] == "localised" {
            let t: Vec<f64> = serde_json::from_value(v["t_keyframe_from_vehicle"].clone()).unwrap();
            let (dxy, _) = check(&demo, q, &t, v["keyframe"].as_u64().unwrap());
            assert!(dxy < 0.5, "HTTP JSON query {}: {dxy:.2} m", q.frame);
            assert!(v["lat"].as_f64().unwrap().is_finite() && v["covariance"].as_array().unwrap().len() == 36);
        }
        let bytes = encode(&q.objects, Codec::Compact(CompactParams::default())).unwrap();
        let v: serde_json::Value = http
            .post(s.url(&format!("/v1/localize?lat={}&lon={}&accuracy_m=10", fix.lat, fix.lon)))
            .header("content-type", "application/octet-stream")
            .body(bytes)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        assert!(v["status"] == "localised" || v["status"] == "not_localised", "{v}");
    }

    // Metrics show the traffic.
    let m = http.get(s.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(m.contains("objloc_requests_total") && m.contains("objloc_localisations_total"), "{m}");
    assert!(m.contains("objloc_store_keyframes"));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn writes_need_the_token_and_bad_requests_change_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |st| st.max_request_bytes = 64 * 1024).await;
    let demo = Demo::load();
    let mut admin = s.admin().await;
    // Missing and wrong tokens.
    let r = admin.upload_keyframes(tonic::Request::new(futures::stream::iter(pb_keyframes(&demo)))).await;
    assert_eq!(r.unwrap_err().code(), tonic::Code::Unauthenticated);
    let r = admin.upload_keyframes(with_token(futures::stream::iter(pb_keyframes(&demo)), "wrong-token-123")).await;
    assert_eq!(r.unwrap_err().code(), tonic::Code::Unauthenticated);
    assert_eq!(admin.stats(pb::StatsRequest {}).await.unwrap().into_inner().keyframes, 0);
    // One bad keyframe (NaN latitude) in a batch: nothing is written.
    let mut reqs = pb_keyframes(&demo);
    reqs[0].keyframes[5].lat = f64::NAN;
    let r = admin.upload_keyframes(with_token(futures::stream::iter(reqs), TOKEN)).await;
    let e = r.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("not a valid position"), "{}", e.message());
    assert_eq!(admin.stats(pb::StatsRequest {}).await.unwrap().into_inner().keyframes, 0);
    // Issue 14: an absurd height, an empty keyframe, one id twice in an upload.
    for (spoil, what) in [
        (
            Box::new(|r: &mut Vec<pb::UploadRequest>| r[0].keyframes[3].height_m = 1e300)
                as Box<dyn Fn(&mut Vec<pb::UploadRequest>)>,
            "beyond ±20000 m",
        ),
        (
            Box::new(|r: &mut Vec<pb::UploadRequest>| {
                r[0].keyframes[3].objects = Some(pb::ObjectSet {
                    payload: objloc_core::codec::encode(&objloc_core::ObjectSet::default(), Codec::Wire13)
                        .unwrap()
                        .into(),
                })
            }),
            "has no objects",
        ),
        (Box::new(|r: &mut Vec<pb::UploadRequest>| r[1].keyframes[0].id = r[0].keyframes[0].id), "appears twice"),
    ] {
        let mut reqs = pb_keyframes(&demo);
        spoil(&mut reqs);
        let e = admin.upload_keyframes(with_token(futures::stream::iter(reqs), TOKEN)).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains(what), "{}", e.message());
        assert_eq!(admin.stats(pb::StatsRequest {}).await.unwrap().into_inner().keyframes, 0);
    }
    // A huge tile key (within the request limit) is not echoed back whole.
    let huge = format!("17-{}-1", "9".repeat(30_000));
    let e = admin.get_tile(pb::GetTileRequest { key: huge }).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(
        e.message().contains("tile key") && e.message().len() < 300,
        "{} bytes: {}",
        e.message().len(),
        &e.message()[..80]
    );
    upload_demo(&s, &demo).await;
    let before = admin.stats(pb::StatsRequest {}).await.unwrap().into_inner();

    let mut client = s.localizer().await;
    let q = &demo.queries[0];
    let mut bad = localize_req(q, 0, Codec::Wire13);
    bad.objects = Some(pb::ObjectSet { payload: vec![b'O', b'L', 1, 1, 1, 0, 5, 0, 0].into() });
    let e = client.localize(bad).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("truncated"), "{}", e.message());
    let mut other_labels = localize_req(q, 0, Codec::Wire13);
    let mut p = other_labels.objects.take().unwrap().payload.to_vec();
    p[4] = 9;
    other_labels.objects = Some(pb::ObjectSet { payload: p.into() });
    assert_eq!(client.localize(other_labels).await.unwrap_err().code(), tonic::Code::FailedPrecondition);
    let mut far = localize_req(q, 0, Codec::Wire13);
    far.fix.as_mut().unwrap().lat = 91.0;
    assert_eq!(client.localize(far).await.unwrap_err().code(), tonic::Code::InvalidArgument);

    let http = reqwest::Client::new();
    let post = |body: serde_json::Value| http.post(s.url("/v1/localize")).json(&body).send();
    let r = post(serde_json::json!({"lat": q.lat, "lon": q.lon, "objects": [{"x": 1, "y": 2, "z": 0, "class": 99}]}))
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    assert!(r.text().await.unwrap().contains("class 99"));
    let r = post(serde_json::json!({"lat": q.lat, "lon": q.lon, "objects": [{"x": 1e9, "y": 2, "z": 0, "class": 80}]}))
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    let r = http
        .post(s.url("/v1/localize"))
        .header("content-type", "application/json")
        .body("{\"lat\": 1,")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    let r = http.post(s.url("/v1/localize")).header("content-type", "text/plain").body("x").send().await.unwrap();
    assert_eq!(r.status(), 400);
    let r = http
        .post(s.url("/v1/localize?lat=49&lon=8.4"))
        .header("content-type", "application/octet-stream")
        .body(vec![0u8; 100 * 1024])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 413);
    // HTTP writes without a token.
    let key = before_key(&http, &s).await;
    assert_eq!(http.delete(s.url(&format!("/v1/tiles/{key}"))).send().await.unwrap().status(), 401);
    let r = http
        .post(s.url("/v1/keyframes"))
        .bearer_auth("nope-nope-nope")
        .json(&serde_json::json!({"keyframes": []}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    let after = admin.stats(pb::StatsRequest {}).await.unwrap().into_inner();
    assert_eq!((before.keyframes, before.bytes), (after.keyframes, after.bytes), "the store is unchanged");

    // With the token, a tile can be read and deleted.
    let tile: serde_json::Value =
        http.get(s.url(&format!("/v1/tiles/{key}"))).send().await.unwrap().json().await.unwrap();
    let n = tile["keyframes"].as_u64().unwrap();
    let r: serde_json::Value =
        http.delete(s.url(&format!("/v1/tiles/{key}"))).bearer_auth(TOKEN).send().await.unwrap().json().await.unwrap();
    assert_eq!(r["deleted"].as_u64().unwrap(), n);
    assert_eq!(http.get(s.url(&format!("/v1/tiles/{key}"))).send().await.unwrap().status(), 404);
    assert_eq!(http.get(s.url("/v1/tiles/garbage")).send().await.unwrap().status(), 400);
    // Writes, and only writes, are in the append-only audit log; tokens are not.
    let audit = std::fs::read_to_string(dir.path().join("audit.log")).unwrap();
    let ops: Vec<serde_json::Value> = audit.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(ops.iter().map(|o| o["op"].as_str().unwrap()).collect::<Vec<_>>(), ["upload", "delete_tile"]);
    assert!(!audit.contains(TOKEN));
    s.stop().await;
}

async fn before_key(http: &reqwest::Client, s: &Server) -> String {
    let tiles: serde_json::Value = http.get(s.url("/v1/tiles")).send().await.unwrap().json().await.unwrap();
    let list = tiles["tiles"].as_array().unwrap();
    assert!(list.len() >= 2, "the demo map spans several tiles: {tiles}");
    list[0]["key"].as_str().unwrap().to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_map_persists_across_restarts() {
    let dir = tempfile::tempdir().unwrap();
    let demo = Demo::load();
    let s = Server::start(dir.path(), |_| {}).await;
    upload_demo(&s, &demo).await;
    s.stop().await;
    let s = Server::start(dir.path(), |_| {}).await;
    let st = s.admin().await.stats(pb::StatsRequest {}).await.unwrap().into_inner();
    assert_eq!(st.keyframes as usize, demo.map.len());
    let r = s.localizer().await.localize(localize_req(&demo.queries[3], 3, Codec::Wire13)).await.unwrap().into_inner();
    assert_eq!(r.status, pb::localize_response::Status::Localised as i32, "{}", r.reason);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_concurrent_burst_completes_without_errors() {
    let dir = tempfile::tempdir().unwrap();
    let demo = Arc::new(Demo::load());
    let s = Server::start(dir.path(), |_| {}).await;
    upload_demo(&s, &demo).await;
    let channel = Channel::from_shared(format!("http://{}", s.grpc)).unwrap().connect().await.unwrap();
    let mut tasks = Vec::new();
    for c in 0..64 {
        let (channel, demo) = (channel.clone(), Arc::clone(&demo));
        tasks.push(tokio::spawn(async move {
            let mut client = LocalizerClient::new(channel);
            let mut localised = 0;
            for r in 0..50 {
                let i = (c * 50 + r) % demo.queries.len();
                let resp = client
                    .localize(localize_req(&demo.queries[i], i, Codec::Compact(CompactParams::default())))
                    .await
                    .unwrap();
                localised += usize::from(resp.into_inner().status == pb::localize_response::Status::Localised as i32);
            }
            localised
        }));
    }
    let mut total = 0;
    for t in tasks {
        total += t.await.unwrap();
    }
    assert!(total > 64 * 50 * 8 / 10, "{total} of 3200 localised");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_route_of_the_openapi_document_answers() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |_| {}).await;
    let http = reqwest::Client::new();
    let doc: serde_json::Value = http.get(s.url("/openapi.json")).send().await.unwrap().json().await.unwrap();
    let paths = doc["paths"].as_object().unwrap();
    for route in [
        "/v1/localize",
        "/v1/keyframes",
        "/v1/tiles",
        "/v1/tiles/{key}",
        "/healthz",
        "/readyz",
        "/metrics",
        "/openapi.json",
        "/",
        "/console/{file}",
        "/v1/tiles/{key}/view",
        "/v1/trajectory",
        "/v1/recent",
    ] {
        assert!(paths.contains_key(route), "{route} missing from the document");
    }
    for (path, item) in paths {
        for method in item.as_object().unwrap().keys().filter(|m| *m != "parameters") {
            let url = s.url(&path.replace("{key}", "17-1-1").replace("{file}", "app.js"));
            let r = match method.as_str() {
                "get" => http.get(&url).send().await.unwrap(),
                "post" => http.post(&url).json(&serde_json::json!({})).send().await.unwrap(),
                "delete" => http.delete(&url).send().await.unwrap(),
                other => panic!("unexpected method {other}"),
            };
            assert!(r.status() != 404 || path.contains("{key}"), "{method} {path}: {}", r.status());
            assert_ne!(r.status(), 405, "{method} {path}");
        }
    }
    // Every route was timed and counted, by its route pattern.
    let metrics = http.get(s.url("/metrics")).send().await.unwrap().text().await.unwrap();
    for path in paths.keys() {
        assert!(metrics.contains(&format!("route=\"{path}\"")), "{path} not counted:\n{metrics}");
    }
    // The document is generated from the types the server sends: every key of
    // a real answer is in the answer's schema, and the 504 of a deadline too.
    let answer: serde_json::Value = http
        .post(s.url("/v1/localize"))
        .json(&serde_json::json!({"lat": 49.0112, "lon": 8.4233, "objects": [{"x": 1.0, "y": 2.0, "z": 0.0, "class": 80}]}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let schema = &doc["components"]["schemas"]["LocalizeJson"]["properties"];
    for key in answer.as_object().unwrap().keys() {
        assert!(schema.get(key).is_some(), "answer key {key} missing from the OpenAPI schema");
    }
    for key in ["rmse_m", "keyframes_tried", "times", "timestamp_ns"] {
        assert!(schema.get(key).is_some(), "{key}");
    }
    assert!(doc["paths"]["/v1/localize"]["post"]["responses"].get("504").is_some());
    let ready: serde_json::Value = http.get(s.url("/readyz")).send().await.unwrap().json().await.unwrap();
    assert_eq!(ready["ready"], true);
    assert_eq!(http.get(s.url("/healthz")).send().await.unwrap().text().await.unwrap(), "ok");
    // The standard gRPC health service answers for both services.
    let channel = Channel::from_shared(format!("http://{}", s.grpc)).unwrap().connect().await.unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    for service in ["objloc.v1.Localizer", "objloc.v1.MapAdmin"] {
        let r =
            health.check(tonic_health::pb::HealthCheckRequest { service: service.into() }).await.unwrap().into_inner();
        assert_eq!(r.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32, "{service}");
    }
    // gRPC server reflection lists our services (what grpcurl asks first).
    use tonic_reflection::pb::v1::{
        server_reflection_client::ServerReflectionClient, server_reflection_request, server_reflection_response,
        ServerReflectionRequest,
    };
    let channel = Channel::from_shared(format!("http://{}", s.grpc)).unwrap().connect().await.unwrap();
    let ask = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(server_reflection_request::MessageRequest::ListServices(String::new())),
    };
    let mut answers = ServerReflectionClient::new(channel)
        .server_reflection_info(futures::stream::iter([ask]))
        .await
        .unwrap()
        .into_inner();
    let answer = answers.message().await.unwrap().unwrap();
    let Some(server_reflection_response::MessageResponse::ListServicesResponse(list)) = answer.message_response else {
        panic!("reflection answered {answer:?}");
    };
    let names: Vec<&str> = list.service.iter().map(|s| s.name.as_str()).collect();
    for service in ["objloc.v1.Localizer", "objloc.v1.MapAdmin", "grpc.health.v1.Health"] {
        assert!(names.contains(&service), "{service} not in {names:?}");
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_vehicle_streams_queries_and_gets_one_answer_each() {
    let dir = tempfile::tempdir().unwrap();
    let demo = Demo::load();
    let s = Server::start(dir.path(), |_| {}).await;
    upload_demo(&s, &demo).await;
    let reqs: Vec<pb::LocalizeRequest> = demo
        .queries
        .iter()
        .enumerate()
        .take(20)
        .map(|(i, q)| localize_req(q, i, Codec::Compact(CompactParams::default())))
        .collect();
    let mut answers = s.localizer().await.localize_stream(futures::stream::iter(reqs)).await.unwrap().into_inner();
    let mut n = 0;
    while let Some(r) = answers.message().await.unwrap() {
        let q = &demo.queries[n];
        assert_eq!(r.request_id, format!("q{}", q.frame), "answers come back in order");
        assert_eq!(r.status, pb::localize_response::Status::Localised as i32, "{}", r.reason);
        let (dxy, dyaw) = check(&demo, q, &r.t_keyframe_from_vehicle, r.keyframe);
        assert!(dxy < 0.5 && dyaw < 2.0, "stream query {}: {dxy:.2} m {dyaw:.2}°", q.frame);
        n += 1;
    }
    assert_eq!(n, 20);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_item_gets_an_error_item_and_the_stream_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let demo = Demo::load();
    let s = Server::start(dir.path(), |_| {}).await;
    upload_demo(&s, &demo).await;
    let mut reqs: Vec<pb::LocalizeRequest> =
        demo.queries.iter().enumerate().take(6).map(|(i, q)| localize_req(q, i, Codec::Wire13)).collect();
    reqs[2].fix = None; // invalid: no fix
    reqs[4].objects = Some(pb::ObjectSet { payload: b"OL not a set".to_vec().into() }); // invalid: undecodable
    let mut answers = s.localizer().await.localize_stream(futures::stream::iter(reqs)).await.unwrap().into_inner();
    let mut got = Vec::new();
    while let Some(r) = answers.message().await.unwrap() {
        got.push(r);
    }
    assert_eq!(got.len(), 6, "one answer per item, the bad ones included");
    for (i, r) in got.iter().enumerate() {
        if i == 2 || i == 4 {
            let e = r.error.as_ref().unwrap_or_else(|| panic!("item {i} has no error"));
            assert_eq!((e.code, e.kind.as_str()), (tonic::Code::InvalidArgument as i32, "invalid_argument"), "{e:?}");
            assert_eq!(r.status, pb::localize_response::Status::NotLocalised as i32);
        } else {
            assert!(r.error.is_none());
            assert_eq!(r.status, pb::localize_response::Status::Localised as i32, "item {i}: {}", r.reason);
        }
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clients_over_their_rate_are_refused_quickly() {
    let dir = tempfile::tempdir().unwrap();
    let demo = Demo::load();
    let s = Server::start(dir.path(), |st| {
        st.rate_limit_per_s = 2.0;
        st.rate_limit_burst = 5.0;
    })
    .await;
    upload_demo(&s, &demo).await;
    let mut client = s.localizer().await;
    let mut codes = Vec::new();
    for i in 0..12 {
        match client.localize(localize_req(&demo.queries[i], i, Codec::Wire13)).await {
            Ok(_) => codes.push(tonic::Code::Ok),
            Err(e) => codes.push(e.code()),
        }
    }
    let ok = codes.iter().filter(|c| **c == tonic::Code::Ok).count();
    assert!((5..=7).contains(&ok), "{codes:?}");
    assert!(codes.iter().all(|c| *c == tonic::Code::Ok || *c == tonic::Code::ResourceExhausted), "{codes:?}");
    // HTTP shares the budget of the same peer: 429 with a reason.
    let q = &demo.queries[0];
    let r = reqwest::Client::new()
        .post(s.url("/v1/localize"))
        .json(
            &serde_json::json!({"lat": q.lat, "lon": q.lon, "objects": [{"x": 1.0, "y": 2.0, "z": 0.0, "class": 80}]}),
        )
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 429);
    assert!(r.text().await.unwrap().contains("rate_limited"));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_map_records_its_extraction_fingerprint_and_refuses_other_extractions() {
    let dir = tempfile::tempdir().unwrap();
    let demo = Demo::load();
    let s = Server::start(dir.path(), |_| {}).await;
    let (ours, theirs) = (0x0123_4567_89ab_cdef_u64, 0xfeed_0000_0000_0001_u64);
    let mut reqs = pb_keyframes(&demo);
    for k in reqs.iter_mut().flat_map(|r| r.keyframes.iter_mut()) {
        k.extraction_fingerprint = Some(ours);
    }
    let mut admin = s.admin().await;
    admin.upload_keyframes(with_token(futures::stream::iter(reqs), TOKEN)).await.unwrap();
    let stats = admin.stats(pb::StatsRequest {}).await.unwrap().into_inner();
    assert_eq!(stats.extraction_fingerprint, "0123456789abcdef");

    // A keyframe extracted otherwise is refused and nothing changes.
    let mut other = pb_keyframes(&demo).remove(0);
    other.keyframes.truncate(1);
    other.keyframes[0].id = 999_999;
    other.keyframes[0].extraction_fingerprint = Some(theirs);
    let err = admin.upload_keyframes(with_token(futures::stream::iter([other]), TOKEN)).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::FailedPrecondition, "{err}");
    assert!(err.message().contains("feed000000000001") && err.message().contains("0123456789abcdef"), "{err}");
    assert_eq!(admin.stats(pb::StatsRequest {}).await.unwrap().into_inner().keyframes, stats.keyframes);

    // Queries: the map's fingerprint or none are served; another is refused, over gRPC and HTTP.
    let q = &demo.queries[0];
    let mut localizer = s.localizer().await;
    for (fp, ok) in [(Some(ours), true), (None, true), (Some(theirs), false)] {
        let mut req = localize_req(q, 0, Codec::Compact(CompactParams::default()));
        req.extraction_fingerprint = fp;
        let r = localizer.localize(req).await;
        assert_eq!(r.is_ok(), ok, "{fp:?}: {r:?}");
        if let Err(e) = r {
            assert_eq!(e.code(), tonic::Code::FailedPrecondition);
        }
    }
    let body = encode(&q.objects, Codec::Compact(CompactParams::default())).unwrap();
    let url = s.url(&format!("/v1/localize?lat={}&lon={}&extraction_fingerprint={theirs:016x}", q.lat, q.lon));
    let r = reqwest::Client::new()
        .post(url)
        .header("content-type", "application/octet-stream")
        .body(body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 409);
    assert_eq!(r.json::<serde_json::Value>().await.unwrap()["error"], "extraction_mismatch");
    s.stop().await;
}

/// With a biased GPS (15 m off, as in an urban canyon) and one keyframe tried
/// per query, a stream that ranks keyframes around its previous answers
/// localises more of the second drive than independent calls do.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_uses_its_previous_pose_as_a_prior() {
    let dir = tempfile::tempdir().unwrap();
    let demo = Demo::load();
    let s = Server::start(dir.path(), |st| st.max_keyframes_tried = 1).await;
    upload_demo(&s, &demo).await;
    let biased = |i: usize, q: &DemoQuery| {
        let mut r = localize_req(q, i, Codec::Compact(CompactParams::default()));
        let (lat, lon) = objloc_core::geo::Enu { lat0: q.lat, lon0: q.lon }.to_geodetic(12.0, -9.0);
        r.fix = Some(pb::GpsFix { lat, lon, accuracy_m: Some(20.0), heading_deg: None });
        r.timestamp_ns = Some(i64::from(q.frame) * 100_000_000); // KITTI's 10 Hz
        r
    };
    let good = |r: &pb::LocalizeResponse, q: &DemoQuery| {
        r.status == pb::localize_response::Status::Localised as i32 && {
            let (dxy, dyaw) = check(&demo, q, &r.t_keyframe_from_vehicle, r.keyframe);
            dxy < 0.5 && dyaw < 2.0
        }
    };
    let mut localizer = s.localizer().await;
    let mut unary = 0;
    for (i, q) in demo.queries.iter().enumerate() {
        let r = localizer.localize(biased(i, q)).await.unwrap().into_inner();
        assert!(!r.used_prior);
        unary += usize::from(good(&r, q));
    }
    let reqs: Vec<_> = demo.queries.iter().enumerate().map(|(i, q)| biased(i, q)).collect();
    let mut answers = localizer.localize_stream(futures::stream::iter(reqs)).await.unwrap().into_inner();
    let (mut streamed, mut with_prior, mut n) = (0, 0, 0);
    while let Some(r) = answers.message().await.unwrap() {
        streamed += usize::from(good(&r, &demo.queries[n]));
        with_prior += usize::from(r.used_prior);
        n += 1;
    }
    println!("biased GPS, 1 keyframe tried: unary {unary}/{n}, stream {streamed}/{n} ({with_prior} with a prior)");
    assert!(with_prior > n / 2, "{with_prior}/{n} answers used a prior");
    assert!(streamed > unary, "stream {streamed} vs unary {unary}");
    s.stop().await;
}

/// The server localises with the learned network too (ONNX Runtime in the
/// server process; `scripts/test.sh` installs the library).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_server_localises_with_the_learned_and_hybrid_matchers() {
    use objloc_server::settings::MatcherKind;
    let demo = Demo::load();
    for kind in [MatcherKind::Learned, MatcherKind::Hybrid] {
        let dir = tempfile::tempdir().unwrap();
        let s = Server::start(dir.path(), |st| st.matcher = kind).await;
        upload_demo(&s, &demo).await;
        let mut localizer = s.localizer().await;
        let (mut good, mut n) = (0, 0);
        for (i, q) in demo.queries.iter().enumerate().step_by(6) {
            let r = localizer.localize(localize_req(q, i, Codec::Compact(CompactParams::default()))).await.unwrap();
            let r = r.into_inner();
            n += 1;
            if r.status == pb::localize_response::Status::Localised as i32 {
                let (dxy, dyaw) = check(&demo, q, &r.t_keyframe_from_vehicle, r.keyframe);
                good += usize::from(dxy < 0.5 && dyaw < 2.0);
            }
        }
        println!("{kind:?}: {good}/{n} demo queries within 0.5 m / 2°");
        assert!(good * 10 >= n * 8, "{kind:?}: {good}/{n}");
        s.stop().await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fix_heading_is_a_prior_that_refuses_contradicting_answers() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |_| {}).await;
    let demo = Demo::load();
    upload_demo(&s, &demo).await;
    let mut client = s.localizer().await;
    let (mut agreeing, mut opposed) = (0, 0);
    for (i, q) in demo.queries.iter().enumerate().step_by(8) {
        let free = client.localize(localize_req(q, i, Codec::Wire13)).await.unwrap().into_inner();
        if free.status != pb::localize_response::Status::Localised as i32 {
            continue;
        }
        let with_heading = |h: f64| {
            let mut r = localize_req(q, i, Codec::Wire13);
            r.fix.as_mut().unwrap().heading_deg = Some(h.rem_euclid(360.0));
            r
        };
        let same = client.localize(with_heading(free.heading_deg + 20.0)).await.unwrap().into_inner();
        assert_eq!(same.status, pb::localize_response::Status::Localised as i32, "{}", same.reason);
        agreeing += 1;
        let back = client.localize(with_heading(free.heading_deg + 180.0)).await.unwrap().into_inner();
        assert_eq!(back.status, pb::localize_response::Status::NotLocalised as i32);
        assert!(back.reason.contains("heading"), "{}", back.reason);
        opposed += 1;
    }
    assert!(agreeing >= 5 && opposed == agreeing, "{agreeing} {opposed}");
    // An impossible heading is a bad request, not an answer.
    let mut r = localize_req(&demo.queries[0], 0, Codec::Wire13);
    r.fix.as_mut().unwrap().heading_deg = Some(400.0);
    let e = client.localize(r).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn compact_answers_over_grpc_and_http_agree_with_the_full_answer() {
    use objloc_core::codec::answer::{decode_answer, ReasonCode, ANSWER_CONTENT_TYPE};
    use prost::Message as _;
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |_| {}).await;
    let demo = Demo::load();
    upload_demo(&s, &demo).await;
    let mut client = s.localizer().await;
    let http = reqwest::Client::new();
    let mut localised = 0;
    for (i, q) in demo.queries.iter().enumerate().step_by(6) {
        let full = client.localize(localize_req(q, i, Codec::Wire13)).await.unwrap().into_inner();
        let compact = client
            .localize(pb::LocalizeRequest { compact_answer: true, ..localize_req(q, i, Codec::Wire13) })
            .await
            .unwrap()
            .into_inner();
        assert!(compact.encoded_len() + 5 <= 64, "{} B", compact.encoded_len() + 5);
        assert!(compact.t_tile_from_vehicle.is_empty() && compact.reason.is_empty(), "only the compact field is set");
        let a = decode_answer(&compact.compact).unwrap();
        assert_eq!(a.map_version, full.map_version);
        assert!(full.map_version >= 1, "the demo upload is a write");
        if full.status != pb::localize_response::Status::Localised as i32 {
            assert_ne!(a.reason, ReasonCode::None);
            continue;
        }
        localised += 1;
        let p = a.pose.unwrap();
        assert_eq!(p.tile.to_string(), full.tile);
        let t_full = pose_from_row_major(&full.t_tile_from_vehicle).unwrap();
        let d = t_full.inverse() * p.t_tile_from_vehicle;
        assert!(d.translation.vector.norm() < 1e-3 && d.rotation.angle().to_degrees() < 0.01);
        assert!((p.sigma_xyz_m[0] / full.covariance[0].sqrt() - 1.0).abs() < 0.05);
        // HTTP: the same answer with Accept: application/x-objloc-answer.
        let fix = fix_of(q, i);
        let body = encode(&q.objects, Codec::Wire13).unwrap();
        let r = http
            .post(s.url(&format!("/v1/localize?lat={}&lon={}&accuracy_m=10", fix.lat, fix.lon)))
            .header("content-type", "application/octet-stream")
            .header("accept", ANSWER_CONTENT_TYPE)
            .body(body)
            .send()
            .await
            .unwrap();
        assert_eq!(r.headers()["content-type"], ANSWER_CONTENT_TYPE);
        let h = decode_answer(&r.bytes().await.unwrap()).unwrap();
        assert_eq!(h.pose.unwrap().tile, p.tile);
    }
    assert!(localised >= 10, "{localised}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn token_guessing_is_logged_counted_and_slowed() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |st| {
        st.auth_failures_per_s = 0.5;
        st.auth_failure_burst = 10.0;
    })
    .await;
    let mut admin = s.admin().await;
    let mut codes = Vec::new();
    for i in 0..200 {
        let req = with_token(pb::DeleteTileRequest { key: "17-1-1".into() }, &format!("guess-{i:010}"));
        codes.push(admin.delete_tile(req).await.unwrap_err().code());
    }
    let unauthenticated = codes.iter().filter(|c| **c == tonic::Code::Unauthenticated).count();
    let exhausted = codes.iter().filter(|c| **c == tonic::Code::ResourceExhausted).count();
    // 200 guesses in well under a second: the burst of 10 (and maybe one
    // refill) is checked, the rest refused unchecked.
    assert!(
        (10..=12).contains(&unauthenticated) && unauthenticated + exhausted == 200,
        "{unauthenticated} {exhausted}"
    );
    let metrics = reqwest::get(s.url("/metrics")).await.unwrap().text().await.unwrap();
    let failures: f64 = metrics
        .lines()
        .find(|l| l.starts_with("objloc_auth_failures_total"))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0);
    assert!(failures >= 200.0, "objloc_auth_failures_total = {failures}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_oversized_body_gets_the_json_error_shape() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |st| st.max_request_bytes = 4096).await;
    let r = reqwest::Client::new()
        .post(s.url("/v1/localize?lat=49.0&lon=8.4"))
        .header("content-type", "application/octet-stream")
        .body(vec![0u8; 10_000])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 413);
    assert!(r.headers()["content-type"].to_str().unwrap().starts_with("application/json"));
    let v: serde_json::Value = r.json().await.unwrap();
    assert_eq!(v["error"], "too_large", "{v}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_upload_without_a_token_is_refused_before_its_body_is_read() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |st| st.max_upload_bytes = 64 * 1024).await;
    // gRPC: a stream that sends one message and then never ends. Without a
    // token the answer comes at once; were the stream read first, never.
    let demo = Demo::load();
    let first = pb_keyframes(&demo).into_iter().next().unwrap();
    let endless = futures::StreamExt::chain(futures::stream::iter(vec![first]), futures::stream::pending());
    let r = tokio::time::timeout(std::time::Duration::from_secs(5), s.admin().await.upload_keyframes(endless)).await;
    assert_eq!(r.expect("answered without waiting for the stream").unwrap_err().code(), tonic::Code::Unauthenticated);
    // HTTP: the request announces 200 KiB but sends only part of it and
    // then waits. Without a token the answer (401) comes before the body is
    // complete; with it, the server stops reading at the 64 KiB upload
    // limit (413). A raw socket, because an HTTP client that is still
    // writing when the server answers and closes may report the close
    // instead of the answer.
    let (status, _) = partial_post(s.http, "/v1/keyframes", None, 200 * 1024, 1024).await;
    assert_eq!(status, 401);
    let (status, body) = partial_post(s.http, "/v1/keyframes", Some(TOKEN), 200 * 1024, 100 * 1024).await;
    assert_eq!(status, 413, "{body}");
    assert!(body.contains("too_large"), "{body}");
    s.stop().await;
}

/// POSTs a JSON body of `announced` bytes of which only the first `sent` go
/// out, then reads the answer without closing: (status, body text). Gives up
/// after 5 s, which fails the test (the server waited for the rest).
async fn partial_post(
    addr: std::net::SocketAddr,
    path: &str,
    token: Option<&str>,
    announced: usize,
    sent: usize,
) -> (u16, String) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let (mut rx, mut tx) = tokio::net::TcpStream::connect(addr).await.unwrap().into_split();
    let auth = token.map(|t| format!("authorization: Bearer {t}\r\n")).unwrap_or_default();
    let head = format!(
        "POST {path} HTTP/1.1\r\nhost: {addr}\r\ncontent-type: application/json\r\n{auth}content-length: {announced}\r\n\r\n"
    );
    // The writer runs on its own: the server may answer and stop reading
    // before all of `sent` is written, and a failed or stalled write is then
    // expected, not an error of the test. It holds the socket open after.
    let writer = tokio::spawn(async move {
        let _ = tx.write_all(head.as_bytes()).await;
        let _ = tx.write_all(&vec![b' '; sent]).await;
        std::future::pending::<()>().await;
        drop(tx);
    });
    let mut answer = Vec::new();
    let read = async {
        let mut buf = [0u8; 4096];
        loop {
            match rx.read(&mut buf).await {
                Ok(0) | Err(_) => break,
                Ok(n) => answer.extend_from_slice(&buf[..n]),
            }
            if let Some(text) = complete_response(&answer) {
                return text;
            }
        }
        String::from_utf8_lossy(&answer).into_owned()
    };
    let text = tokio::time::timeout(std::time::Duration::from_secs(5), read)
        .await
        .expect("answered before the body was complete");
    let status =
        text.split(' ').nth(1).and_then(|c| c.parse().ok()).unwrap_or_else(|| panic!("no status line in {text:?}"));
    let body = text.split_once("\r\n\r\n").map(|(_, b)| b.to_string()).unwrap_or_default();
    writer.abort();
    (status, body)
}

/// The response text once its head and `content-length` bytes of body are in.
fn complete_response(bytes: &[u8]) -> Option<String> {
    let text = String::from_utf8_lossy(bytes);
    let (head, body) = text.split_once("\r\n\r\n")?;
    let length: usize = head
        .lines()
        .find_map(|l| l.to_ascii_lowercase().strip_prefix("content-length:").map(|v| v.trim().parse().unwrap_or(0)))
        .unwrap_or(0);
    (body.len() >= length).then(|| text.into_owned())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_never_finishes_its_request_head_is_dropped() {
    // Issue 14 (no header read timeout): a slow-loris client held its
    // connection, and the memory behind it, for as long as it liked.
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |st| st.http_header_read_timeout_ms = 300).await;
    let mut tcp = tokio::net::TcpStream::connect(s.http).await.unwrap();
    tcp.write_all(b"POST /v1/localize HTTP/1.1\r\nhost: objloc\r\n").await.unwrap();
    let started = std::time::Instant::now();
    let mut rest = Vec::new();
    let closed = tokio::time::timeout(std::time::Duration::from_secs(5), tcp.read_to_end(&mut rest)).await;
    assert!(closed.is_ok(), "the server still holds a connection with half a request head after 5 s");
    assert!(started.elapsed() >= std::time::Duration::from_millis(250), "dropped before its timeout");
    // Whole requests are served as before.
    assert!(reqwest::get(s.url("/healthz")).await.unwrap().status().is_success());
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_trickles_its_body_gets_408_and_is_dropped() {
    // Issue 14 (no body read timeout): a client that sent a head and then
    // its body a byte at a time held the connection and its buffer as long
    // as it kept trickling.
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |st| st.http_body_read_timeout_ms = 400).await;
    let mut tcp = tokio::net::TcpStream::connect(s.http).await.unwrap();
    tcp.write_all(b"POST /v1/localize HTTP/1.1\r\nhost: objloc\r\ncontent-type: application/json\r\ncontent-length: 100000\r\n\r\n{")
        .await
        .unwrap();
    let started = std::time::Instant::now();
    let (mut read, mut write) = tcp.into_split();
    // One byte every 50 ms, for far longer than the timeout.
    let trickle = tokio::spawn(async move {
        for _ in 0..200 {
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
            if write.write_all(b" ").await.is_err() {
                break;
            }
        }
    });
    let mut answer = Vec::new();
    let closed = tokio::time::timeout(std::time::Duration::from_secs(5), read.read_to_end(&mut answer)).await;
    trickle.abort();
    assert!(closed.is_ok(), "the server still reads a trickled body after 5 s");
    let elapsed = started.elapsed();
    assert!(elapsed >= std::time::Duration::from_millis(350), "answered before the timeout ({elapsed:?})");
    let text = String::from_utf8_lossy(&answer);
    assert!(text.starts_with("HTTP/1.1 408"), "{text}");
    assert!(text.contains("\"error\":\"body_timeout\""), "the JSON error shape: {text}");
    let metrics = reqwest::get(s.url("/metrics")).await.unwrap().text().await.unwrap();
    assert!(metrics.contains("objloc_body_timeouts_total 1"), "counted");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_keep_alive_connection_is_closed_after_the_header_timeout() {
    // Issue 14 (no idle timeout): a client that made one request and kept
    // its connection open without another held it for ever. hyper's header
    // read timer also runs while a kept-alive connection waits for its next
    // request head, so `http_header_read_timeout_ms` is the idle bound; this
    // test pins that (it fails if a hyper upgrade changes it).
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |st| st.http_header_read_timeout_ms = 300).await;
    let mut tcp = tokio::net::TcpStream::connect(s.http).await.unwrap();
    tcp.write_all(b"GET /healthz HTTP/1.1\r\nhost: objloc\r\n\r\n").await.unwrap();
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    while complete_response(&buf).is_none() {
        let n = tcp.read(&mut chunk).await.unwrap();
        assert!(n > 0, "closed before answering");
        buf.extend_from_slice(&chunk[..n]);
    }
    assert!(String::from_utf8_lossy(&buf).starts_with("HTTP/1.1 200"));
    let idle_from = std::time::Instant::now();
    let mut rest = Vec::new();
    let closed = tokio::time::timeout(std::time::Duration::from_secs(5), tcp.read_to_end(&mut rest)).await;
    assert!(closed.is_ok(), "an idle kept-alive connection is still open after 5 s");
    assert!(idle_from.elapsed() >= std::time::Duration::from_millis(250), "closed before the timeout");
    s.stop().await;
}

/// A message that does not decode is the caller's error: INVALID_ARGUMENT
/// (tonic-prost says INTERNAL), unary and streamed, and the map is unchanged.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_undecodable_message_is_invalid_argument() {
    use tonic::codegen::http::uri::PathAndQuery;
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |_| {}).await;
    let channel =
        tonic::transport::Endpoint::from_shared(format!("http://{}", s.grpc)).unwrap().connect().await.unwrap();
    let mut grpc = tonic::client::Grpc::new(channel);
    // An ObjectSet whose payload is not a message, sent where a LocalizeRequest
    // (field 1: an ObjectSet message) is expected: the nested decode fails.
    let garbage = pb::ObjectSet { payload: vec![0xff; 8].into() };
    grpc.ready().await.unwrap();
    let codec = tonic_prost::ProstCodec::<pb::ObjectSet, pb::LocalizeResponse>::default();
    let path = PathAndQuery::from_static("/objloc.v1.Localizer/Localize");
    let e = grpc.unary(tonic::Request::new(garbage.clone()), path, codec).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    assert!(e.message().contains("does not decode"), "{}", e.message());
    grpc.ready().await.unwrap();
    let codec = tonic_prost::ProstCodec::<pb::ObjectSet, pb::UploadResponse>::default();
    let path = PathAndQuery::from_static("/objloc.v1.MapAdmin/UploadKeyframes");
    let stream = futures::stream::iter(vec![garbage.clone(), garbage]);
    let e = grpc.client_streaming(with_token(stream, TOKEN), path, codec).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    assert_eq!(s.admin().await.stats(pb::StatsRequest {}).await.unwrap().into_inner().keyframes, 0);
    s.stop().await;
}

/// Idle connections from one client beyond `max_connections_per_client`
/// (both transports together) are closed as they are accepted; once the
/// client lets go, it is served again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_beyond_the_per_client_bound_are_closed() {
    use tokio::io::AsyncReadExt;
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |st| st.max_connections_per_client = 16).await;
    let mut held = Vec::new();
    for i in 0..16 {
        let addr = if i % 2 == 0 { s.grpc } else { s.http };
        held.push(tokio::net::TcpStream::connect(addr).await.unwrap());
    }
    // connect() returns once the kernel has the connection; the server
    // accepts (and counts) it a moment later.
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    for addr in [s.grpc, s.http] {
        let mut extra = tokio::net::TcpStream::connect(addr).await.unwrap();
        let mut buf = [0u8; 16];
        let read = tokio::time::timeout(std::time::Duration::from_secs(5), extra.read(&mut buf)).await;
        assert!(matches!(read, Ok(Ok(0)) | Ok(Err(_))), "the 17th connection to {addr} was kept: {read:?}");
    }
    drop(held);
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    let r = reqwest::get(s.url("/readyz")).await.unwrap();
    assert!(r.status().is_success());
    s.localizer().await.localize(pb::LocalizeRequest::default()).await.unwrap_err(); // served (an invalid request)
    s.stop().await;
}

/// A client that keeps a stream open does not hold the server's shutdown
/// beyond `shutdown_grace_ms`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_waits_for_open_streams_only_for_its_grace() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |st| st.shutdown_grace_ms = 300).await;
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::LocalizeRequest>(1);
    let mut client = s.localizer().await;
    let open = tokio::spawn(async move {
        let _ = client.localize_stream(tokio_stream_of(rx)).await;
    });
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    let stopped = tokio::time::timeout(std::time::Duration::from_secs(10), s.stop()).await;
    assert!(stopped.is_ok(), "shutdown still waiting for an idle stream after 10 s");
    drop(tx);
    open.abort();
}

fn tokio_stream_of<T>(mut rx: tokio::sync::mpsc::Receiver<T>) -> impl futures::Stream<Item = T> {
    futures::stream::poll_fn(move |cx| rx.poll_recv(cx))
}

/// What the console reads: the page itself (offline: our files only), each
/// tile's glyphs and last write, the trajectory, and the ring of the last
/// localisations — bounded, newest kept, paged by number; what follows
/// vehicles (the ring, the trajectory) only with an operator's or a
/// viewer's token.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_console_reads_tiles_trajectory_and_recent_localisations() {
    const VIEWER: &str = "viewer-token-for-the-console";
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |st| {
        st.recent_localisations = 5;
        st.viewer_tokens = vec![VIEWER.into()];
    })
    .await;
    let demo = Demo::load();
    upload_demo(&s, &demo).await;
    let http = reqwest::Client::new();
    let page = http.get(s.url("/")).send().await.unwrap();
    assert!(page.headers()["content-security-policy"].to_str().unwrap().contains("default-src 'self'"));
    let html = page.text().await.unwrap();
    assert!(html.contains("/console/app.js") && !html.contains("https://"), "{html}");
    assert!(http.get(s.url("/console/app.js")).send().await.unwrap().text().await.unwrap().contains("data-tile"));
    assert_eq!(http.get(s.url("/console/secret.txt")).send().await.unwrap().status(), 404);

    let tiles: serde_json::Value = http.get(s.url("/v1/tiles")).send().await.unwrap().json().await.unwrap();
    let key = tiles["tiles"][0]["key"].as_str().unwrap().to_string();
    let view: serde_json::Value =
        http.get(s.url(&format!("/v1/tiles/{key}/view"))).send().await.unwrap().json().await.unwrap();
    assert_eq!(view["keyframes"].as_array().unwrap().len() as u64, tiles["tiles"][0]["keyframes"].as_u64().unwrap());
    assert!(view["glyphs"].as_array().unwrap().len() > 10, "{view}");
    assert_eq!(view["updated"]["map_version"], 1);
    // Glyphs lie in the tile's frame: within its ~200 m square (plus the
    // keyframes' 30-odd metres of reach).
    assert!(view["glyphs"].as_array().unwrap().iter().all(|g| g["x"].as_f64().unwrap().abs() < 200.0));
    for path in ["/v1/trajectory", "/v1/recent"] {
        assert_eq!(http.get(s.url(path)).send().await.unwrap().status(), 401, "{path} without a token");
        let r = http.get(s.url(path)).bearer_auth("not-a-token-at-all").send().await.unwrap();
        assert_eq!(r.status(), 401, "{path} with a made-up token");
        assert_eq!(http.get(s.url(path)).bearer_auth(TOKEN).send().await.unwrap().status(), 200, "{path}");
    }
    let trajectory: serde_json::Value =
        http.get(s.url("/v1/trajectory")).bearer_auth(VIEWER).send().await.unwrap().json().await.unwrap();
    assert_eq!(trajectory["points"].as_array().unwrap().len(), demo.keyframes().len());

    for (i, q) in demo.queries.iter().take(7).enumerate() {
        let mut req = localize_req(q, i, Codec::Wire13);
        req.request_id = format!("console-{i}");
        s.localizer().await.localize(req).await.unwrap();
    }
    let recent: serde_json::Value =
        http.get(s.url("/v1/recent")).bearer_auth(VIEWER).send().await.unwrap().json().await.unwrap();
    let ids: Vec<&str> =
        recent["localisations"].as_array().unwrap().iter().map(|l| l["request_id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["console-2", "console-3", "console-4", "console-5", "console-6"], "{recent}");
    assert!(recent["localisations"].as_array().unwrap().iter().any(|l| l["localised"] == true), "{recent}");
    let after: serde_json::Value =
        http.get(s.url("/v1/recent?after=6")).bearer_auth(VIEWER).send().await.unwrap().json().await.unwrap();
    assert_eq!(after["localisations"].as_array().unwrap().len(), 1);
    assert_eq!(http.get(s.url("/v1/recent?after=-1")).bearer_auth(VIEWER).send().await.unwrap().status(), 400);
    // A viewer reads; it never writes.
    let r = http.delete(s.url(&format!("/v1/tiles/{key}"))).bearer_auth(VIEWER).send().await.unwrap();
    assert_eq!(r.status(), 401, "a viewer's token deletes nothing");

    let r = http.delete(s.url(&format!("/v1/tiles/{key}"))).bearer_auth(TOKEN).send().await.unwrap();
    assert!(r.status().is_success());
    assert_eq!(http.get(s.url(&format!("/v1/tiles/{key}/view"))).send().await.unwrap().status(), 404);
    s.stop().await;
}

/// A gRPC upload is checked as it streams: the first bad keyframe ends it
/// with INVALID_ARGUMENT while the client is still sending (the stream is
/// never buffered whole, so a rejected upload holds nothing), and nothing
/// is written.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_upload_stream_is_refused_at_its_first_bad_keyframe() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |_| {}).await;
    let demo = Demo::load();
    let mut batches = pb_keyframes(&demo);
    batches[1].keyframes[3].lat = f64::NAN;
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::UploadRequest>(4);
    let sender = tokio::spawn(async move {
        for b in batches.into_iter().take(2) {
            tx.send(b).await.unwrap();
        }
        // …and the client goes on holding the stream open, as a slow or
        // hostile uploader would.
        tokio::time::sleep(std::time::Duration::from_secs(60)).await;
        drop(tx);
    });
    let mut admin = s.admin().await;
    let call = admin.upload_keyframes(with_token(tokio_stream_of(rx), TOKEN));
    let r = tokio::time::timeout(std::time::Duration::from_secs(10), call).await;
    let e = r.expect("the server waited for the rest of the stream").unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    assert!(e.message().contains("(#63)"), "named by its index in the upload: {}", e.message());
    sender.abort();
    assert_eq!(admin.stats(pb::StatsRequest {}).await.unwrap().into_inner().keyframes, 0);
    s.stop().await;
}
