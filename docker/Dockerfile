# COMBOU, CPU image: the `combou` CLI, and the servers the compose file runs from it (MLflow, Prefect,
# Dask scheduler and workers), so every service speaks the same library versions.
#   docker build -f docker/Dockerfile -t combou:cpu .        (from the repository root)
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    # One BLAS/OpenMP thread per process: a worker runs one stage at a time, one container per core.
    OMP_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    OPENBLAS_NUM_THREADS=1 \
    MPLBACKEND=Agg \
    GIT_PYTHON_REFRESH=quiet \
    COMBOU_HOME=/data/combou \
    PREFECT_HOME=/data/prefect \
    PREFECT_SERVER_ANALYTICS_ENABLED=false \
    MUJOCO_GL=egl

# Offscreen MuJoCo rendering (`combou render`, the render stage): EGL with Mesa's software rasterizer
# (llvmpipe), no display or GPU needed. libegl1 is the package `combou render` names when EGL is missing.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libopengl0 libgl1-mesa-dri \
    && rm -rf /var/lib/apt/lists/*

# The CPU build of torch 2.13.0 first: the project's `torch>=2.13,<2.14` would otherwise pull the
# multi-GB CUDA build from PyPI.
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
RUN pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX}"

WORKDIR /app
COPY pyproject.toml README.md ./
COPY combou_core ./combou_core
COPY pipeline ./pipeline
COPY flows ./flows
# [dask]: prefect-dask and distributed; psycopg2 for MLflow's PostgreSQL backend (Prefect's asyncpg
# comes with prefect).
RUN pip install -e ".[dask]" "psycopg2-binary>=2.9"

# A non-root user owning the data directories (named volumes mounted there inherit the ownership).
RUN useradd --create-home --uid 1000 combou \
    && mkdir -p /data/combou /data/prefect /data/mlartifacts \
    && chown -R combou:combou /data /app
USER combou
WORKDIR /data/combou

ENTRYPOINT ["combou"]
CMD ["--help"]
