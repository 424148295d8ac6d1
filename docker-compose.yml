# qshape as a service: the API, any number of workers, Redis as the broker, PostgreSQL for the
# records, one volume that the API and every worker share for datasets and artifacts, and one for
# the compiled kernels' cache.
#
#   docker compose build
#   docker compose run --rm api qshape keys create --tenant me   # prints the API key once
#   docker compose up -d --scale worker=4
#   WORKER_THREADS=2 docker compose up -d --scale worker=2      # a 4-core host: threads = cores / workers
#
# The API refuses to listen beyond loopback until a key exists. Set QSHAPE_DB_PASSWORD to
# something other than the default before exposing the database.

x-qshape-env: &qshape-env
  QSHAPE_DATA_DIR: /data
  QSHAPE_BROKER_URL: redis://redis:6379/0
  QSHAPE_DATABASE_URL: postgresql+psycopg2://qshape:${QSHAPE_DB_PASSWORD:-qshape}@postgres:5432/qshape
  QSHAPE_LOG_FORMAT: json
  QSHAPE_LEASE_SECONDS: "30"
  QSHAPE_VISIBILITY_TIMEOUT: "60"

# The threads of one worker's fits (qcore/threads.py reads QSHAPE_FIT_THREADS; the others stop
# OpenBLAS, MKL, OpenMP and numba from starting one thread per core in every worker process, which
# several workers on one host would oversubscribe).  Size them as cores / (workers x --concurrency),
# at least 1: the default 1 suits any number of workers; a host of 8 cores that runs 2 workers
# may set WORKER_THREADS=4.
x-thread-env: &thread-env
  QSHAPE_FIT_THREADS: ${WORKER_THREADS:-1}
  OMP_NUM_THREADS: ${WORKER_THREADS:-1}
  OPENBLAS_NUM_THREADS: ${WORKER_THREADS:-1}
  MKL_NUM_THREADS: ${WORKER_THREADS:-1}
  NUMBA_NUM_THREADS: ${WORKER_THREADS:-1}

x-qshape-depends: &qshape-depends
  redis:
    condition: service_healthy
  postgres:
    condition: service_healthy

services:
  api:
    build: .
    image: qshape:latest
    command: ["qshape", "serve", "--host", "0.0.0.0", "--port", "8000"]
    environment: *qshape-env
    ports:
      - "8000:8000"
    volumes:
      - artifacts:/data
      - kernels:/home/qshape/.cache/numba
    depends_on: *qshape-depends
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 3
    restart: unless-stopped

  worker:
    build: .
    image: qshape:latest
    command: ["qshape", "worker", "--concurrency", "1"]
    environment:
      <<: [*qshape-env, *thread-env]
    volumes:
      - artifacts:/data
      - kernels:/home/qshape/.cache/numba
    depends_on: *qshape-depends
    # healthy while this container's worker answers a remote-control ping over the broker (its
    # consumer is connected and its event loop turns); it answers once the kernels are loaded
    # (start_period: a host whose CPU the image's build did not match compiles them first)
    healthcheck:
      test: ["CMD-SHELL", "celery -A worker.celery_app inspect ping --timeout 5 --destination qshape-1@$$HOSTNAME"]
      interval: 30s
      timeout: 15s
      retries: 3
      start_period: 5m
    deploy:
      replicas: 2
    stop_grace_period: 2m
    restart: unless-stopped

  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redisdata:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  postgres:
    image: postgres:16-alpine
    environment:
      POSTGRES_USER: qshape
      POSTGRES_PASSWORD: ${QSHAPE_DB_PASSWORD:-qshape}
      POSTGRES_DB: qshape
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U qshape -d qshape"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

volumes:
  artifacts: {}
  # the compiled kernels: filled from the image's cache, and kept for a host whose CPU the image's
  # build machine did not match (numba keys its cache on the CPU), so they compile once, not per container
  kernels: {}
  pgdata: {}
  redisdata: {}
