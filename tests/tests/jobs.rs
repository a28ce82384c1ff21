//! Where a localisation runs (issue 32): a scan-sized job on the async
//! worker that admitted it, a larger one on the blocking pool — on a real
//! server over gRPC, counted by its /metrics. A test binary of its own: the
//! metrics recorder is the process's, and other tests' traffic would count.

mod common;

use common::{counter, demo_request, upload_demo, Server};
use objloc_demo::Demo;
use objloc_proto::v1 as pb;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scan_sized_job_runs_where_it_is_admitted_and_a_larger_one_on_the_pool() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |_| {}).await;
    let demo = Demo::load();
    upload_demo(&s, &demo).await;
    let limit = objloc_server::settings::Settings::default().inline_max_objects;
    let q = demo.queries.iter().find(|q| q.objects.objects.len() <= limit).expect("a scan-sized query");
    let mut client = s.localizer().await;
    let small = client.localize(demo_request(q, &q.objects, format!("q{}", q.frame))).await.unwrap().into_inner();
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
    let big = client.localize(demo_request(q, &large, format!("q{}", q.frame))).await.unwrap().into_inner();
    assert_eq!(small.status, pb::localize_response::Status::Localised as i32, "{}", small.reason);
    assert!(!big.reason.is_empty() || big.status == small.status, "{big:?}");
    let on = |place: &str| format!("objloc_localize_jobs_total{{runs_on=\"{place}\"}} ");
    let (worker, pool) = (counter(&s, &on("worker")).await, counter(&s, &on("pool")).await);
    assert_eq!((worker, pool), (1.0, 1.0));
    s.stop().await;
}
