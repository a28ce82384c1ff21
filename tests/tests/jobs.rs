//! Where a localisation runs (issue 32): a scan-sized job on the async
//! worker that admitted it, a larger one on the blocking pool — on a real
//! server over gRPC, counted by its /metrics. A test binary of its own: the
//! metrics recorder is the process's, and other tests' traffic would count.

mod common;

use common::{upload_demo, Server};
use objloc_core::codec::{encode, Codec};
use objloc_demo::Demo;
use objloc_proto::v1 as pb;

fn localize_req(q: &objloc_demo::DemoQuery, objects: &objloc_core::ObjectSet) -> pb::LocalizeRequest {
    pb::LocalizeRequest {
        request_id: format!("q{}", q.frame),
        fix: Some(pb::GpsFix { lat: q.lat, lon: q.lon, accuracy_m: Some(10.0), heading_deg: None }),
        objects: Some(pb::ObjectSet { payload: encode(objects, Codec::Wire13).unwrap().into() }),
        ..Default::default()
    }
}

/// The counter `objloc_localize_jobs_total{runs_on="…"}` in a /metrics text.
fn jobs_on(metrics: &str, runs_on: &str) -> f64 {
    let key = format!("objloc_localize_jobs_total{{runs_on=\"{runs_on}\"}} ");
    metrics.lines().find_map(|l| l.strip_prefix(&key)).map_or(0.0, |v| v.trim().parse().unwrap())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scan_sized_job_runs_where_it_is_admitted_and_a_larger_one_on_the_pool() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |_| {}).await;
    let demo = Demo::load();
    upload_demo(&s, &demo).await;
    let limit = objloc_server::settings::Settings::default().inline_max_objects;
    let q = demo.queries.iter().find(|q| q.objects.objects.len() <= limit).expect("a scan-sized query");
    let mut client = s.localizer().await;
    let small = client.localize(localize_req(q, &q.objects)).await.unwrap().into_inner();
    // The same scan with copies of itself 300 m along, past the bound: an
    // answer as any (a keyframe map has no gate, so each copy fits its
    // keyframe as well as the scan does: ambiguous, said as such).
    let mut large = q.objects.clone();
    let mut k = 1;
    while large.objects.len() <= limit {
        large.objects.extend(q.objects.objects.iter().map(|o| objloc_core::Object {
            position_m: [o.position_m[0] + 300.0 * k as f32, o.position_m[1], o.position_m[2]],
            class: o.class,
        }));
        k += 1;
    }
    let big = client.localize(localize_req(q, &large)).await.unwrap().into_inner();
    assert_eq!(small.status, pb::localize_response::Status::Localised as i32, "{}", small.reason);
    assert!(!big.reason.is_empty() || big.status == small.status, "{big:?}");
    let m = reqwest::get(s.url("/metrics")).await.unwrap().text().await.unwrap();
    assert_eq!((jobs_on(&m, "worker"), jobs_on(&m, "pool")), (1.0, 1.0), "{m}");
    s.stop().await;
}
