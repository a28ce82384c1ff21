//! `objloc-server`: the map server binary.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::Context;
use clap::Parser;
use objloc_server::service::Service;
use objloc_server::settings::Settings;
use objloc_server::store::SledStore;

#[derive(Parser)]
#[command(
    name = "objloc-server",
    version,
    about = "objloc map server: gRPC + HTTP localisation over GPS-keyed tiles in sled"
)]
struct Args {
    /// Folder of the embedded sled store [default: ./objloc-data].
    #[arg(long, env = "OBJLOC_DATA")]
    data: Option<PathBuf>,
    /// gRPC listen address [default: 127.0.0.1:50051].
    #[arg(long, env = "OBJLOC_GRPC")]
    grpc: Option<String>,
    /// HTTP listen address [default: 127.0.0.1:8080].
    #[arg(long, env = "OBJLOC_HTTP")]
    http: Option<String>,
    /// Write token (repeatable; also OBJLOC_TOKENS, comma-separated).
    #[arg(long = "token")]
    tokens: Vec<String>,
    /// Viewer token: reads, and what follows vehicles (`/v1/recent`, the
    /// trajectory, the console's live view), never writes (repeatable; also
    /// OBJLOC_VIEWER_TOKENS, comma-separated).
    #[arg(long = "viewer-token")]
    viewer_tokens: Vec<String>,
    /// TOML settings file (keys of Settings); flags and env override it.
    #[arg(long, env = "OBJLOC_CONFIG")]
    config: Option<PathBuf>,
    /// Matcher: geometric, learned or hybrid [default: geometric].
    #[arg(long, env = "OBJLOC_MATCHER", value_enum)]
    matcher: Option<objloc_server::settings::MatcherKind>,
    /// What a new store becomes: keyframes or landmarks (fused on upload)
    /// [default: keyframes; an existing store keeps its kind].
    #[arg(long, env = "OBJLOC_MAP_KIND", value_enum)]
    map_kind: Option<objloc_server::settings::MapKind>,
    /// The ONNX Runtime library (libonnxruntime.so) for --matcher learned|hybrid
    /// [default: ORT_DYLIB_PATH, else .ort/ from scripts/setup-ort.sh, else the python3 wheel].
    #[arg(long, env = "OBJLOC_ORT_LIBRARY")]
    ort_library: Option<PathBuf>,
    /// TLS certificate chain (PEM) for gRPC and HTTP; needs --tls-key.
    #[arg(long, env = "OBJLOC_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// TLS private key (PEM); needs --tls-cert.
    #[arg(long, env = "OBJLOC_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// NATS servers of a cluster, comma-separated (nats://HOST:PORT[,…]): the
    /// map is then the shared JetStream bucket and --data this node's copy.
    #[arg(long, env = "OBJLOC_CLUSTER", value_delimiter = ',')]
    cluster: Vec<String>,
    /// This node's name in the cluster [default: host name and HTTP address].
    #[arg(long, env = "OBJLOC_NODE")]
    node: Option<String>,
    /// Follow only these cells of the cluster's map, comma-separated slippy-map
    /// tiles z/x/y (zoom 0–17): a regional node, read-only, answering inside them.
    #[arg(long, env = "OBJLOC_REGION", value_delimiter = ',', requires = "cluster")]
    region: Vec<String>,
    /// Load the bundled demo map (real KITTI 00 keyframes) into the store at start.
    #[arg(long)]
    demo: bool,
    /// Write the whole store to FILE and exit (backup; the server must not be running on --data).
    #[arg(long, value_name = "FILE", conflicts_with_all = ["import", "demo"])]
    export: Option<PathBuf>,
    /// Load FILE (from --export) into the empty store at --data and exit (restore).
    #[arg(long, value_name = "FILE", conflicts_with = "demo")]
    import: Option<PathBuf>,
}

/// Start-up failures print one line (`objloc-server: what: why`), and a
/// backtrace only when RUST_BACKTRACE asks for one.
#[tokio::main]
async fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .init();
    match serve(Args::parse()).await {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("objloc-server: {e:#}");
            if std::env::var_os("RUST_BACKTRACE").is_some_and(|v| v != "0") {
                eprintln!("{}", e.backtrace());
            }
            ExitCode::FAILURE
        }
    }
}

