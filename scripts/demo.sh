#!/bin/sh
# make demo: render a small synthetic film block, start the service on the embedded SQLite
# default, submit the block through the REST API, follow the job, print the exterior
# orientation summary and the check point RMSE, stop the service.
set -eu
BIN=${BIN:-.venv/bin}
PORT=${AEROTRI_DEMO_PORT:-8765}
WORK=$(mktemp -d "${TMPDIR:-/tmp}/aerotri-demo.XXXXXX")
SERVER=""
cleanup() {
    if [ -n "$SERVER" ]; then kill "$SERVER" 2>/dev/null || true; wait "$SERVER" 2>/dev/null || true; fi
    rm -rf "$WORK"
}
trap cleanup EXIT INT TERM

echo "== rendering a synthetic film block (2 strips x 4 scans of 1000 px) in $WORK/block"
"$BIN/aerotri" synth "$WORK/block" --strips 2 --images-per-strip 4 --camera film --scan-px 1000 | tail -n 1
KEY=$("$BIN/aerotri" keys create demo --data-dir "$WORK/data")

echo "== starting aerotri serve on http://127.0.0.1:$PORT (SQLite in $WORK/data, 1 worker)"
"$BIN/aerotri" serve --port "$PORT" --data-dir "$WORK/data" --workers 1 > "$WORK/serve.log" 2>&1 &
SERVER=$!
"$BIN/python" - "$PORT" <<'PY'
import sys, time, httpx
url = f"http://127.0.0.1:{sys.argv[1]}/readyz"
for _ in range(120):
    try:
        if httpx.get(url, timeout=2).status_code == 200:
            sys.exit(0)
    except httpx.TransportError:
        pass
    time.sleep(0.5)
sys.exit("the service did not start; see serve.log")
PY

echo "== submitting the block through the REST API"
"$BIN/aerotri" submit "$WORK/block" --url "http://127.0.0.1:$PORT" --key "$KEY" --name "demo block"
echo "== stopping the service"
