# One image for every nullguard service:
#   docker run --rm nullguard sim serve | detect | serve | listen | version ...
# (ENTRYPOINT is the `nullguard` CLI; compose.yaml runs the three services against a router.)
# Python 3.11 because pybullet 3.2.7 ships wheels only up to CPython 3.11 (DESIGN.md §2).
# Nothing is fetched from a container registry but the FROM image (no `# syntax=` frontend):
# scripts/docker-test.sh builds it with the legacy builder and a local base (docs/docker.md).
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# --- build: a venv with nullguard and its dependencies (compilers only here, in case a
# dependency has no wheel for the target platform and builds from source) ------------------
FROM ${PYTHON_IMAGE} AS build
# how the build reaches PyPI, when not directly (scripts/docker-test.sh passes the host's);
# build-stage only: the runtime image's history does not show them
ARG PIP_INDEX_URL PIP_EXTRA_INDEX_URL PIP_DEFAULT_TIMEOUT
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1
RUN apt-get update \
 && apt-get install -y --no-install-recommends build-essential \
 && rm -rf /var/lib/apt/lists/*
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
# the dependencies first, from pyproject.toml alone: a change of the code reuses this layer
COPY pyproject.toml ./
RUN pip install --upgrade pip setuptools wheel \
 && python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" > /tmp/requirements.txt \
 && pip install -r /tmp/requirements.txt
COPY README.md ./
COPY detector ./detector
COPY sim ./sim
COPY server ./server
COPY evaluation ./evaluation
COPY bench ./bench
COPY bridge ./bridge
RUN pip install --no-deps . && pip check
# The dashboard serves the page from `web/` next to the installed `server` package
# (server/app.py: WEB_DIR = <server>/../web), which a wheel does not contain: put it there.
COPY web /opt/venv/lib/python3.11/site-packages/web
# What no service needs at run time (measured in docs/docker.md): Pinocchio's C++ headers,
# static libraries and CMake files (cmeel), the debug info of large modules (pybullet's is
# 134 MB with it, 8 MB without; not in auditwheel's *.libs: patchelf'd files break on
# strip), the copies that wheels hold instead of symlinks (libX.so = libX.so.N), test
# suites, pip / setuptools / wheel, pybullet's gym examples, and trimesh's optional
# accelerators (ray tracing, booleans, convex decomposition, R-trees) that a URDF load skips.
RUN pip uninstall -y -q embreex manifold3d vhacdx rtree \
 && cd /opt/venv/lib/python3.11/site-packages \
 && rm -rf cmeel.prefix/include cmeel.prefix/lib/cmake cmeel.prefix/lib/pkgconfig \
           cmeel.prefix/share/doc pybullet_envs pybullet_examples \
 && find . \( -name '*.a' -o -name '*.la' \) -type f -delete \
 && find . -depth -type d -name tests -exec rm -rf {} + \
 && find . -type f -name '*.so' -size +4M ! -path '*.libs/*' | while read -r f; do \
      if readelf -S "$f" | grep -q '\.debug_info'; then strip --strip-debug "$f"; fi; \
    done \
 && find . -type f -name 'lib*.so*' | while read -r f; do \
      for g in "$f".*; do \
        if [ -f "$g" ] && [ ! -L "$g" ] && cmp -s "$f" "$g"; then \
          ln -sf "$(basename "$g")" "$f"; break; fi; \
      done; \
    done \
 && pip uninstall -y -q pip setuptools wheel

# --- runtime ---------------------------------------------------------------------------------
FROM ${PYTHON_IMAGE}
LABEL org.opencontainers.image.title="nullguard" \
      org.opencontainers.image.description="Body-collision detection for torque-sensing arms: sim, detector and dashboard services over Zenoh"
# the shared libraries that the wheels link but do not bundle (tests/test_docker.py runs ldd
# on every compiled module): libgomp for Pinocchio (OpenMP) and numba's OpenMP threading
# layer, libtbb for numba's TBB layer
RUN apt-get update \
 && apt-get install -y --no-install-recommends libgomp1 libtbb12 \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --create-home --uid 10001 --user-group --shell /usr/sbin/nologin nullguard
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
