# syntax=docker/dockerfile:1
# Faisceau: API (`python -m service`) and workers (`python -m worker`) from one image.
#   docker build -t faisceau .                         # CHOLMOD + numpy backends
#   docker build -t faisceau --build-arg EXTRAS=opencl .   # plus pyopencl + PoCL CPU device
# The image installs the project with its `server` extra (solver, API, workers); EXTRAS
# adds more extras, comma-separated.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# --- build: compile scikit-sparse against Debian 12's SuiteSparse 5.12, wheel everything ---
FROM ${PYTHON_IMAGE} AS builder
ARG EXTRAS=""
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential libsuitesparse-dev \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml README.md ./
COPY solver ./solver
COPY worker ./worker
COPY service ./service
COPY client ./client
RUN pip wheel --wheel-dir /wheels ".[server${EXTRAS:+,$EXTRAS}]"

# --- runtime: only the shared libraries CHOLMOD needs, no compiler, non-root user ---
FROM ${PYTHON_IMAGE}
ARG EXTRAS=""
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    FAISCEAU_HOST=0.0.0.0 \
    FAISCEAU_PORT=8000 \
    NUMBA_CACHE_DIR=/opt/faisceau/numba-cache
# Debian's PoCL: an OpenCL CPU device whose LLVM knows newer CPUs than the wheel's PoCL.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libcholmod3 libopenblas0-pthread \
    && case "$EXTRAS" in *opencl*) \
         apt-get install -y --no-install-recommends pocl-opencl-icd;; esac \
    && rm -rf /var/lib/apt/lists/*
RUN --mount=type=bind,from=builder,source=/wheels,target=/wheels \
    pip install --no-index --find-links=/wheels "faisceau[server${EXTRAS:+,$EXTRAS}]"
# The CPU kernels compiled into the image, ahead of time for this CPU (with a C compiler
# removed again) and into numba's cache for others: containers start without compiling
# (where the host's CPU differs from the build's, numba recompiles by itself).
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && FAISCEAU_KERNELS=jit python -m solver kernels \
    && apt-get purge -y gcc libc6-dev && apt-get autoremove -y \
    && rm -rf /var/lib/apt/lists/* \
    && chmod -R a+rwX /opt/faisceau/numba-cache
RUN groupadd --gid 10001 faisceau \
    && useradd --create-home --uid 10001 --gid 10001 --shell /usr/sbin/nologin faisceau
USER 10001:10001
WORKDIR /home/faisceau
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('FAISCEAU_PORT', '8000') + '/v1/health', timeout=4)"]
CMD ["python", "-m", "service"]
