#!/usr/bin/env bash
# `make cluster-demo`: ursa as a cluster on this machine, without containers. PostgreSQL
# (the machine's service at $URSA_DEMO_POSTGRES, or Debian's package started here), a local
# S3 server (moto), 2 API replicas and 3 workers on loopback (`--job-shards 3`); queues a
# trajectory sweep (split across the workers) and six trajectory jobs through both replicas,
# reads the results back through the other, and stops everything.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
ADMIN="${URSA_DEMO_POSTGRES:-postgres://postgres@127.0.0.1:5432/postgres}"
URSA=./target/release/ursa
[ -x "$URSA" ] || cargo build --release --bin ursa
WORK="$(mktemp -d)"
PIDS=()
cleanup() {
  for p in "${PIDS[@]}"; do kill "$p" 2>/dev/null || true; done
  wait 2>/dev/null || true
  psql "$ADMIN" -qc "DROP DATABASE IF EXISTS ursa_demo WITH (FORCE)" >/dev/null 2>&1 || true
  [ -n "${PGDEMO:-}" ] && runuser -u postgres -- "$PGBIN/pg_ctl" -D "$PGDEMO" stop -m fast >/dev/null 2>&1 || true
  rm -rf "$WORK"
}
trap cleanup EXIT

if ! psql "$ADMIN" -qAtc 'SELECT 1' >/dev/null 2>&1; then
  # No server: Debian's PostgreSQL in a scratch cluster (it refuses to run as root).
  command -v pg_ctlcluster >/dev/null || apt-get install -y --no-install-recommends postgresql >/dev/null
  PGBIN="$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -1)"
  PGDEMO="$WORK/pg"
  mkdir -p "$PGDEMO" && chown postgres "$PGDEMO"
  runuser -u postgres -- "$PGBIN/initdb" -D "$PGDEMO" -A trust >/dev/null
  runuser -u postgres -- "$PGBIN/pg_ctl" -D "$PGDEMO" -o "-p 55432 -k /tmp" -l "$PGDEMO/log" start >/dev/null
  ADMIN="postgres://postgres@127.0.0.1:55432/postgres"
fi
psql "$ADMIN" -qc "DROP DATABASE IF EXISTS ursa_demo WITH (FORCE)" >/dev/null 2>&1
psql "$ADMIN" -qc "CREATE DATABASE ursa_demo" >/dev/null
DB="${ADMIN%/*}/ursa_demo"

"$PYTHON" -c 'import moto.server' 2>/dev/null || make python-deps
S3_PORT=$("$PYTHON" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
"$PYTHON" -m moto.server -H 127.0.0.1 -p "$S3_PORT" >"$WORK/moto.log" 2>&1 &
PIDS+=($!)
until curl -fs "http://127.0.0.1:$S3_PORT/" >/dev/null; do sleep 0.2; done
curl -fs -X PUT "http://127.0.0.1:$S3_PORT/ursa-demo" >/dev/null
export AWS_ENDPOINT_URL="http://127.0.0.1:$S3_PORT" AWS_ALLOW_HTTP=true AWS_REGION=us-east-1
export AWS_ACCESS_KEY_ID=demo AWS_SECRET_ACCESS_KEY=demo
export URSA_DATABASE_URL="$DB" URSA_BLOB_URL="s3://ursa-demo/pictures"
export URSA_MODELS_DIR="$PWD/var/models"

start() { # name, args...
  local name=$1; shift
  "$URSA" "$@" --data-dir "$WORK/$name" >"$WORK/$name.log" 2>&1 &
  PIDS+=($!)
}
start api-1 serve --no-workers --http-addr 127.0.0.1:18181 --grpc-addr 127.0.0.1:15151
start api-2 serve --no-workers --http-addr 127.0.0.1:18182 --grpc-addr 127.0.0.1:15152
for i in 1 2 3; do start "worker-$i" worker --job-shards 3 --http-addr "127.0.0.1:1819$i"; done
for port in 18181 18182 18191 18192 18193; do
  until curl -fs "http://127.0.0.1:$port/readyz" >/dev/null; do sleep 0.2; done
done
echo "cluster up: API on :18181 and :18182, workers' health on :18191-18193"
echo "  database $DB, blobs s3://ursa-demo/pictures on :$S3_PORT"

"$PYTHON" - <<'PY'
import json, time, urllib.request
A, B = "http://127.0.0.1:18181", "http://127.0.0.1:18182"
def call(method, url, body=None):
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(url, data=data, method=method, headers={"content-type": "application/json"})
    with urllib.request.urlopen(req) as r:
        return json.load(r)
sweep = call("POST", A + "/v1/trajectory-sweeps", {
    "request": {"robot": "irb140", "task": {"kind": "positioning", "target_mm": [400, 100, 300]}},
    "grid": {"sigma_ini": [1, 10], "v": [0.05, 0.1], "epsilon_ini": [1000], "alpha": [1e-7], "seeds": 4}})
print("queued sweep", sweep["id"], "through replica 1")
jobs = [call("POST", (A, B)[i % 2] + "/v1/trajectory-jobs", {
    "robot": "irb140", "task": {"kind": "positioning", "target_mm": [400, 100, 300]}, "seed": i})
    for i in range(6)]
ids = [sweep["id"]] + [j["id"] for j in jobs]
while True:
    states = [call("GET", f"{B}/v1/jobs/{i}") for i in ids]
    if all(s["status"] in ("finished", "failed", "cancelled") for s in states):
        break
    time.sleep(0.5)
workers = {}
for i in ids:
    with urllib.request.urlopen(f"{B}/v1/jobs/{i}/events") as r:
        for line in r.read().decode().splitlines():
            if line.startswith("data:"):
                d = json.loads(line[5:])["data"]
                if d.get("status") == "running":
                    workers.setdefault(d["worker"].split("/")[0], []).append(i[:8])
for s in states:
    print(f"  job {s['id'][:8]} {s['kind']:<16} {s['status']} (attempts {s['attempts']})")
print("jobs per worker process:", {w: len(j) for w, j in workers.items()})
rows = call("GET", f"{A}/v1/trajectory-sweeps/{sweep['id']}")["rows"]
print("sweep read back through replica 1:", len(rows), "grid cells,",
      sum(r["converged"] for r in rows), "of", sum(r["seeds"] for r in rows), "seeds converged")
assert all(s["status"] == "finished" for s in states)
# How soon an idle worker process takes a job queued through an API replica (NOTIFY wakes
# it; without the notification it would be the 1 s poll).
from datetime import datetime
def at(t):
    return datetime.fromisoformat(t.replace("Z", "+00:00"))
waits = []
for i in range(5):
    j = call("POST", B + "/v1/trajectory-jobs", {
        "robot": "irb140", "task": {"kind": "positioning", "target_mm": [400, 100, 300]}, "seed": 100 + i})
    while (s := call("GET", f"{A}/v1/jobs/{j['id']}"))["status"] != "finished":
        time.sleep(0.2)
    waits.append((at(s["started_at"]) - at(s["created_at"])).total_seconds() * 1e3)
print("queued on an API replica -> started on an idle worker: ms", sorted(round(w) for w in waits))
PY
echo "cluster demo: done"
