#!/usr/bin/env bash
# The second pass of `make test`: the integration tests of the HTTP and gRPC faces and of the
# jobs, run again on PostgreSQL (a fresh database per test data dir) and an S3-compatible
# blob store (a local moto_server), as replicated deployments use them (issue 21).
#
# Without a PostgreSQL server or moto it says why and stops; under URSA_REQUIRE_FIXTURES
# (CI) that is a failure.
set -euo pipefail
cd "$(dirname "$0")/.."
ADMIN="${URSA_TEST_POSTGRES:-postgres://postgres@127.0.0.1:5432/postgres}"
PYTHON="${PYTHON:-python3}"
missing() {
  if [ -n "${URSA_REQUIRE_FIXTURES:-}" ] && [ "${URSA_REQUIRE_FIXTURES}" != 0 ]; then
    echo "test-replicated: $1, and URSA_REQUIRE_FIXTURES is set: these tests must run" >&2
    exit 1
  fi
  echo "test-replicated: skipping the PostgreSQL + S3 pass: $1"
  exit 0
}
command -v psql >/dev/null || missing "psql is not installed"
psql "$ADMIN" -qAtc 'SELECT 1' >/dev/null 2>&1 || missing "no PostgreSQL server answers at $ADMIN"
"$PYTHON" -c 'import moto.server' 2>/dev/null || missing "moto[server] is not installed (make python-deps)"

PORT="$("$PYTHON" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
"$PYTHON" -m moto.server -H 127.0.0.1 -p "$PORT" >/dev/null 2>&1 &
MOTO=$!
cleanup() {
  kill "$MOTO" 2>/dev/null || true
  # The databases this pass made (one per test data dir).
  psql "$ADMIN" -qAtc "SELECT datname FROM pg_database WHERE datname LIKE 'ursa_t_%'" 2>/dev/null |
    while read -r db; do psql "$ADMIN" -qc "DROP DATABASE IF EXISTS $db WITH (FORCE)" >/dev/null 2>&1 || true; done
}
trap cleanup EXIT
for _ in $(seq 100); do
  curl -fs "http://127.0.0.1:$PORT/" >/dev/null 2>&1 && break
  sleep 0.1
done
curl -fs -X PUT "http://127.0.0.1:$PORT/ursa-test" >/dev/null

export URSA_TEST_STORE=postgres URSA_TEST_BLOB_URL=s3://ursa-test
export AWS_ENDPOINT_URL="http://127.0.0.1:$PORT" AWS_ALLOW_HTTP=true AWS_REGION=us-east-1
export AWS_ACCESS_KEY_ID=test AWS_SECRET_ACCESS_KEY=test
echo "test-replicated: the HTTP, gRPC and job tests on PostgreSQL ($ADMIN) and S3 (moto on port $PORT)"
# The modules of tests/http_api.rs, grpc_api.rs, grpc_jobs.rs and jobs.rs in the suite binary;
# further arguments go to the test harness (more filters, --nocapture).
cargo test --release --test suite -- http_api:: grpc_api:: grpc_jobs:: jobs:: "$@"
