//! `objloc`: the command-line client — extract objects from scans, measure
//! bandwidth, evaluate registration on real revisits.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};

mod bag;
mod bandwidth;
mod bench_city;
mod bench_load;
mod centroid_noise;
mod cluster_demo;
mod demo;
mod encode;
mod eval;
mod eval_map;
mod extract;
mod localize;
mod map;
mod plot;
mod process;
mod register_scans;
mod replay;
mod ros2;
mod round_trip;
mod soak;

/// Which classes a run keeps.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum ClassesArg {
    /// The paper's static set (sidewalk, building, fence, vegetation, trunk, pole, traffic-sign).
    Static,
    /// Every class.
    All,
}

impl From<ClassesArg> for objloc_core::ClassFilter {
    fn from(c: ClassesArg) -> Self {
        match c {
            ClassesArg::Static => objloc_core::ClassFilter::Static,
            ClassesArg::All => objloc_core::ClassFilter::All,
        }
    }
}

/// How `.label` values are read.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum LabelFormatArg {
    /// Raw SemanticKITTI ids if any value exceeds 18, training ids otherwise.
    Auto,
    /// Raw SemanticKITTI ids (lower 16 bits).
    Raw,
    /// 0–18 training ids (network predictions).
    Train,
}

impl From<LabelFormatArg> for objloc_core::io::LabelFormat {
    fn from(f: LabelFormatArg) -> Self {
        match f {
            LabelFormatArg::Auto => objloc_core::io::LabelFormat::Auto,
            LabelFormatArg::Raw => objloc_core::io::LabelFormat::Raw,
            LabelFormatArg::Train => objloc_core::io::LabelFormat::Train,
        }
    }
}

#[derive(Parser)]
#[command(name = "objloc", version, about = "Compact object-centric LiDAR localisation: client and tools")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Extract objects from a labelled scan and write them (.csv, .ol13 wire13, .olc compact).
    Extract(extract::Args),
    /// An object set from one format into another (.csv, .ol13 wire13, .olc compact).
    Encode(encode::Args),
    /// Bytes per object and per scan for each codec over a dataset's frames.
    BenchBandwidth(bandwidth::Args),
    /// Evaluate registration on the pairs of a dataset folder (the paper's metrics).
    Eval(eval::Args),
    /// Build a map from some frames of a dataset and localise others against it (DESIGN.md).
    EvalMap(eval_map::Args),
    /// Per-class centroid noise between two views, measured on a dataset's pairs.
    CentroidNoise(centroid_noise::Args),
    /// Extract two labelled scans, check centroid agreement under ground truth, register them.
    RegisterScans(register_scans::Args),
    /// The whole system on loopback: server + real map + real vehicle queries, scored.
    Demo(demo::Args),
    /// Localise one scan or object set against a server.
    Localize(localize::Args),
    /// Load-test a server's Localize over loopback gRPC.
    BenchLoad(bench_load::Args),
    /// A cluster on loopback (nats-server + nodes): replication lag, kill -9, convergence, load.
    ClusterDemo(cluster_demo::Args),
    /// A real server under mixed and hostile load for M minutes: errors, latency, RSS, the map checked.
    Soak(soak::Args),
    /// Build map files.
    #[command(subcommand)]
    Map(MapCommand),
    /// Upload a map file to a server (resumable per server; each drive ended after its last batch).
    Upload(map::UploadArgs),
    /// A ROS 2 bag (MCAP) of a dataset's frames or the demo's queries: objects, fixes, odometry, truth.
    Bag(bag::Args),
    /// Localise every scan of a ROS 2 bag (MCAP) against a server and write the answers as an MCAP.
    Replay(replay::Args),
    /// A city of N km of real drives uploaded by a fleet, then queried: cost, latency, memory, start-up as it grows.
    BenchCity(bench_city::Args),
    /// A server's map totals as JSON: size, landmarks, drives open, map id and digest.
    Stats(map::StatsArgs),
}

#[derive(Subcommand)]
enum MapCommand {
    /// A map file from a dataset folder and its KITTI poses.
    Build(map::BuildArgs),
    /// The bundled demo map as a map file, and its queries as HTTP
    /// localisation bodies (for scripts, the console's upload, curl).
    Demo(map::DemoArgs),
}

/// `objloc … | head` closes stdout early; `println!` then panics with a
/// broken pipe. Treat that as the reader being done, as Unix tools do.
fn quiet_on_broken_pipe() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let payload = info.payload();
        let msg =
            payload.downcast_ref::<String>().map(String::as_str).or_else(|| payload.downcast_ref::<&str>().copied());
        if msg.is_some_and(|m| m.contains("Broken pipe")) {
            std::process::exit(0);
        }
        default(info);
    }));
}

fn main() -> ExitCode {
    quiet_on_broken_pipe();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Extract(a) => extract::run(a),
        Command::Encode(a) => encode::run(a),
        Command::BenchBandwidth(a) => bandwidth::run(a),
        Command::Eval(a) => eval::run(a),
        Command::EvalMap(a) => eval_map::run(a),
        Command::CentroidNoise(a) => centroid_noise::run(a),
        Command::RegisterScans(a) => register_scans::run(a),
        Command::Demo(a) => demo::run(a),
        Command::Localize(a) => localize::run(a),
        Command::BenchLoad(a) => bench_load::run(a),
        Command::ClusterDemo(a) => cluster_demo::run(a),
        Command::Soak(a) => soak::run(a),
        Command::Map(MapCommand::Build(a)) => map::build(a),
        Command::Map(MapCommand::Demo(a)) => map::demo(a),
        Command::Upload(a) => map::upload(a),
        Command::Stats(a) => map::stats(a),
        Command::BenchCity(a) => bench_city::run(a),
        Command::Bag(a) => bag::run(a),
        Command::Replay(a) => replay::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Writes `value` as pretty JSON to `path`.
pub fn write_json(path: &PathBuf, value: &serde_json::Value) -> anyhow::Result<()> {
    use anyhow::Context;
    std::fs::write(path, serde_json::to_string_pretty(value)? + "\n")
        .with_context(|| format!("writing {}", path.display()))
}
