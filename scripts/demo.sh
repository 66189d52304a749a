#!/usr/bin/env bash
# Set up a virtual environment, start the embedded service (`toothseg serve`: in-process
# workers, SQLite job store, no Redis), send it the bundled example scan, poll the job and
# fetch the labels as JSON and GLB. Leaves lower_jaw.labels.json and lower_jaw.glb here.
set -euo pipefail
cd "$(dirname "$0")/.."
SCAN=${1:-examples/lower_jaw.ply}
PORT=${TOOTHSEG_DEMO_PORT:-8765}

python3 -m venv .venv
.venv/bin/pip install -q -e ".[server]"

DATA=$(mktemp -d)
.venv/bin/toothseg serve --port "$PORT" --data-dir "$DATA" --log-level warning &
SERVER=$!
trap 'kill $SERVER 2>/dev/null; wait $SERVER 2>/dev/null || true; rm -rf "$DATA"' EXIT

URL="http://127.0.0.1:$PORT"
for _ in $(seq 1 120); do
  curl -sf "$URL/readyz" >/dev/null 2>&1 && break
  sleep 0.5
done
curl -sf "$URL/readyz" >/dev/null || { echo "service did not become ready:"; curl -s "$URL/readyz"; exit 1; }

JOB=$(curl -sf -F "file=@$SCAN" "$URL/v1/jobs" | .venv/bin/python -c 'import json,sys; print(json.load(sys.stdin)["id"])')
echo "submitted $SCAN as job $JOB"
for _ in $(seq 1 600); do
  STATE=$(curl -sf "$URL/v1/jobs/$JOB" | .venv/bin/python -c 'import json,sys; print(json.load(sys.stdin)["state"])')
  case "$STATE" in succeeded|failed|canceled) break ;; esac
  sleep 0.2
done
if [ "$STATE" != succeeded ]; then
  echo "job $JOB ended $STATE:"; curl -s "$URL/v1/jobs/$JOB"; echo; exit 1
fi
curl -sf --compressed -o lower_jaw.labels.json "$URL/v1/jobs/$JOB/result?format=json"
curl -sf -o lower_jaw.glb "$URL/v1/jobs/$JOB/result?format=glb"
.venv/bin/python - <<'PY'
import json
doc = json.load(open("lower_jaw.labels.json"))
teeth = [t["fdi"] for t in doc["teeth"]]
print(f"{doc['jaw']} jaw, {len(teeth)} teeth {teeth}; {len(doc['labels'])} vertex labels, "
      f"{len(doc['face_labels'])} face labels; pipeline {doc['timings_ms']['total']:.0f} ms")
print("wrote lower_jaw.labels.json and lower_jaw.glb")
PY
