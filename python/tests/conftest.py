"""Fixtures: the repository's bundled data and real objloc servers on loopback
(the release binaries `cargo build --release` made; OBJLOC_BIN_DIR overrides)."""

import json
import os
import socket
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(os.environ.get("OBJLOC_BIN_DIR", ROOT / "target" / "release"))
FIXTURES = ROOT / "tests" / "fixtures"
TOKEN = "python-tests-operator-token"


def binary(name: str) -> str:
    path = BIN / name
    if not path.exists():
        pytest.fail(f"{path} is missing: run `cargo build --release` first (or set OBJLOC_BIN_DIR)")
    return str(path)


def objloc(*args: str) -> str:
    """Runs the objloc CLI; its stdout, or the test fails with its stderr."""
    p = subprocess.run([binary("objloc"), *args], capture_output=True, text=True)
    if p.returncode != 0:
        pytest.fail(f"objloc {' '.join(args)} exited {p.returncode}:\n{p.stderr}")
    return p.stdout


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """An objloc-server child on loopback, ready when its /readyz says so."""

    def __init__(self, data: Path, *args: str):
        self.grpc_port, self.http_port = free_port(), free_port()
        self.log = open(data.parent / f"{data.name}.log", "w")
        self.proc = subprocess.Popen(
            [
                binary("objloc-server"),
                "--data", str(data),
                "--grpc", f"127.0.0.1:{self.grpc_port}",
                "--http", f"127.0.0.1:{self.http_port}",
                *args,
            ],
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )
        deadline = time.time() + 30
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"objloc-server exited {self.proc.returncode}; see {self.log.name}")
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.http_port}/readyz", timeout=1) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if time.time() > deadline:
                raise RuntimeError("objloc-server not ready within 30 s")
            time.sleep(0.1)
        self.url = f"http://127.0.0.1:{self.grpc_port}"

    def stop(self):
        self.proc.terminate()
        self.proc.wait(timeout=30)
        self.log.close()


@pytest.fixture(scope="session")
def demo_server(tmp_path_factory):
    """`objloc-server --demo` with the landmark map `objloc demo` uses."""
    s = Server(tmp_path_factory.mktemp("demo") / "data", "--demo", "--map-kind", "landmarks")
    yield s
    s.stop()


@pytest.fixture()
def empty_server(tmp_path):
    """A landmark server with an empty map and an operator token."""
    s = Server(tmp_path / "data", "--map-kind", "landmarks", "--token", TOKEN)
    yield s
    s.stop()


@pytest.fixture(scope="session")
def demo_queries(tmp_path_factory):
    """The demo's 78 queries as `objloc map demo --queries` writes them (true fixes)."""
    d = tmp_path_factory.mktemp("queries")
    objloc("map", "demo", "-o", str(d / "map.jsonl"), "--queries", str(d / "queries.jsonl"))
    return [json.loads(line) for line in open(d / "queries.jsonl")]
