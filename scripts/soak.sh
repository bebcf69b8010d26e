#!/usr/bin/env bash
# Soak: `slamd load` for DURATION seconds (default 600) over 64 sessions against a real
# `slamd serve` (release build, tokens file, durable SQLite store with `os` durability, in a
# scratch directory), sampling the server's resident memory every 5 s. Prints the load
# report (requests, errors, throughput, latency, memory start/end/max) and keeps the JSON.
#
#   scripts/soak.sh            # 10 minutes
#   DURATION=60 scripts/soak.sh
#
# A measurement, not a test: CI does not run it.
set -euo pipefail
cd "$(dirname "$0")/.."

DURATION="${DURATION:-600}"
SESSIONS="${SESSIONS:-64}"
TRAJECTORY="${TRAJECTORY:-5000}"
OUT="${OUT:-soak.json}"
TARGET="${CARGO_TARGET_DIR:-target}"

cargo build --release --locked --bin slamd
BIN="$TARGET/release/slamd"
WORK="$(mktemp -d)"
TOKEN="soak-writer-$(od -An -N12 -tx1 /dev/urandom | tr -d ' \n')"
printf '{"tokens": [{"token": "%s", "role": "write", "owner": "soak"}]}\n' "$TOKEN" >"$WORK/tokens.json"
PORT="$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"

RUST_LOG=slamd=warn "$BIN" serve --addr "127.0.0.1:$PORT" --data-dir "$WORK/data" --durability os \
  --tokens "$WORK/tokens.json" --trajectory-capacity "$TRAJECTORY" >"$WORK/server.log" 2>&1 &
SERVER=$!
trap 'kill -TERM $SERVER 2>/dev/null || true; wait $SERVER 2>/dev/null || true; rm -rf "$WORK"' EXIT
for _ in $(seq 100); do
  curl -fsS "http://127.0.0.1:$PORT/healthz" >/dev/null 2>&1 && break
  sleep 0.1
done

"$BIN" load --url "http://127.0.0.1:$PORT" --token "$TOKEN" --sessions "$SESSIONS" \
  --duration "$DURATION" --rss-every 5 --rss-pid "$SERVER" --json >"$OUT"
python3 - "$OUT" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
p = r["phases"][0]; m = r["memory"]
print(f"{p['seconds']:.0f} s, {p['requests']} requests, {p['errors']} errors, "
      f"{p['requests_per_s']:.0f} req/s, p50 {p['latency_ms']['p50']:.2f} ms, p99 {p['latency_ms']['p99']:.2f} ms")
s = m["samples"]
def at(t): return min(s, key=lambda x: abs(x[0] - t))[1]
print(f"server RSS: start {m['start_mib']:.1f} MiB, 60 s {at(60):.1f}, 300 s {at(300):.1f}, "
      f"end {m['end_mib']:.1f} MiB, max {m['max_mib']:.1f} MiB ({len(s)} samples)")
PY
