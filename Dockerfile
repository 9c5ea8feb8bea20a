# urbanlight HTTP service on CPU.
#
# With a registry:   docker build -t urbanlight . && docker run -p 8000:8000 urbanlight
# Offline (no registry, no TLS inside builds): tests/docker/build_and_smoke.sh makes a Debian base image with
# debootstrap and a wheelhouse in .whl/ on the host, then builds with BASE_IMAGE=local/debian:bookworm-py.
# The base needs python3 >= 3.11 with venv (python:3.11-slim, or Debian bookworm + python3-venv).
# BuildKit (DOCKER_BUILDKIT=1) is needed for the optional-wheelhouse COPY below.
ARG BASE_IMAGE=python:3.11-slim

# ---- dependencies (from pyproject.toml) into a venv; this stage is cached until pyproject.toml or .whl/ change.
# From .whl/ in the build context if it holds wheels (offline), else from PyPI with torch from the CPU index (a plain
# `pip install torch` would pull the multi-GB CUDA build). The wheels never reach the final image.
FROM ${BASE_IMAGE} AS deps
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PYTHONDONTWRITEBYTECODE=1 PATH=/opt/venv/bin:$PATH
COPY pyproject.toml /build/
# (the wildcard may match nothing: then only pyproject.toml lands in /build/wheels/)
COPY pyproject.toml .whl* /build/wheels/
RUN python3 -m venv /opt/venv \
    && python -c "import tomllib; print('\n'.join(tomllib.load(open('/build/pyproject.toml', 'rb'))['project']['dependencies']))" > /build/requirements.txt \
    && if ls /build/wheels/*.whl >/dev/null 2>&1; then \
         pip install --no-index --find-links /build/wheels -r /build/requirements.txt; \
       else \
         pip install --index-url https://download.pytorch.org/whl/cpu "$(grep '^torch' /build/requirements.txt)" \
         && pip install -r /build/requirements.txt; \
       fi \
    && python -c "import torch; assert not torch.version.cuda, 'expected the CPU torch build'"

# ---- the service
FROM ${BASE_IMAGE}
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH \
    HOME=/home/urbanlight \
    URBANLIGHT_HOME=/home/urbanlight/.cache/urbanlight
COPY --from=deps /opt/venv /opt/venv

# Non-root user (written directly: minimal bases have no useradd).
RUN echo "urbanlight:x:10001:10001::/home/urbanlight:/usr/sbin/nologin" >> /etc/passwd \
    && echo "urbanlight:x:10001:" >> /etc/group \
    && mkdir -p /home/urbanlight/.cache && chown -R 10001:10001 /home/urbanlight

# The code and the shipped weights (model/weights/).
COPY model /app/model
COPY service /app/service
WORKDIR /app
ENV PYTHONPATH=/app
USER 10001:10001

EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status != 200)"]

# Settings: URBANLIGHT_* environment variables (service/settings.py), e.g. -e URBANLIGHT_WEIGHTS=/w/model.pt or
# -e URBANLIGHT_RANDOM_WEIGHTS=1 (random tiny model, for smoke tests before weights ship).
CMD ["python", "-m", "service", "--host", "0.0.0.0", "--port", "8000"]
