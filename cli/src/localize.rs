//! `objloc localize`: one vehicle request — extract on the client when given
//! a scan, send the compact set with a GPS fix, print the answer.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::ValueEnum;
use objloc_client::ObjlocClient;
use objloc_core::codec::{Codec, CompactParams};
use objloc_proto::v1 as pb;

use crate::extract::{extract_scan, load_params};
use crate::{ClassesArg, LabelFormatArg};

/// Wire codec of the query set.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum CodecArg {
    /// objloc's compact codec at the query step (3 cm, z 5 cm; < 4 B/object on kitti07).
    Compact,
    /// The paper's 13 B/object.
    Wire13,
}

impl CodecArg {
    /// The codec.
    pub fn codec(self) -> Codec {
        match self {
            CodecArg::Compact => Codec::Compact(CompactParams::query()),
            CodecArg::Wire13 => Codec::Wire13,
        }
    }
}

/// Arguments of `objloc localize`.
#[derive(clap::Args)]
pub struct Args {
    /// gRPC endpoint, e.g. http://127.0.0.1:50051.
    #[arg(long)]
    server: String,
    /// Scan to extract on the client (.bin or .bin.zst).
    #[arg(long, requires = "labels")]
    scan: Option<PathBuf>,
    /// Its labels.
    #[arg(long)]
    labels: Option<PathBuf>,
    /// Or an object set CSV (frames layout).
    #[arg(long, conflicts_with = "scan")]
    objects: Option<PathBuf>,
    /// GPS fix "LAT,LON".
    #[arg(long)]
    gps: String,
    /// Fix accuracy, metres.
    #[arg(long)]
    accuracy_m: Option<f64>,
    /// Wire codec.
    #[arg(long, value_enum, default_value = "compact")]
    codec: CodecArg,
    /// Classes extracted from a scan.
    #[arg(long, value_enum, default_value = "all")]
    classes: ClassesArg,
    /// Deadline per attempt, ms.
    #[arg(long, default_value_t = 3000)]
    deadline_ms: u64,
}

/// Parses "LAT,LON".
pub fn parse_lat_lon(s: &str) -> Result<(f64, f64)> {
    let (a, b) = s.split_once(',').with_context(|| format!("'{s}' is not LAT,LON"))?;
    Ok((
        a.trim().parse().with_context(|| format!("latitude '{a}'"))?,
        b.trim().parse().with_context(|| format!("longitude '{b}'"))?,
    ))
}

/// Runs `objloc localize`.
pub fn run(args: Args) -> Result<()> {
    // A scan extracted here has a known fingerprint; a CSV of objects, unknown.
    let (set, fingerprint) = match (&args.scan, &args.labels, &args.objects) {
        (Some(s), Some(l), None) => {
            let params = load_params(None, args.classes)?;
            (extract_scan(s, l, LabelFormatArg::Auto, &params)?, Some(params.fingerprint()))
        }
        (None, None, Some(o)) => (objloc_core::io::read_frame_csv(o)?, None),
        _ => bail!("give --scan and --labels, or --objects"),
    };
    let (lat, lon) = parse_lat_lon(&args.gps)?;
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    rt.block_on(async {
        let mut client = ObjlocClient::connect(&args.server, Duration::from_millis(args.deadline_ms)).await?;
        let fix = pb::GpsFix { lat, lon, accuracy_m: args.accuracy_m, heading_deg: None };
        let mut req = ObjlocClient::localize_request(&set, args.codec.codec(), fix, "cli".into())?;
        req.extraction_fingerprint = fingerprint;
        let t = Instant::now();
        let a = client.localize(req).await?;
        let r = &a.response;
        println!("sent {} objects in {} bytes ({}), answer {} bytes, {:.2} ms round trip", set.len(), a.request_bytes, args.codec.codec().name(), a.response_bytes, t.elapsed().as_secs_f64() * 1e3);
        if r.status == pb::localize_response::Status::Localised as i32 {
            println!("localised: lat {:.7} lon {:.7} heading {:.2}° · confidence {:.2} · {} inliers · keyframe {} in tile {}", r.lat, r.lon, r.heading_deg, r.confidence, r.inliers, r.keyframe, r.tile);
            println!("t_tile_from_vehicle: {:?}", r.t_tile_from_vehicle.iter().map(|v| (v * 1e4).round() / 1e4).collect::<Vec<_>>());
        } else {
            println!("not localised: {}", r.reason);
        }
        Ok(())
    })
}