async fn serve(args: Args) -> anyhow::Result<()> {
    let mut settings = match &args.config {
        Some(p) => Settings::from_toml_file(p).map_err(anyhow::Error::msg)?,
        None => Settings::default(),
    };
    if let Some(d) = args.data {
        settings.data_dir = d;
    }
    if let Some(a) = args.grpc {
        settings.grpc_addr = a;
    }
    if let Some(a) = args.http {
        settings.http_addr = a;
    }
    if let Some(m) = args.matcher {
        settings.matcher = m;
    }
    if args.map_kind.is_some() {
        settings.map_kind = args.map_kind;
    }
    if args.ort_library.is_some() {
        settings.ort_library = args.ort_library;
    }
    if args.tls_cert.is_some() {
        (settings.tls_cert, settings.tls_key) = (args.tls_cert, args.tls_key);
    }
    if !args.cluster.is_empty() {
        settings.cluster = args.cluster;
    }
    if args.node.is_some() {
        settings.cluster_node = args.node;
    }
    if !args.region.is_empty() {
        settings.cluster_region = args.region;
    }
    settings.tokens.extend(args.tokens);
    if let Ok(env_tokens) = std::env::var("OBJLOC_TOKENS") {
        settings.tokens.extend(env_tokens.split(',').filter(|t| !t.is_empty()).map(String::from));
    }
    settings.viewer_tokens.extend(args.viewer_tokens);
    if let Ok(env_tokens) = std::env::var("OBJLOC_VIEWER_TOKENS") {
        settings.viewer_tokens.extend(env_tokens.split(',').filter(|t| !t.is_empty()).map(String::from));
    }
    let store = SledStore::open(&settings.data_dir).with_context(|| {
        format!("opening store {} (is another objloc-server using it?)", settings.data_dir.display())
    })?;
    store.set_min_free_bytes(settings.min_free_bytes);
    if let Some(file) = &args.export {
        let n = store.export(file)?;
        println!("exported {n} records from {} to {}", settings.data_dir.display(), file.display());
        return Ok(());
    }
    if let Some(file) = &args.import {
        let n = store.import(file)?;
        println!("imported {n} records from {} into {}", file.display(), settings.data_dir.display());
        return Ok(());
    }
    let grpc = tokio::net::TcpListener::bind(&settings.grpc_addr)
        .await
        .with_context(|| format!("binding gRPC {}", settings.grpc_addr))?;
    let http = tokio::net::TcpListener::bind(&settings.http_addr)
        .await
        .with_context(|| format!("binding HTTP {}", settings.http_addr))?;
    let service = if settings.cluster.is_empty() {
        Arc::new(Service::new(Arc::new(store), settings.clone())?)
    } else {
        settings.validate().map_err(anyhow::Error::msg)?;
        let shared = objloc_server::cluster::open(&settings, Arc::new(store)).await?;
        let service = Arc::new(Service::new(Arc::clone(&shared) as _, settings.clone())?);
        // The follower applies other nodes' writes: their tiles leave the caches.
        let weak = Arc::downgrade(&service);
        shared.on_applied(Box::new(move |tiles| {
            if let Some(s) = weak.upgrade() {
                s.tiles_changed(tiles);
            }
        }));
        service
    };
    if args.demo {
        let demo = objloc_demo::Demo::load();
        let keyframes: Vec<objloc_server::service::KeyframeRequest> =
            demo.keyframes().into_iter().map(Into::into).collect();
        let drives = objloc_server::service::drives_of(&keyframes);
        let o = service
            .upload_as(&objloc_server::service::Actor::system("demo"), keyframes, drives)
            .await
            .map_err(|e| anyhow::anyhow!("loading the demo map: {e}"))?;
        tracing::info!(stored = o.stored, unchanged = o.unchanged, "demo map loaded (KITTI 00, first drive)");
    }
    tracing::info!(grpc = %grpc.local_addr()?, http = %http.local_addr()?, data = %settings.data_dir.display(), matcher = service.matcher_name(), tls = settings.tls_cert.is_some(), "objloc-server listening");
    objloc_server::run(grpc, http, service, shutdown_signal()).await?;
    tracing::info!("stopped; store flushed");
    Ok(())
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        if let Ok(mut s) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            s.recv().await;
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}
