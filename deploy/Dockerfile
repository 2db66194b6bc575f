# One image for every service of the robot stack and for the farm server.
#
#   docker build -f deploy/Dockerfile -t cabbage-perception .     (from the repository root)
#
# torch is installed first, from the CPU wheel index, in its own layer: it is by far the largest
# dependency and changes least, so edits to the project rebuild only the last layers. The GPU
# detector (compose profile gpu) has an image of its own, cabbage-perception:gpu, with a CUDA torch
# (TORCH_VARIANT=cuda and an index whose torch is a CUDA build: PyPI's own, by default):
#   docker build -f deploy/Dockerfile --build-arg TORCH_VARIANT=cuda --build-arg TORCH_INDEX=https://pypi.org/simple -t cabbage-perception:gpu .
# The build fails if the torch it got is not the variant asked for.
# BASE_IMAGE: a Debian-based image with CPython 3.11, `python` and `pip` on PATH and apt (a site
# with its own registry mirror names its copy of python:3.11-slim here).
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG TORCH_VARIANT=cpu
# A site's own package mirror and base (pip reads these from each RUN step's environment; unset, it
# uses PyPI): PIP_INDEX_URL=http://pypi.farm.local/simple, PIP_TRUSTED_HOST=pypi.farm.local for one
# on plain http (TORCH_INDEX too), PIP_BREAK_SYSTEM_PACKAGES=1 for a BASE_IMAGE whose Python is the
# distribution's own (Debian's refuses pip installs into it otherwise).
ARG PIP_INDEX_URL
ARG PIP_TRUSTED_HOST
ARG PIP_BREAK_SYSTEM_PACKAGES

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# OpenCV's headless wheel still links glib; openssl is what deploy/make-certs.sh needs.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libglib2.0-0 openssl \
 && rm -rf /var/lib/apt/lists/*

RUN case "${TORCH_VARIANT}" in cpu|cuda) ;; *) echo "TORCH_VARIANT=${TORCH_VARIANT}: cpu or cuda" >&2; exit 2;; esac \
 && pip install --index-url "${TORCH_INDEX}" "torch==${TORCH_VERSION}" \
 && python -c "import sys, torch; cuda = torch.version.cuda; want = '${TORCH_VARIANT}'; \
ok = (cuda is None) == (want == 'cpu'); \
print('torch', torch.__version__, 'CUDA', cuda or 'none'); \
sys.exit(0 if ok else 'torch from ${TORCH_INDEX} is ' + ('a CUDA' if cuda else 'a CPU-only') + ' build, but TORCH_VARIANT=' + want)"

WORKDIR /app

# Dependencies before the code: this layer is rebuilt only when pyproject.toml or the constraints
# change. deploy/constraints.txt holds each of them to the version the tests passed with
# (`install_deps.py --freeze` writes it); --build-arg CONSTRAINTS= takes the newest that fit instead.
ARG CONSTRAINTS=deploy/constraints.txt
COPY pyproject.toml ./
COPY deploy/install_deps.py deploy/constraints.txt deploy/
RUN python deploy/install_deps.py ${CONSTRAINTS:+--constraints "$CONSTRAINTS"}

COPY shared/ shared/
COPY services/ services/
COPY deploy/ deploy/
COPY docker-compose.yml README.md ./
RUN pip install --no-deps . \
 && python -c "import shared.cli, zenoh, torch, cv2, threadpoolctl, onnxruntime; print('torch', torch.__version__)"

# Compose gives each service its command; the image alone shows what there is.
CMD ["cabbage", "--help"]
