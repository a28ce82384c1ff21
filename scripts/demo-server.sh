# Sourced by the scripts that test a live server (schemathesis.sh,
# browser-test.sh): `start_demo_server DIR TOKEN [server flags…]` starts
# target/release/objloc-server --demo on free loopback ports with its store
# and log in DIR, waits until /readyz answers, and sets `http_port`,
# `grpc_port` and `server_pid`; the caller's EXIT trap stops it
# (`stop_demo_server`). A server that dies while starting prints its log.
free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }

start_demo_server() {
  local dir=$1 token=$2
  shift 2
  http_port=$(free_port); grpc_port=$(free_port)
  target/release/objloc-server "$@" --data "$dir/store" --demo --token "$token" \
    --grpc "127.0.0.1:$grpc_port" --http "127.0.0.1:$http_port" > "$dir/server.log" 2>&1 &
  server_pid=$!
  for _ in $(seq 100); do
    curl -sf "http://127.0.0.1:$http_port/readyz" > /dev/null 2>&1 && return 0
    kill -0 "$server_pid" 2>/dev/null || { cat "$dir/server.log" >&2; return 1; }
    sleep 0.1
  done
  echo "objloc-server did not become ready in 10 s" >&2
  return 1
}

stop_demo_server() {
  kill "$server_pid" 2>/dev/null || true
  wait "$server_pid" 2>/dev/null || true
}
