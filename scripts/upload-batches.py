#!/usr/bin/env python3
"""The operator's path, batched every way (issue 24): `objloc map build` of a
frame range of a dataset, then `objloc upload --batch B` to a fresh
`objloc-server --map-kind landmarks` for each B, the map file shuffled, and an
upload killed with -9 part-way and resumed; each map's `objloc stats`
(landmarks, bytes per km, digest) and the upload's keyframes per second.

  scripts/upload-batches.py --dataset ../shared/data/objects/kitti00 \\
      --frames 628-1424 [--batches 1,50,5000] [--json out.json]

Needs target/release/objloc and objloc-server (cargo build --release).
"""

import argparse
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request

BIN = os.path.join(os.path.dirname(__file__), "..", "target", "release")
TOKEN = "upload-batches-token"


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, data):
        self.grpc, self.http = free_port(), free_port()
        self.proc = subprocess.Popen(
            [os.path.join(BIN, "objloc-server"), "--data", data, "--grpc", f"127.0.0.1:{self.grpc}",
             "--http", f"127.0.0.1:{self.http}", "--token", TOKEN, "--map-kind", "landmarks"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + 30
        while time.time() < deadline:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{self.http}/readyz", timeout=1)
                return
            except OSError:
                time.sleep(0.05)
        raise SystemExit("objloc-server did not get ready")

    @property
    def url(self):
        return f"http://127.0.0.1:{self.grpc}"

    def stats(self):
        out = subprocess.run([os.path.join(BIN, "objloc"), "stats", "--server", self.url],
                             check=True, capture_output=True, text=True).stdout
        return json.loads(out)

    def stop(self):
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(timeout=30)


def upload(server, map_file, batch):
    t = time.time()
    r = subprocess.run([os.path.join(BIN, "objloc"), "upload", "--server", server.url, "--token", TOKEN,
                        "--batch", str(batch), map_file], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"objloc upload failed:\n{r.stdout}{r.stderr}")
    return time.time() - t


def row(name, st, seconds, n):
    return {"case": name, "landmarks": st["landmarks"], "map_bytes_per_km": round(st["map_bytes_per_km"]),
            "map_digest": st["map_digest"], "open_drives": st["open_drives"],
            "upload_s": round(seconds, 3), "keyframes_per_s": round(n / seconds) if seconds else None}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--frames", required=True, help="A-B, inclusive")
    ap.add_argument("--batches", default="1,50,5000")
    ap.add_argument("--json")
    args = ap.parse_args()
    a, b = (int(x) for x in args.frames.split("-"))
    work = tempfile.mkdtemp(prefix="upload-batches-")
    ds = os.path.join(work, os.path.basename(os.path.normpath(args.dataset)))
    os.makedirs(os.path.join(ds, "frames"))
    for name in os.listdir(os.path.join(args.dataset, "frames")):
        if a <= int(name.split(".")[0]) <= b:
            os.symlink(os.path.abspath(os.path.join(args.dataset, "frames", name)), os.path.join(ds, "frames", name))
    os.symlink(os.path.abspath(os.path.join(args.dataset, "poses.csv")), os.path.join(ds, "poses.csv"))
    map_file = os.path.join(work, "map.jsonl")
    subprocess.run([os.path.join(BIN, "objloc"), "map", "build", "--dataset", ds, "--origin", "49.011,8.4237",
                    "--min-spacing-m", "0", "-o", map_file], check=True, stdout=subprocess.DEVNULL)
    lines = open(map_file).read().splitlines()
    n = len(lines)
    rows = []

    def fresh(name):
        return Server(os.path.join(work, name))

    for batch in (int(x) for x in args.batches.split(",")):
        s = fresh(f"store-{batch}")
        seconds = upload(s, map_file, batch)
        rows.append(row(f"batch {batch}", s.stats(), seconds, n))
        s.stop()
        os.remove(map_file + ".acked")
    # The file shuffled (lines in a seeded random order), batch 50.
    shuffled = os.path.join(work, "shuffled.jsonl")
    order = lines[:]
    random.Random(24).shuffle(order)
    open(shuffled, "w").write("\n".join(order) + "\n")
    s = fresh("store-shuffled")
    seconds = upload(s, shuffled, 50)
    rows.append(row("shuffled, batch 50", s.stats(), seconds, n))
    s.stop()
    # Killed with -9 once 40 % are acknowledged, then resumed (batch 1).
    s = fresh("store-killed")
    acked = map_file + ".acked"
    p = subprocess.Popen([os.path.join(BIN, "objloc"), "upload", "--server", s.url, "--token", TOKEN, "--batch", "1",
                          map_file], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while p.poll() is None:
        if os.path.exists(acked) and sum(1 for _ in open(acked)) >= 0.4 * n:
            p.kill()
            break
        time.sleep(0.01)
    p.wait()
    before = sum(1 for _ in open(acked))
    seconds = upload(s, map_file, 1)
    r = row(f"killed at {before}/{n}, resumed (batch 1)", s.stats(), seconds, n - before)
    rows.append(r)
    s.stop()
    same = len({r["map_digest"] for r in rows}) == 1
    print(f"{n} keyframes of frames {args.frames}; one map digest for every case: {same}")
    for r in rows:
        print(f"  {r['case']:<36} {r['landmarks']:>5} landmarks {r['map_bytes_per_km']:>6} B/km digest "
              f"{r['map_digest']} upload {r['upload_s']} s ({r['keyframes_per_s']} keyframes/s)")
    if args.json:
        json.dump({"keyframes": n, "frames": args.frames, "same_map": same, "cases": rows}, open(args.json, "w"),
                  indent=2)
    sys.exit(0 if same else 1)


if __name__ == "__main__":
    main()
