#!/usr/bin/env bash
# Build the service's Docker image offline on this machine and smoke-test it; prints what it measured.
#
#   bash tests/docker/build_and_smoke.sh          (as root: installs docker.io + debootstrap if missing)
#
# For machines without an image registry. Steps: Debian's dockerd started by hand (nothing starts it; stopped at the
# end by its pid, if this script started it); a base image from `debootstrap --variant=minbase` + `docker import`
# (no `FROM python:3.11-slim` without a registry); a wheelhouse in .whl/ downloaded on the host (where pip inside a
# build cannot verify TLS, and no host CA is baked into the image); then `DOCKER_BUILDKIT=1 /usr/bin/docker build`
# (Debian's 20.10 CLI has BuildKit built in; a CLI without buildx falls back to the legacy builder), `docker run
# -p 127.0.0.1:PORT:8000`, /healthz, one /v1/estimate, one /v1/render, a refused upload, the container's uid and
# its HEALTHCHECK. Exit status 0 = every check passed.
# Env: WORK (scratch dir, default /tmp/urbanlight-docker), PORT (default 18000), MIRROR (Debian mirror for
# debootstrap, default: the host's apt mirror), TAG (default urbanlight:smoke), KEEP=1 keeps the container.
set -euo pipefail
cd "$(dirname "$0")/../.."
ROOT=$(pwd)
WORK=${WORK:-/tmp/urbanlight-docker}
PORT=${PORT:-18000}
TAG=${TAG:-urbanlight:smoke}
BASE=local/debian:bookworm-py
DOCKER=/usr/bin/docker
mkdir -p "$WORK"
t_script=$(date +%s)
log() { echo "[build_and_smoke] $*"; }

# 1. dockerd + debootstrap from Debian
if [ ! -x "$DOCKER" ] || ! command -v dockerd >/dev/null || ! command -v debootstrap >/dev/null; then
  log "installing docker.io and debootstrap"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends docker.io debootstrap >/dev/null
fi

DOCKERD_PID=""
CID=""
cleanup() {
  if [ -n "$CID" ] && [ "${KEEP:-0}" != 1 ]; then "$DOCKER" rm -f "$CID" >/dev/null 2>&1 || true; fi
  if [ -n "$DOCKERD_PID" ]; then kill "$DOCKERD_PID" 2>/dev/null || true; wait "$DOCKERD_PID" 2>/dev/null || true; fi
}
trap cleanup EXIT

if ! "$DOCKER" info >/dev/null 2>&1; then
  log "starting dockerd (data root $WORK/docker, log $WORK/dockerd.log)"
  dockerd --data-root "$WORK/docker" >"$WORK/dockerd.log" 2>&1 &
  DOCKERD_PID=$!
  for _ in $(seq 60); do "$DOCKER" info >/dev/null 2>&1 && break; sleep 1; done
  "$DOCKER" info >/dev/null 2>&1 || { log "dockerd did not start:"; tail -20 "$WORK/dockerd.log"; exit 1; }
fi

