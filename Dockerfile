# syntax=docker/dockerfile:1
# One image for every nullguard service:
#   docker run --rm nullguard sim serve | detect | serve | listen | version ...
# (ENTRYPOINT is the `nullguard` CLI; compose.yaml runs the three services against a router.)
# Python 3.11 because pybullet 3.2.7 ships wheels only up to CPython 3.11 (DESIGN.md §2).
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# --- build: a venv with nullguard and its dependencies (compilers only here, in case a
# dependency has no wheel for the target platform and builds from source) ------------------
FROM ${PYTHON_IMAGE} AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1
RUN apt-get update \
 && apt-get install -y --no-install-recommends build-essential \
 && rm -rf /var/lib/apt/lists/*
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
COPY pyproject.toml README.md ./
COPY detector ./detector
COPY sim ./sim
COPY server ./server
COPY evaluation ./evaluation
COPY bench ./bench
COPY bridge ./bridge
RUN pip install --upgrade pip setuptools wheel && pip install .
# The dashboard serves the page from `web/` next to the installed `server` package
# (server/app.py: WEB_DIR = <server>/../web), which a wheel does not contain: put it there.
COPY web /opt/venv/lib/python3.11/site-packages/web

# --- runtime ---------------------------------------------------------------------------------
FROM ${PYTHON_IMAGE}
LABEL org.opencontainers.image.title="nullguard" \
      org.opencontainers.image.description="Body-collision detection for torque-sensing arms: sim, detector and dashboard services over Zenoh"
RUN useradd --create-home --uid 10001 --user-group --shell /usr/sbin/nologin nullguard
COPY --from=build /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    NUMBA_CACHE_DIR=/home/nullguard/.cache/numba \
    MPLCONFIGDIR=/home/nullguard/.cache/matplotlib
USER nullguard
WORKDIR /home/nullguard
# Fail the build if the page is not where the server looks for it, and compile the detector's
# numba kernels once (cached in NUMBA_CACHE_DIR) so that a container starts without the JIT.
RUN nullguard version \
 && python -c "from server.app import WEB_DIR; assert (WEB_DIR / 'index.html').is_file(), WEB_DIR" \
 && python -c "from detector import RobotModel, compile_kernels; [compile_kernels(RobotModel.preset(r)) for r in ('iiwa', 'panda')]"
# 8000: dashboard HTTP (REST, /ws, page); 8081: the 3D view (Viser). Zenoh: client of a router.
EXPOSE 8000 8081
# The same check for every service: the installation imports and runs. compose.yaml adds an
# HTTP check (GET /api/health) for the dashboard.
HEALTHCHECK --interval=30s --timeout=10s --start-period=20s --retries=3 \
  CMD ["nullguard", "version"]
ENTRYPOINT ["nullguard"]
CMD ["--help"]
