//! `objloc bench-bandwidth`: what an object set costs on the wire in each
//! codec, beside the paper's 13 B/object and a raw scan.

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::{bail, Result};
use objloc_core::codec::{encode, Codec, CompactParams};
use objloc_core::io::Dataset;
use serde_json::json;

/// Arguments of `objloc bench-bandwidth`.
#[derive(clap::Args)]
pub struct Args {
    /// Dataset folder (frames/NNNNNN.csv).
    #[arg(long)]
    dataset: PathBuf,
    /// Folder of raw KITTI scans (.bin) to size a raw scan; the paper's
    /// 120k points × 12 B is used otherwise.
    #[arg(long)]
    scans: Option<PathBuf>,
    /// Write the results as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

const PAPER_RAW_SCAN_BYTES: f64 = 120_000.0 * 12.0;

/// The fix sized into every request (near the demo map's origin, 10 m).
const FIX: objloc_proto::v1::GpsFix =
    objloc_proto::v1::GpsFix { lat: 49.011_25, lon: 8.423_3, accuracy_m: Some(10.0), heading_deg: None };

/// Request sizes as sent: the gRPC message (protobuf) plus its 5-byte
/// length prefix, and HTTP bodies (JSON, or the encoded set as
/// octet-stream, with the fix in the URL). HTTP/2 and HTTP/1.1 headers come on
/// top (HPACK makes repeated gRPC headers a few bytes after the first call).
fn wire_sizes(frames: &std::collections::BTreeMap<u32, objloc_core::ObjectSet>) -> Result<serde_json::Value> {
    use prost::Message;
    let fix = FIX;
    let (mut g13, mut gc, mut json_body, mut octet) = (0usize, 0usize, 0usize, 0usize);
    for (f, set) in frames {
        let id = format!("scan-{f:06}");
        g13 += objloc_client::ObjlocClient::localize_request(set, Codec::Wire13, fix, id.clone())?.encoded_len() + 5;
        let compact = objloc_client::ObjlocClient::localize_request(
            set,
            Codec::Compact(CompactParams::default()),
            fix,
            id.clone(),
        )?;
        gc += compact.encoded_len() + 5;
        octet += compact.objects.map_or(0, |o| o.payload.len());
        let objects = objloc_core::io::http_json::objects(set);
        json_body += serde_json::to_vec(
            &json!({"lat": fix.lat, "lon": fix.lon, "accuracy_m": 10, "request_id": id, "objects": objects}),
        )?
        .len();
    }
    let n = frames.len().max(1) as f64;
    Ok(json!({
        "grpc_wire13": g13 as f64 / n,
        "grpc_compact": gc as f64 / n,
        "http_octet_stream_compact_body": octet as f64 / n,
        "http_json_body": json_body as f64 / n,
    }))
}

/// Runs `objloc bench-bandwidth`.
pub fn run(args: Args) -> Result<()> {
    let frames = Dataset::read_all_frames(&args.dataset)?;
    if frames.is_empty() {
        bail!("{}: no frames/NNNNNN.csv", args.dataset.display());
    }
    let compact = Codec::Compact(CompactParams::default());
    let names = ["wire13", "compact", "wire13+zstd", "wire13+gzip", "compact+zstd"];
    let mut totals = [0usize; 5];
    let mut objects = 0usize;
    let mut max_objects = 0usize;
    for set in frames.values() {
        let w13 = encode(set, Codec::Wire13)?;
        let c = encode(set, compact)?;
        let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
        gz.write_all(&w13)?;
        let sizes = [
            w13.len(),
            c.len(),
            zstd::encode_all(&w13[..], 19)?.len(),
            gz.finish()?.len(),
            zstd::encode_all(&c[..], 19)?.len(),
        ];
        for (t, s) in totals.iter_mut().zip(sizes) {
            *t += s;
        }
        objects += set.len();
        max_objects = max_objects.max(set.len());
    }
    let (raw_mean, raw_what) = match &args.scans {
        Some(dir) => {
            let sizes: Vec<u64> = std::fs::read_dir(dir)?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|e| e == "bin"))
                .filter_map(|p| std::fs::metadata(p).ok().map(|m| m.len()))
                .collect();
            if sizes.is_empty() {
                bail!("{}: no .bin scans", dir.display());
            }
            (sizes.iter().sum::<u64>() as f64 / sizes.len() as f64, "KITTI .bin as stored (16 B/point with remission)")
        }
        None => (PAPER_RAW_SCAN_BYTES, "the paper's reference: 120k points × 12 B (no .bin given)"),
    };
    let scans = frames.len();
    let mean_objects = objects as f64 / scans as f64;
    println!("{scans} scans, {mean_objects:.1} objects/scan on average ({max_objects} at most)");
    println!("{:<14} {:>10} {:>12} {:>10}", "codec", "B/object", "B/scan", "vs raw");
    let mut codecs = serde_json::Map::new();
    for (name, total) in names.iter().zip(totals) {
        let per_object = total as f64 / objects.max(1) as f64;
        let per_scan = total as f64 / scans as f64;
        println!("{name:<14} {per_object:>10.2} {per_scan:>12.0} {:>9.0}×", raw_mean / per_scan);
        codecs.insert((*name).into(), json!({"bytes_per_object": per_object, "bytes_per_scan_mean": per_scan}));
    }
    println!("{:<14} {:>10} {:>12.0}   (the paper's 13 B/object, no header)", "paper", 13, 13.0 * mean_objects);
    println!("{:<14} {:>10} {:>12.0}   ({raw_what})", "raw scan", "", raw_mean);
    // The compact codec at coarser steps (xy mm, z mm): what a vehicle's
    // query costs; `objloc eval --quantize-mm X --quantize-z-mm Z` measures
    // what each step costs in recall.
    println!("compact codec by step (xy / z, mm):");
    let mut steps = serde_json::Map::new();
    for (xy, z) in [(10, 10), (20, 20), (30, 30), (30, 50), (30, 100), (40, 40), (40, 50), (40, 100), (50, 100)] {
        let codec = Codec::Compact(CompactParams { resolution_mm: xy, z_resolution_mm: z });
        let mut total = 0usize;
        for set in frames.values() {
            total += encode(set, codec)?.len();
        }
        let per_object = total as f64 / objects.max(1) as f64;
        println!("  {xy:>3} / {z:<4} {per_object:>6.2} B/object {:>6.0} B/scan", total as f64 / scans as f64);
        steps.insert(
            format!("{xy}mm_z{z}mm"),
            json!({"bytes_per_object": per_object, "bytes_per_scan_mean": total as f64 / scans as f64}),
        );
    }
    let wire = wire_sizes(&frames)?;
    println!("on the wire, per localisation request (mean over the frames, GPS fix and request id included):");
    for (k, v) in wire.as_object().expect("object") {
        println!("  {k:<34} {:>8.0} B", v.as_f64().unwrap_or(0.0));
    }
    let round_trip = crate::round_trip::measure()?;
    println!(
        "round trip, {} bundled demo queries on a loopback server (message bytes as sent; TCP bytes per request after the first):",
        objloc_demo::Demo::load().queries.len()
    );
    println!("  {:<14} {:>9} {:>9} {:>9} {:>10}", "", "request", "response", "wire", "localised");
    for (name, r) in [
        ("grpc_compact", round_trip.grpc_compact),
        ("grpc_wire13", round_trip.grpc_wire13),
        ("http_octet", round_trip.http_octet),
        ("http_json", round_trip.http_json),
    ] {
        println!(
            "  {name:<14} {:>8.0}B {:>8.0}B {:>8.0}B {:>9.1}%",
            r.request_bytes, r.response_bytes, r.wire_bytes_per_request, r.localised_pct
        );
    }
    // A 30-object query (the first 30 objects of each frame that has as
    // many), compact at the query step, with the measured compact answer.
    let mut sizes30 = Vec::new();
    for set in frames.values().filter(|s| s.len() >= 30) {
        let sub = objloc_core::ObjectSet::new(set.objects[..30].to_vec());
        let req = objloc_client::ObjlocClient::localize_request(
            &sub,
            Codec::Compact(CompactParams::query()),
            FIX,
            String::new(),
        )?;
        sizes30.push(prost::Message::encoded_len(&req) + 5);
    }
    let thirty = (!sizes30.is_empty()).then(|| {
        let request = sizes30.iter().sum::<usize>() as f64 / sizes30.len() as f64;
        json!({"frames": sizes30.len(), "request_bytes": request, "response_bytes": round_trip.grpc_compact.response_bytes,
               "messages_bytes": request + round_trip.grpc_compact.response_bytes})
    });
    if let Some(t) = &thirty {
        println!(
            "  a 30-object query over gRPC, compact both ways: {:.0} B request + {:.0} B answer = {:.0} B of messages",
            t["request_bytes"].as_f64().unwrap_or(0.0),
            t["response_bytes"].as_f64().unwrap_or(0.0),
            t["messages_bytes"].as_f64().unwrap_or(0.0)
        );
    }
    if let Some(path) = &args.json {
        let v = json!({
            "scans": scans, "objects_per_scan_mean": mean_objects, "objects_per_scan_max": max_objects,
            "codecs": codecs, "raw_scan_bytes_mean": raw_mean, "raw_scan_bytes_what": raw_what,
            "paper_bytes_per_object": 13, "wire_request_bytes_mean": wire, "compact_steps": steps,
            "round_trip": round_trip, "grpc_compact_30_objects": thirty,
        });
        crate::write_json(path, &v)?;
    }
    Ok(())
}
