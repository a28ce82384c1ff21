#!/usr/bin/env python3
# Issue 26, attack 1, against a running objloc-server: 4 160 zero-byte connections
# from 65 loopback addresses (64 each, the per-client bound) fill max_connections;
# a victim on 127.0.0.2 then sends HTTP localisations for 15 s: the share answered
# and its p50/p99. Run the server with http_header_read_timeout_ms = 60000 so the
# silent sockets are not closed by their own deadline meanwhile:
#   scripts/attack-silent.py GRPC_PORT HTTP_PORT
import asyncio, json, socket, sys, time

GRPC, HTTP = int(sys.argv[1]), int(sys.argv[2])

async def silent(addr, port):
    loop = asyncio.get_running_loop()
    s = socket.socket(); s.setblocking(False); s.bind((addr, 0))
    try:
        await loop.sock_connect(s, ("127.0.0.1", port))
    except OSError:
        s.close(); return None
    return s

def victim_query():
    body = json.dumps({"lat": 49.0112, "lon": 8.4233, "accuracy_m": 5.0,
                       "objects": [{"x": 1.0, "y": 2.0, "z": 0.0, "class": 80}]}).encode()
    t = time.time()
    s = socket.create_connection(("127.0.0.1", HTTP), timeout=5, source_address=("127.0.0.2", 0))
    req = (b"POST /v1/localize HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nConnection: close\r\n"
           b"Content-Length: " + str(len(body)).encode() + b"\r\n\r\n" + body)
    s.sendall(req)
    data = b""
    while True:
        c = s.recv(65536)
        if not c: break
        data += c
    s.close()
    return data.startswith(b"HTTP/1.1 200"), (time.time() - t) * 1e3

async def main():
    socks = []
    for a in range(65):
        for i in range(64):
            port = GRPC if i % 2 == 0 else HTTP
            socks.append(await silent(f"127.0.0.{10 + a}", port))
    held = [s for s in socks if s]
    print(f"opened {len(held)} silent connections")
    ok, ms = 0, []
    start = time.time()
    n = 0
    while time.time() - start < 15:
        n += 1
        try:
            good, t = victim_query()
        except OSError:
            good, t = False, 5000.0
        ok += good; ms.append(t)
        await asyncio.sleep(0.05)
    ms.sort()
    print(json.dumps({"victim_queries": n, "answered": ok, "answered_pct": 100.0 * ok / n,
                      "p50_ms": ms[len(ms)//2], "p99_ms": ms[min(len(ms)-1, len(ms)*99//100)]}))

asyncio.run(main())
