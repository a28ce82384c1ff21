//! What a client without a token can make the server hold, measured as the
//! process's resident memory: queries at thousands of distinct places with
//! the widest fix the server accepts (each names a search area of many
//! empty tiles), and the largest object sets it accepts. Its own test
//! binary, one test, so that the RSS it reads is this attack's alone.

mod common;

use common::Server;
use futures::StreamExt;
use objloc_core::codec::{encode, Codec};
use objloc_core::{Object, ObjectSet};
use objloc_demo::Demo;
use objloc_proto::v1 as pb;
use objloc_server::settings::MapKind;

/// The process's resident set, MiB.
fn rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = status.lines().find(|l| l.starts_with("VmRSS:")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse::<f64>().unwrap() / 1024.0
}

fn request(objects: &ObjectSet, lat: f64, lon: f64, accuracy_m: f64) -> pb::LocalizeRequest {
    pb::LocalizeRequest {
        objects: Some(pb::ObjectSet { payload: encode(objects, Codec::Wire13).unwrap().into() }),
        fix: Some(pb::GpsFix { lat, lon, accuracy_m: Some(accuracy_m), heading_deg: None }),
        request_id: String::new(),
        timestamp_ns: None,
        extraction_fingerprint: None,
        compact_answer: false,
        attitude: None,
        window: None,
        odometry: None,
        return_matches: false,
    }
}

/// The i-th of many places spread over the inhabited latitudes, the far
/// north included (where tiles are narrow and a fix's circle covers most).
fn place(i: usize) -> (f64, f64) {
    let lat = -60.0 + (i * 7_919 % 14_000) as f64 / 100.0;
    let lon = -179.0 + (i * 104_729 % 35_800) as f64 / 100.0;
    (lat, lon)
}

/// Sends `requests` with `concurrency` at once; returns each one's result
/// kind and the median latency, ms.
async fn flood(s: &Server, requests: Vec<pb::LocalizeRequest>, concurrency: usize) -> (Vec<tonic::Code>, f64) {
    let client = s.localizer().await;
    let mut ms: Vec<f64> = Vec::new();
    let codes: Vec<(tonic::Code, f64)> = futures::stream::iter(requests)
        .map(|r| {
            let mut c = client.clone();
            async move {
                let t = std::time::Instant::now();
                let code = c.localize(r).await.map_or_else(|e| e.code(), |_| tonic::Code::Ok);
                (code, t.elapsed().as_secs_f64() * 1e3)
            }
        })
        .buffer_unordered(concurrency)
        .collect()
        .await;
    ms.extend(codes.iter().map(|c| c.1));
    ms.sort_by(f64::total_cmp);
    (codes.into_iter().map(|c| c.0).collect(), ms[ms.len() / 2])
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_queries_leave_memory_and_service_bounded() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |st| {
        st.map_kind = Some(MapKind::Landmarks);
        st.cache_bytes = 16 << 20;
        st.cache_empty_tiles = 4_096;
    })
    .await;
    let demo = Demo::load();
    common::upload_demo(&s, &demo).await;
    let q = &demo.queries[0];
    let good = request(&q.objects, q.lat, q.lon, 10.0);
    let (codes, _) = flood(&s, vec![good.clone(); 20], 2).await;
    assert!(codes.iter().all(|c| *c == tonic::Code::Ok));
    let before = rss_mib();

    // 1. Many places, the widest accepted fix: each search area is a disc of
    //    empty tiles. Refused when it spans more tiles than the bound, else
    //    remembered as cheap misses, bounded in count.
    let wide: Vec<_> = (0..3_000)
        .map(|i| {
            let (lat, lon) = place(i);
            request(&q.objects, lat, lon, 1_000.0)
        })
        .collect();
    let (codes, wide_p50) = flood(&s, wide, 8).await;
    let refused = codes.iter().filter(|c| **c == tonic::Code::InvalidArgument).count();
    // …and a fix just narrow enough, at as many places: its empty tiles are
    //    read, then remembered as cheap misses, bounded in count.
    let narrow: Vec<_> = (3_000..9_000)
        .map(|i| {
            let (lat, lon) = place(i);
            request(&q.objects, lat, lon, 60.0)
        })
        .collect();
    let (narrow_codes, narrow_p50) = flood(&s, narrow, 8).await;
    let after_places = rss_mib();
    let metrics = reqwest::get(s.url("/metrics")).await.unwrap().text().await.unwrap();
    let gauge = |name: &str| -> f64 {
        let line = metrics.lines().find(|l| l.starts_with(name)).unwrap_or_else(|| panic!("{name} in {metrics}"));
        line.rsplit(' ').next().unwrap().parse().unwrap()
    };
    let (empties, cache_bytes) = (gauge("objloc_cache_empty_tiles"), gauge("objloc_cache_bytes"));
    assert!(empties > 1_000.0 && empties <= 4_096.0, "{empties} empty tiles remembered");
    assert!(cache_bytes <= f64::from(16u32 << 20), "{cache_bytes} B cached");

    // 2. The largest sets accepted, from many clients at once.
    let big = ObjectSet::new(
        (0..s_max_objects())
            .map(|i| Object {
                position_m: [(i % 97) as f32 * 1.3, (i / 97) as f32 * 1.7, 0.5],
                class: q.objects.objects[i % q.objects.len()].class,
            })
            .collect(),
    );
    let heavy = vec![request(&big, q.lat, q.lon, 10.0); 128];
    let (heavy_codes, heavy_p50) = flood(&s, heavy, 64).await;
    let after_big = rss_mib();

    // Normal service goes on.
    let (codes, good_p50) = flood(&s, vec![good; 20], 2).await;
    assert!(codes.iter().all(|c| *c == tonic::Code::Ok), "{codes:?}");
    eprintln!(
        "RSS {before:.0} MiB → {after_places:.0} after 3000 wide fixes ({refused} refused, p50 {wide_p50:.1} ms) \
         and 6000 narrow ones ({:?}, p50 {narrow_p50:.1} ms; {empties} empty tiles remembered) → {after_big:.0} \
         after 128 max-size sets (p50 {heavy_p50:.0} ms, codes {:?}); normal p50 {good_p50:.1} ms",
        count(&narrow_codes),
        count(&heavy_codes)
    );
    assert!(after_places - before < 48.0, "wide fixes grew RSS {before:.0} → {after_places:.0} MiB");
    assert!(after_big - before < 160.0, "max-size sets grew RSS {before:.0} → {after_big:.0} MiB");
    s.stop().await;
}

fn s_max_objects() -> usize {
    objloc_server::settings::Settings::default().max_objects
}

fn count(codes: &[tonic::Code]) -> Vec<(tonic::Code, usize)> {
    let mut out: Vec<(tonic::Code, usize)> = Vec::new();
    for c in codes {
        match out.iter_mut().find(|(k, _)| k == c) {
            Some((_, n)) => *n += 1,
            None => out.push((*c, 1)),
        }
    }
    out
}
