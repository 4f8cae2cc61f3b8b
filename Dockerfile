# OriNet orientation service: runtime only (no torch), served by uvicorn through `orinet serve`.
#
#   docker build -t orinet .                                   # python:3.11-slim-bookworm
#   docker build --network host --build-arg BASE_IMAGE=local/python-base:bookworm -t orinet .
#   docker run --rm -p 8000:8000 orinet                        # or: --network host -e PORT=8123
#
# Settings come from ORINET_* variables (service/api/settings.py), e.g. -e ORINET_API_TOKEN=...;
# HOST (default 0.0.0.0) and PORT (default 8000) pick the listening socket.
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH \
    MPLCONFIGDIR=/tmp/matplotlib \
    NUMBA_CACHE_DIR=/opt/numba-cache

RUN python3 -m venv /opt/venv
WORKDIR /app

# 1) Runtime dependencies only, from pyproject.toml pinned by constraints.txt. This layer is rebuilt
#    only when those two files change: a stub package stands in for the code while pip resolves.
COPY pyproject.toml constraints.txt ./
RUN mkdir -p service && touch service/__init__.py README.md \
 && pip install -c constraints.txt . \
 && pip uninstall -y orinet-service \
 && rm -rf service README.md build ./*.egg-info

# 2) The code and the models (see .dockerignore for what stays out), installed in place so that
#    models/ and service/core/tuned_gains.json resolve next to the code.
COPY . .
RUN test -f README.md || touch README.md \
 && pip install --no-deps -e . \
 && python -c "import service.api.app" \
 && python -c "from service.core import imu_check, tilt_kernel; tilt_kernel.warm(); imu_check.warm()" \
 && useradd --system --uid 10001 --home-dir /app --shell /usr/sbin/nologin orinet \
 && mkdir -p /var/lib/orinet && chown orinet /var/lib/orinet \
 && chown -R orinet /opt/numba-cache
# sins-tilt's loop and the other-IMU check's tracker were compiled above (tilt_kernel.warm, imu_check.warm)
# into NUMBA_CACHE_DIR: a container loads them in well under a second instead of compiling them on every
# start (numba needs the folder writable).
# sessions and jobs survive a restart of the container when this folder is a volume (-v orinet:/var/lib/orinet)
ENV ORINET_STATE_PATH=/var/lib/orinet/state.sqlite

USER orinet
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
  CMD python -c "import os, urllib.request as u; r = u.Request('http://127.0.0.1:%s/health' % os.environ.get('PORT', '8000')); t = os.environ.get('ORINET_API_TOKEN'); t and r.add_header('Authorization', 'Bearer ' + t); u.urlopen(r, timeout=4)"
CMD ["sh", "-c", "exec orinet serve --host \"${HOST:-0.0.0.0}\" --port \"${PORT:-8000}\""]
