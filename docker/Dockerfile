# The serving image: onnxruntime + FastAPI + the embedded default model; no torch, runs as non-root.
#   docker build -f docker/Dockerfile -t stereo-rcnn .            (from the repository root)
#   docker run --rm -p 8000:8000 stereo-rcnn
# Without a reachable registry, build a Debian base first (docker/build_base.sh) and add
#   --build-arg BASE_IMAGE=stereo-rcnn-base:local
# Any Debian/Ubuntu-like image with python3 (>= 3.10, with venv) works as BASE_IMAGE. See docs/DOCKER.md.
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
# The build host's package index / CA settings (all optional; pip reads them from the environment).
# HTTP(S)_PROXY and NO_PROXY are Docker's predefined build args: pass them with --build-arg as well.
ARG PIP_INDEX_URL
ARG PIP_EXTRA_INDEX_URL
ARG PIP_TRUSTED_HOST
ARG PIP_CERT
ARG PIP_DEFAULT_TIMEOUT=100
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    PYTHONDONTWRITEBYTECODE=1
RUN python3 -m venv /opt/venv
WORKDIR /src
# Dependencies first, in their own layer: it is rebuilt only when pyproject.toml changes.
COPY pyproject.toml README.md ./
# the version's one source, read by pyproject.toml
COPY geometry/version.py geometry/version.py
RUN mkdir -p stereo_rcnn geometry model export service \
    && /opt/venv/bin/pip install --no-cache-dir ".[serve]"
# Then the project itself (with the packaged model and demo pair as package data).
COPY stereo_rcnn/ stereo_rcnn/
COPY geometry/ geometry/
COPY model/ model/
COPY export/ export/
COPY service/ service/
# pip and setuptools are not needed to serve; dropping them saves ~25 MB.
# The kernels are compiled from the installed package (-I: not from the sources in /src), whose path
# the cache is keyed on.
RUN /opt/venv/bin/pip install --no-cache-dir --no-deps --force-reinstall . \
    && /opt/venv/bin/python -c "import service, geometry, stereo_rcnn.cli" \
    && NUMBA_CACHE_DIR=/opt/numba-seed NUMBA_CPU_NAME=x86-64-v3 NUMBA_CPU_FEATURES='' \
        /opt/venv/bin/python -I -c "from geometry.pipeline.compiled import compile_all; compile_all()" \
    && /opt/venv/bin/pip uninstall --yes pip setuptools
# Lets tests (legacy builder) find and delete this stage's untagged image: docker image prune --filter
LABEL org.stereo-rcnn.stage=build

FROM ${BASE_IMAGE}
# A fixed numeric non-root uid/gid (10001): mounted model volumes must be readable to it, and
# runAsNonRoot-style checks need a number.
RUN groupadd --system --gid 10001 stereo \
    && useradd --system --uid 10001 --gid 10001 --no-create-home \
        --home-dir /nonexistent --shell /usr/sbin/nologin stereo
COPY --from=build /opt/venv /opt/venv
# the geometry's numba kernels compiled for any x86-64-v3 (AVX2, FMA) CPU: each server process copies
# them into its writable cache under /tmp (geometry/pipeline/compiled.py) instead of compiling them
COPY --from=build /opt/numba-seed /opt/numba-seed
COPY docker/healthcheck.py /opt/stereo-rcnn/healthcheck.py
# /models is the mount point for other models (STEREO_RCNN_MODEL=/models/NAME.onnx); it holds a link
# to the packaged default, so that an empty named volume mounted there (compose.yml) serves it too.
RUN mkdir /models \
    && ln -s "$(/opt/venv/bin/python3 -c 'import service.settings as s; print(s.default_model_path())')" \
        /models/default.onnx
# Settings come from STEREO_RCNN_* variables (service/settings.py): STEREO_RCNN_MODEL (default: the
# model inside the package), STEREO_RCNN_PORT, STEREO_RCNN_THREADS, STEREO_RCNN_WORKERS, ...
# One thread per OpenMP/BLAS pool and OpenCV (STEREO_RCNN_OPENCV_THREADS): onnxruntime's own pool
# (STEREO_RCNN_THREADS) is the one that should use the cores. Two glibc malloc arenas: freed
# request memory goes back to the system instead of staying in one arena per thread.
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    OMP_NUM_THREADS=1 \
    OPENBLAS_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    MALLOC_ARENA_MAX=2 \
    STEREO_RCNN_OPENCV_THREADS=1 \
    NUMBA_CPU_NAME=x86-64-v3 \
    NUMBA_CPU_FEATURES="" \
    STEREO_RCNN_NUMBA_SEED=/opt/numba-seed \
    STEREO_RCNN_PORT=8000
WORKDIR /opt/stereo-rcnn
USER 10001:10001
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python3", "/opt/stereo-rcnn/healthcheck.py"]
CMD ["stereo-rcnn", "serve", "--host", "0.0.0.0"]