# 2. base image: Debian bookworm minbase + python3 (3.11) + venv
if ! "$DOCKER" image inspect "$BASE" >/dev/null 2>&1; then
  MIRROR=${MIRROR:-http://deb.debian.org/debian}
  log "debootstrap bookworm from $MIRROR"
  t0=$(date +%s)
  rm -rf "$WORK/rootfs"
  debootstrap --variant=minbase --include=ca-certificates,python3,python3-venv bookworm "$WORK/rootfs" "$MIRROR" \
    >"$WORK/debootstrap.log" 2>&1 || { tail -20 "$WORK/debootstrap.log"; exit 1; }
  rm -rf "$WORK/rootfs/var/cache/apt/archives/"*.deb "$WORK/rootfs/var/lib/apt/lists/"*
  tar -C "$WORK/rootfs" -c . | "$DOCKER" import - "$BASE" >/dev/null
  log "base image in $(( $(date +%s) - t0 )) s"
fi

# 3. wheelhouse on the host (.whl/, git-ignored): every dependency of pyproject.toml as a cp311 manylinux wheel
PY=${PYTHON:-$ROOT/.venv/bin/python}
"$PY" -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" \
  >"$WORK/requirements.txt"
log "wheelhouse .whl/"
t0=$(date +%s)
"$PY" -m pip download -q --only-binary=:all: -d .whl -r "$WORK/requirements.txt"
log "wheelhouse ready in $(( $(date +%s) - t0 )) s ($(du -sh .whl | cut -f1))"

# 4. build
log "building $TAG"
t0=$(date +%s)
DOCKER_BUILDKIT=1 "$DOCKER" build -q --build-arg BASE_IMAGE="$BASE" -t "$TAG" . >"$WORK/build.log" 2>&1 \
  || { tail -40 "$WORK/build.log"; exit 1; }
t_build=$(( $(date +%s) - t0 ))
size=$("$DOCKER" image inspect --format '{{.Size}}' "$TAG")

# 5. run: the shipped weights if present, else a random tiny model
ENVS=()
if ! ls model/weights/*.pt >/dev/null 2>&1; then ENVS=(-e URBANLIGHT_RANDOM_WEIGHTS=1); log "no shipped weights: random tiny model"; fi
t0=$("$PY" -c "import time; print(time.time())")
CID=$("$DOCKER" run -d -p "127.0.0.1:$PORT:8000" "${ENVS[@]}" "$TAG")
"$PY" - "$PORT" "$t0" "$CID" <<'PYEOF'
import io, json, subprocess, sys, time, urllib.request
import numpy as np
from PIL import Image

port, t0, cid = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
base = f"http://127.0.0.1:{port}"
for _ in range(240):
    try:
        if urllib.request.urlopen(base + "/healthz", timeout=2).status == 200:
            break
    except Exception:
        time.sleep(0.25)
else:
    print(subprocess.run(["/usr/bin/docker", "logs", cid], capture_output=True, text=True).stderr[-3000:])
    sys.exit("service did not become healthy")
start_s = time.time() - t0

buf = io.BytesIO()
rng = np.random.default_rng(0)
Image.fromarray((rng.random((480, 640, 3)) * 255).astype(np.uint8)).save(buf, format="JPEG")
img = buf.getvalue()

def multipart(fields, file):
    b = "----urbanlightsmoke"
    out = []
    for k, v in fields.items():
        out.append(f'--{b}\r\nContent-Disposition: form-data; name="{k}"\r\n\r\n{v}\r\n'.encode())
    out.append(f'--{b}\r\nContent-Disposition: form-data; name="image"; filename="a.jpg"\r\n'
               f'Content-Type: image/jpeg\r\n\r\n'.encode() + file + b"\r\n")
    out.append(f"--{b}--\r\n".encode())
    return b"".join(out), f"multipart/form-data; boundary={b}"

def post(path, data, ctype):
    req = urllib.request.Request(base + path, data=data, headers={"Content-Type": ctype}, method="POST")
    t = time.time()
    with urllib.request.urlopen(req, timeout=120) as r:
        body = r.read()
        return r.status, json.loads(body), (time.time() - t) * 1e3

data, ctype = multipart({"pixels": "[[100, 300], [500, 400]]", "outputs": "global,local,sh,panoramas"}, img)
st, first, cold_ms = post("/v1/estimate", data, ctype)
assert st == 200 and len(first["pixels"]) == 2, first
warm = [post("/v1/estimate", data, ctype)[2] for _ in range(5)]  # same image: the feature cache hits
g = first["global"]
st, rend, render_ms = post("/v1/render", json.dumps({"sky_code": g["sky_code"], "sun_code": g["sun_code"],
                           "sun": {"azimuth_deg": 45, "elevation_deg": 30}}).encode(), "application/json")
assert st == 200 and rend["sky_dome_exr"], rend
bad, ctype_bad = multipart({"pixels": "[]"}, b"this is not an image")
try:
    post("/v1/estimate", bad, ctype_bad)
    sys.exit("a non-image upload was accepted")
except urllib.error.HTTPError as e:
    assert e.code == 422 and b"not a recognised image" in e.read(), e.code
uid = subprocess.run(["/usr/bin/docker", "exec", cid, "id", "-u"], capture_output=True, text=True).stdout.strip()
assert uid == "10001", uid
print(json.dumps({"start_to_healthy_s": round(start_s, 2), "estimate_cold_ms": round(cold_ms, 1),
                  "estimate_cached_ms_median": round(sorted(warm)[2], 1), "render_ms": round(render_ms, 1),
                  "model": first["model"], "container_uid": uid}, indent=1))
PYEOF

# 6. the HEALTHCHECK itself
for _ in $(seq 40); do
  hs=$("$DOCKER" inspect --format '{{.State.Health.Status}}' "$CID")
  [ "$hs" = healthy ] && break; sleep 2
done
log "docker health status: $hs"
log "image $TAG: $(( size / 1000000 )) MB, built in ${t_build} s; whole script $(( $(date +%s) - t_script )) s"
[ "$hs" = healthy ]
