#!/usr/bin/env bash
# One server against several on one PostgreSQL database and one S3 bucket, under the same load
# (docs/RESULTS.md "Several servers on PostgreSQL and an object store"): `heatcorr bench load` with
# its defaults except the mesh size, run three times, one after the other:
#   single.json     one server, SQLite and the data directory (the default setup)
#   shared1.json    one server on PostgreSQL + the object store
#   shared3.json    three servers on PostgreSQL + the object store, the clients spread over them
# PostgreSQL (Debian's postgresql: a throwaway cluster in a temporary directory) and moto's S3 server
# (PyPI: moto[s3] flask flask-cors) are started here on loopback and stopped at the end.
# Usage: eval/experiments/replicas_load.sh OUT_DIR   (release build: cargo build --release; as root,
#        PostgreSQL runs as the postgres user)
set -euo pipefail
out=${1:?output directory}
bin=$(realpath "${BIN:-target/release/heatcorr}")
vertices=${VERTICES:-7000}
extra=(${EXTRA:-})   # more bench load options, for a quick trial of the script
mkdir -p "$out"
tmp=$(mktemp -d)
pgbin=$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -1)
as_pg=()
if [ "$(id -u)" = 0 ]; then chown postgres: "$tmp"; as_pg=(setpriv --reuid=postgres --regid=postgres --init-groups --); fi
free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
pgport=$(free_port); s3port=$(free_port)
"${as_pg[@]}" "$pgbin/initdb" -D "$tmp/pg" -U heatcorr -A trust -E UTF8 --no-sync > "$tmp/initdb.log"
"${as_pg[@]}" "$pgbin/postgres" -D "$tmp/pg" -p "$pgport" -k "$tmp" -c listen_addresses=127.0.0.1 \
  -c max_connections=100 > "$tmp/pg.log" 2>&1 &
pg=$!
python3 -m moto.server -H 127.0.0.1 -p "$s3port" > "$tmp/s3.log" 2>&1 &
s3=$!
trap 'kill $pg $s3 2>/dev/null; wait 2>/dev/null; rm -rf "$tmp"' EXIT
for _ in $(seq 100); do
  curl -sf "http://127.0.0.1:$s3port/" > /dev/null && "$pgbin/pg_isready" -q -h 127.0.0.1 -p "$pgport" && break
  sleep 0.2
done
run() { # NAME REPLICAS [shared]
  local name=$1 replicas=$2
  if [ "${3:-}" = shared ]; then
    local db="bench_$name"
    "$pgbin/psql" -q -h 127.0.0.1 -p "$pgport" -U heatcorr -d postgres -c "CREATE DATABASE $db"
    curl -sf -X PUT "http://127.0.0.1:$s3port/$name" > /dev/null
    HEATCORR_DATABASE_URL="postgres://heatcorr@127.0.0.1:$pgport/$db" HEATCORR_OBJECT_STORE="s3://$name/heatcorr" \
      AWS_ENDPOINT_URL="http://127.0.0.1:$s3port" AWS_ACCESS_KEY_ID=testing AWS_SECRET_ACCESS_KEY=testing \
      AWS_REGION=us-east-1 "$bin" bench load --vertices "$vertices" --replicas "$replicas" "${extra[@]}" > "$out/$name.json" 2> "$out/$name.log"
  else
    "$bin" bench load --vertices "$vertices" --replicas "$replicas" "${extra[@]}" > "$out/$name.json" 2> "$out/$name.log"
  fi
}
run single 1
run shared1 1 shared
run shared3 3 shared
python3 - "$out" <<'EOF'
import json, sys
out = sys.argv[1]
for name in ["single", "shared1", "shared3"]:
    v = json.load(open(f"{out}/{name}.json"))
    c = v["phases"]["correspondences"]
    u = v["phases"]["uploads"]
    print(f'{name}: {c["ok_per_s"]:.1f} maps/s, p50 {c["latency_ms"]["p50"]:.0f} ms, p99 {c["latency_ms"]["p99"]:.0f} ms, '
          f'statuses {c["statuses"]}; uploads preprocessed in {u["preprocessing"]["all_done_s"]:.1f} s; '
          f'peak RSS {v["server"]["peak_rss_mb"]:.0f} MB; ok {v["ok"]}')
    k = v["phases"].get("claims") or {}
    for case in ["idle_servers", "submitting_server_busy"]:
        w = k.get(case)
        if isinstance(w, dict):
            print(f'  claim wait, {case}: ms {w["claim_wait_ms"]}')
EOF
