//! A cluster on loopback, for `objloc cluster-demo`, `objloc soak` and the tests:
//! a real `nats-server -js` and real `objloc-server` nodes as child
//! processes, each on free ports, killed with -9 and restarted on the same
//! data folders. Nothing here is used by a serving node.

use std::io;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

/// A free loopback port (bound and released: good enough on a test box).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map(|a| a.port()).unwrap_or(0)
}

/// The `nats-server` to run: `OBJLOC_NATS_SERVER`, else `.nats/bin/nats-server`
/// (scripts/setup-nats.sh) in the working directory or a folder above it.
///
/// # Errors
/// None found: the message says how to install one.
pub fn nats_server_binary() -> io::Result<PathBuf> {
    if let Some(p) = std::env::var_os("OBJLOC_NATS_SERVER") {
        return Ok(PathBuf::from(p));
    }
    let mut dir = std::env::current_dir()?;
    loop {
        let candidate = dir.join(".nats/bin/nats-server");
        if candidate.is_file() {
            return Ok(candidate);
        }
        if !dir.pop() {
            return Err(io::Error::new(
                io::ErrorKind::NotFound,
                "no nats-server: run scripts/setup-nats.sh (installs 2.15.1 into .nats/) or set OBJLOC_NATS_SERVER",
            ));
        }
    }
}

/// A `nats-server -js` child on a fixed port and store folder (so a restart
/// finds its streams).
pub struct Nats {
    bin: PathBuf,
    dir: PathBuf,
    /// Its client port.
    pub port: u16,
    child: Option<Child>,
    // A configuration file it is started with (settings the flags lack).
    config: Option<PathBuf>,
}

impl Nats {
    /// Starts one with JetStream storage under `dir`.
    ///
    /// # Errors
    /// It cannot be spawned.
    pub fn start(bin: &Path, dir: &Path) -> io::Result<Nats> {
        Nats::start_with_config(bin, dir, "")
    }

    /// Starts one with JetStream storage under `dir` and `config` (lines of
    /// a nats-server configuration file, e.g. `max_payload: 65536`).
    ///
    /// # Errors
    /// It cannot be spawned, or the file cannot be written.
    pub fn start_with_config(bin: &Path, dir: &Path, config: &str) -> io::Result<Nats> {
        let file = if config.is_empty() {
            None
        } else {
            let file = dir.with_extension("conf");
            std::fs::write(&file, config)?;
            Some(file)
        };
        let mut n = Nats { bin: bin.into(), dir: dir.into(), port: free_port(), child: None, config: file };
        n.restart()?;
        Ok(n)
    }

    /// Its URL.
    pub fn url(&self) -> String {
        format!("nats://127.0.0.1:{}", self.port)
    }

    /// (Re)starts it on the same port and folder, and waits until it accepts connections.
    ///
    /// # Errors
    /// It cannot be spawned, or does not listen within 10 s.
    pub fn restart(&mut self) -> io::Result<()> {
        let mut command = Command::new(&self.bin);
        if let Some(file) = &self.config {
            command.arg("-c").arg(file);
        }
        let child = command
            .args(["-js", "-a", "127.0.0.1", "-p", &self.port.to_string(), "-sd"])
            .arg(&self.dir)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .map_err(|e| {
                io::Error::new(
                    e.kind(),
                    format!(
                        "starting {} ({e}): run scripts/setup-nats.sh or set OBJLOC_NATS_SERVER",
                        self.bin.display()
                    ),
                )
            })?;
        self.child = Some(child);
        wait_listening(self.port)
    }

    /// Kills it (-9).
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Drop for Nats {
    fn drop(&mut self) {
        self.kill();
    }
}

/// An `objloc-server` node of the cluster.
pub struct Node {
    bin: PathBuf,
    args: Vec<String>,
    /// Its HTTP port.
    pub http: u16,
    /// Its gRPC port.
    pub grpc: u16,
    child: Option<Child>,
    log: PathBuf,
}

impl Node {
    /// Starts a node on `data` following `nats`, with more `args` (a token,
    /// `--map-kind`, `--demo` …); its output goes to `data.log`.
    ///
    /// # Errors
    /// It cannot be spawned.
    pub fn start(bin: &Path, data: &Path, nats: &str, name: &str, args: &[&str]) -> io::Result<Node> {
        let mut all = vec!["--cluster", nats, "--node", name];
        all.extend_from_slice(args);
        Node::alone(bin, data, &all)
    }

    /// Starts a server on `data` with `args` and no cluster (unless `args`
    /// name one); its output goes to `data.log`.
    ///
    /// # Errors
    /// It cannot be spawned.
    pub fn alone(bin: &Path, data: &Path, args: &[&str]) -> io::Result<Node> {
        let (http, grpc) = (free_port(), free_port());
        let mut all: Vec<String> = vec![
            "--data".into(),
            data.display().to_string(),
            "--http".into(),
            format!("127.0.0.1:{http}"),
            "--grpc".into(),
            format!("127.0.0.1:{grpc}"),
        ];
        all.extend(args.iter().map(|a| a.to_string()));
        let mut n = Node { bin: bin.into(), args: all, http, grpc, child: None, log: data.with_extension("log") };
        n.restart()?;
        Ok(n)
    }

    /// Its HTTP base URL.
    pub fn url(&self) -> String {
        format!("http://127.0.0.1:{}", self.http)
    }

    /// (Re)starts it with the same folder, ports and arguments (killing it
    /// first if it runs).
    ///
    /// # Errors
    /// It cannot be spawned.
    pub fn restart(&mut self) -> io::Result<()> {
        // A running one first goes (else it would be left behind, holding
        // the store, and answer in the new one's place).
        self.kill9();
        let log = std::fs::OpenOptions::new().create(true).append(true).open(&self.log)?;
        let child = Command::new(&self.bin)
            .args(&self.args)
            .env("RUST_LOG", "warn")
            // A start-up error is then one line, the last of the log.
            .env("RUST_BACKTRACE", "0")
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()?;
        self.child = Some(child);
        Ok(())
    }

    /// Kills it with -9 (no shutdown, no flush).
    pub fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Its pid, while it runs.
    pub fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(Child::id)
    }

    /// Whether it exited (and how), without waiting.
    pub fn exited(&mut self) -> Option<std::process::ExitStatus> {
        self.child.as_mut().and_then(|c| c.try_wait().ok().flatten())
    }

    /// The end of its log (for a failure's message).
    pub fn log_tail(&self) -> String {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        text.lines().rev().take(15).collect::<Vec<_>>().into_iter().rev().collect::<Vec<_>>().join("\n")
    }
}

impl Drop for Node {
    fn drop(&mut self) {
        self.kill9();
    }
}

fn wait_listening(port: u16) -> io::Result<()> {
    let start = std::time::Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        if start.elapsed() > std::time::Duration::from_secs(10) {
            return Err(io::Error::new(io::ErrorKind::TimedOut, format!("nothing listens on port {port} after 10 s")));
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    Ok(())
}

/// The map bucket's stream as NATS has it now: (messages, last sequence).
///
/// # Errors
/// NATS unreachable or no such bucket.
pub async fn stream_state(nats_url: &str, bucket: &str) -> anyhow::Result<(u64, u64)> {
    let client = async_nats::connect(nats_url).await?;
    let js = async_nats::jetstream::new(client);
    let kv = js.get_key_value(bucket).await?;
    let info = kv.stream.get_info().await?;
    Ok((info.state.messages, info.state.last_sequence))
}
