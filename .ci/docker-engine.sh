# Sourced by .ci/run (bash): a Docker engine for the image test (tests/deploy/test_docker_sim.py),
# and what its build needs, on a fresh Debian machine where none answers. It never fails the run:
# a step that fails says so, and the image test then skips with its own reason.
#
# - no engine answers, root with apt: Debian's docker.io (Engine 20.10) and docker-compose (v1.29),
#   dockerd started in the background (log: $CABBAGE_CI_TMP/dockerd.log);
# - python:3.11-slim neither here nor pullable (no Docker Hub): a bookworm base made with
#   debootstrap from Debian's mirror, with Debian's Python 3.11 and this machine's own CA
#   certificates (/usr/local/share/ca-certificates: a site's egress proxy);
# - PyTorch's CPU index out of reach: torch 2.13.0 and what it needs, as this machine's pip finds
#   them, behind a PEP 503 index served on the engine's bridge address.
# The build arguments go to the test through CABBAGE_DOCKER_BUILD_ARGS (tests/deploy/conftest.py).
# CABBAGE_CI_DOCKER=0 skips all of it.

_ci_docker() {
  local tmp="$CABBAGE_CI_TMP" args=""
  if ! docker info >/dev/null 2>&1; then
    if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1; then
      echo "ci: no Docker engine answers and none can be installed here (not root, or no apt): the image test skips"
      return 0
    fi
    if ! command -v dockerd >/dev/null 2>&1; then
      echo "ci: installing Debian's docker.io and docker-compose for the image test"
      (apt-get install -y -q --no-install-recommends docker.io docker-compose iptables >"$tmp/apt-docker.log" 2>&1 \
        || { apt-get update -q >>"$tmp/apt-docker.log" 2>&1 \
             && apt-get install -y -q --no-install-recommends docker.io docker-compose iptables >>"$tmp/apt-docker.log" 2>&1; }) \
        || { echo "ci: docker.io did not install ($tmp/apt-docker.log): the image test skips"; return 0; }
    fi
    nohup dockerd >"$tmp/dockerd.log" 2>&1 &
    local i
    for i in $(seq 60); do docker info >/dev/null 2>&1 && break; sleep 0.5; done
    docker info >/dev/null 2>&1 || { echo "ci: dockerd did not answer in 30 s ($tmp/dockerd.log): the image test skips"; return 0; }
    echo "ci: started dockerd $(docker version --format '{{.Server.Version}}' 2>/dev/null)"
  fi
  local bridge
  bridge=$(docker network inspect bridge --format '{{(index .IPAM.Config 0).Gateway}}' 2>/dev/null) || true
  bridge=${bridge:-172.17.0.1}

  if ! docker image inspect python:3.11-slim >/dev/null 2>&1 && ! timeout 60 docker pull -q python:3.11-slim >/dev/null 2>&1; then
    local base=cabbage-ci/debian-python:3.11
    if ! docker image inspect "$base" >/dev/null 2>&1; then
      echo "ci: python:3.11-slim is not pullable here: making $base with debootstrap"
      command -v debootstrap >/dev/null 2>&1 || apt-get install -y -q debootstrap >"$tmp/apt-debootstrap.log" 2>&1 \
        || { echo "ci: debootstrap did not install: the image test skips"; return 0; }
      local root="$tmp/rootfs"
      debootstrap --variant=minbase --include=python3,python3-pip,python-is-python3,ca-certificates \
          bookworm "$root" http://deb.debian.org/debian >"$tmp/debootstrap.log" 2>&1 \
        || { echo "ci: debootstrap failed ($tmp/debootstrap.log): the image test skips"; return 0; }
      cp -r /usr/local/share/ca-certificates/. "$root/usr/local/share/ca-certificates/" 2>/dev/null || true
      chroot "$root" update-ca-certificates >/dev/null 2>&1 || true
      rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
      tar -C "$root" -c . | docker import -c 'CMD ["python3"]' - "$base" >/dev/null \
        || { echo "ci: docker import of the base failed: the image test skips"; return 0; }
      rm -rf "$root"
    fi
    args="BASE_IMAGE=$base PIP_BREAK_SYSTEM_PACKAGES=1"
  fi

  if ! curl -sf --max-time 10 -o /dev/null https://download.pytorch.org/whl/cpu/torch/; then
    local idx="$tmp/torch-index" port
    port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("", 0)); print(s.getsockname()[1])')
    mkdir -p "$idx/dl"
    python3 -m pip download -q torch==2.13.0 -d "$idx/dl" >"$tmp/torch-download.log" 2>&1 \
      || { echo "ci: torch 2.13.0 not found for a local index ($tmp/torch-download.log): the image test skips"; return 0; }
    python3 - "$idx" <<'PY'
import re, sys, pathlib, urllib.parse
idx = pathlib.Path(sys.argv[1])
simple = idx / "simple"
for f in (idx / "dl").iterdir():  # PEP 503: one folder per normalised project name
    name = re.sub(r"[-_.]+", "-", re.split(r"-\d", f.name, maxsplit=1)[0]).lower()
    (simple / name).mkdir(parents=True, exist_ok=True)
    f.rename(simple / name / f.name)
for d in [d for d in simple.iterdir() if d.is_dir()]:
    links = "".join(f'<a href="{urllib.parse.quote(p.name)}">{p.name}</a>\n' for p in d.iterdir() if p.suffix == ".whl")
    (d / "index.html").write_text(f"<html><body>\n{links}</body></html>\n")
PY
    [ -e "$idx/simple/torch/index.html" ] || { echo "ci: no local torch index was written: the image test skips"; return 0; }
    nohup python3 -m http.server "$port" --bind 0.0.0.0 --directory "$idx" >"$tmp/torch-index.log" 2>&1 &
    CABBAGE_CI_INDEX_PID=$!
    sleep 1
    curl -sf --max-time 5 -o /dev/null "http://$bridge:$port/simple/torch/" \
      || { echo "ci: the local torch index does not answer at $bridge:$port: the image test skips"; return 0; }
    args="$args TORCH_INDEX=http://$bridge:$port/simple PIP_TRUSTED_HOST=$bridge"
    echo "ci: PyTorch's index is out of reach: torch 2.13.0 served from a local index at $bridge:$port"
  fi
  export CABBAGE_DOCKER_BUILD_ARGS="${args# }"
  echo "ci: Docker engine ready for the image test${args:+ (build arguments: $CABBAGE_DOCKER_BUILD_ARGS)}"
}

if [ "${CABBAGE_CI_DOCKER:-1}" != 0 ]; then
  CABBAGE_CI_TMP=$(mktemp -d /tmp/cabbage-ci.XXXXXX)
  # called in a list: `set -e` of the caller does not apply inside, a failed step is only news
  _ci_docker || echo "ci: setting up a Docker engine failed: the image test skips"
fi
