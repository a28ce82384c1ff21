#!/usr/bin/env python3
# Issue 26, attack 3, against a running objloc-server --demo: 64 connections from
# 127.0.0.1 send 512-object queries as fast as they can; a victim on 127.0.0.2 sends
# 20-object queries: the share answered and its p50/p99.
#   scripts/attack-hog.py HTTP_PORT
import json, socket, sys, threading, time, http.client
HTTP = int(sys.argv[1])
big = [{"x": (i % 37) * 1.7 - 30.0, "y": (i // 37) * 2.3 - 15.0, "z": 0.5, "class": 80} for i in range(512)]
hog_body = json.dumps({"lat": 49.0112, "lon": 8.4233, "accuracy_m": 5.0, "objects": big})
small = json.dumps({"lat": 49.0112, "lon": 8.4233, "accuracy_m": 5.0, "objects": big[:20]})
stop = time.time() + 12
counts = {"ok": 0, "other": 0}
def hog():
    c = http.client.HTTPConnection("127.0.0.1", HTTP, timeout=10, source_address=("127.0.0.1", 0))
    while time.time() < stop:
        c.request("POST", "/v1/localize", hog_body, {"Content-Type": "application/json"})
        r = c.getresponse(); r.read()
        counts["ok" if r.status == 200 else "other"] += 1
ts = [threading.Thread(target=hog) for _ in range(64)]
[t.start() for t in ts]
time.sleep(1.0)
v = http.client.HTTPConnection("127.0.0.1", HTTP, timeout=10, source_address=("127.0.0.2", 0))
ms, ok, n = [], 0, 0
while time.time() < stop - 0.5:
    t = time.time()
    v.request("POST", "/v1/localize", small, {"Content-Type": "application/json"})
    r = v.getresponse(); r.read()
    n += 1; ok += r.status == 200; ms.append((time.time() - t) * 1e3)
[t.join() for t in ts]
ms.sort()
print(json.dumps({"victim_queries": n, "answered_pct": 100.0 * ok / n, "p50_ms": ms[n // 2], "p99_ms": ms[min(n - 1, n * 99 // 100)], "hog": counts}))
