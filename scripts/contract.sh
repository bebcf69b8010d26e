#!/usr/bin/env bash
# Contract fuzzing: schemathesis generates requests from api/openapi.yaml (valid and invalid)
# against a real `slamd serve` and checks that no response is a 5xx and that every response
# (status, content type, body schema) is one the document declares.
#
#   scripts/contract.sh                 # bounded run (what CI does, a few minutes)
#   EXAMPLES=100 MAX_TIME=1200 scripts/contract.sh    # a longer one
#
# The server runs with a tokens file and is called with an admin token, so every route is
# reachable, then for a shorter while with a `write` and a `read` token of another owner, so
# that refusals (403, sessions of others hidden as 404) are fuzzed too; it listens on a free
# loopback port with a scratch data directory.
set -euo pipefail
cd "$(dirname "$0")/.."

EXAMPLES="${EXAMPLES:-15}"
# A cap on the admin run (the stateful phase alone could go on for long), and on each of the
# two runs with lesser roles.
MAX_TIME="${MAX_TIME:-240}"
ROLE_MAX_TIME="${ROLE_MAX_TIME:-45}"
SEED="${SEED:-1}"
SCHEMATHESIS_VERSION="4.32.5"
TARGET="${CARGO_TARGET_DIR:-target}"
VENV="${CONTRACT_VENV:-$TARGET/contract-venv}"

if ! "$VENV/bin/schemathesis" --version 2>/dev/null | grep -q "$SCHEMATHESIS_VERSION"; then
  # Debian ships venv's pip bootstrap separately.
  if ! python3 -c 'import ensurepip' >/dev/null 2>&1 && command -v apt-get >/dev/null; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-venv >/dev/null
  fi
  rm -rf "$VENV"
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q "schemathesis==$SCHEMATHESIS_VERSION"
fi

cargo build --locked --bin slamd
BIN="$TARGET/debug/slamd"

WORK="$(mktemp -d)"
secret() { echo "contract-$1-$(od -An -N12 -tx1 /dev/urandom | tr -d ' \n')"; }
TOKEN="$(secret admin)"
WRITE_TOKEN="$(secret write)"
READ_TOKEN="$(secret read)"
printf '{"tokens": [{"token": "%s", "role": "admin", "owner": "contract"},
  {"token": "%s", "role": "write", "owner": "robots"},
  {"token": "%s", "role": "read", "owner": "robots"}]}\n' \
  "$TOKEN" "$WRITE_TOKEN" "$READ_TOKEN" >"$WORK/tokens.json"
PORT="$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
BASE="http://127.0.0.1:$PORT"

RUST_LOG="${RUST_LOG:-slamd=warn}" "$BIN" serve --addr "127.0.0.1:$PORT" --data-dir "$WORK/data" \
  --durability os --tokens "$WORK/tokens.json" >"$WORK/server.log" 2>&1 &
SERVER=$!
cleanup() {
  kill -TERM "$SERVER" 2>/dev/null || true
  wait "$SERVER" 2>/dev/null || true
  if grep -q "panicked" "$WORK/server.log"; then
    echo "contract: the server panicked:" >&2
    grep -A5 panicked "$WORK/server.log" >&2
    STATUS=1
  fi
  rm -rf "$WORK"
}
STATUS=0
trap 'cleanup; exit $STATUS' EXIT

for _ in $(seq 100); do
  curl -fsS "$BASE/healthz" >/dev/null 2>&1 && break
  sleep 0.1
done

# One worker: with two, a run here failed inside the tool, not the API: hypothesis parsing a
# lambda's source on CPython 3.11.7 raised "SystemError: AST constructor recursion depth
# mismatch" (the error of python/cpython#106905, seen in threaded programs).
fuzz() { # TOKEN MAX_TIME
  "$VENV/bin/schemathesis" run api/openapi.yaml --url "$BASE" \
    --header "Authorization: Bearer $1" \
    --checks not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance \
    --max-examples "$EXAMPLES" --max-time "$2" --seed "$SEED" --workers 1 \
    --request-timeout 30 --no-color --warnings off
}
echo "contract: admin token"
fuzz "$TOKEN" "$MAX_TIME" || STATUS=$?
echo "contract: write token (owner robots)"
fuzz "$WRITE_TOKEN" "$ROLE_MAX_TIME" || STATUS=$?
echo "contract: read token (owner robots)"
fuzz "$READ_TOKEN" "$ROLE_MAX_TIME" || STATUS=$?
