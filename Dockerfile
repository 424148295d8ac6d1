# One image for the API (`qshape serve`) and the workers (`qshape worker`); see docker-compose.yml.
# Build stage: wheels of the project and its dependencies.
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY qcore ./qcore
COPY worker ./worker
COPY service ./service
RUN pip install --no-cache-dir --upgrade pip \
 && pip wheel --no-cache-dir --wheel-dir /wheels ".[service]"

# Runtime stage: the wheels only, run as an unprivileged user.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    QSHAPE_DATA_DIR=/data \
    NUMBA_CACHE_DIR=/home/qshape/.cache/numba
# libgomp1: numba's OpenMP threading layer for the compiled kernels.  Debian's slim images do not
# install it, and numba's fallback, its workqueue layer, fitted SPLOCS on horse-gallop 1.24 times
# slower.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libgomp1 \
 && rm -rf /var/lib/apt/lists/*
RUN groupadd --system --gid 10001 qshape \
 && useradd --system --uid 10001 --gid qshape --create-home --home-dir /home/qshape qshape \
 && mkdir -p /data && chown qshape:qshape /data
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir /wheels/*.whl && rm -rf /wheels
USER qshape
WORKDIR /home/qshape
# the compiled kernels, built once here into NUMBA_CACHE_DIR so that no container compiles them
# (docker-compose.yml mounts a volume there, which Docker fills from this layer)
RUN qshape warmup
VOLUME ["/data"]
EXPOSE 8000
CMD ["qshape", "serve", "--host", "0.0.0.0", "--port", "8000"]
