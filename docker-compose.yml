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
#
# Without a shared volume (profile s3): datasets and artifacts in an S3-compatible object store,
# here a MinIO container; the workers then mount their own scratch volume, not the API's.
#
#   docker compose --env-file compose-s3.env --profile s3 up -d --scale worker=4
#
# compose-s3.env sets QSHAPE_STORE_URL, QSHAPE_S3_ENDPOINT_URL, the credentials (AWS_ACCESS_KEY_ID,
# AWS_SECRET_ACCESS_KEY, which MinIO also takes as its root user) and WORKER_DATA_VOLUME; for AWS S3
# set QSHAPE_STORE_URL and the AWS_* variables alone and leave out the profile.  Needs Compose 2.20+.

x-qshape-env: &qshape-env
  QSHAPE_DATA_DIR: /data
  QSHAPE_BROKER_URL: redis://redis:6379/0
  QSHAPE_DATABASE_URL: postgresql+psycopg2://qshape:${QSHAPE_DB_PASSWORD:-qshape}@postgres:5432/qshape
  QSHAPE_LOG_FORMAT: json
  QSHAPE_LEASE_SECONDS: "30"
  QSHAPE_VISIBILITY_TIMEOUT: "60"
  # the object store (unset: the artifacts volume); credentials from boto3's AWS_* variables
  QSHAPE_STORE_URL: ${QSHAPE_STORE_URL:-}
  QSHAPE_S3_ENDPOINT_URL: ${QSHAPE_S3_ENDPOINT_URL:-}
  AWS_ACCESS_KEY_ID: ${AWS_ACCESS_KEY_ID:-}
  AWS_SECRET_ACCESS_KEY: ${AWS_SECRET_ACCESS_KEY:-}
  AWS_DEFAULT_REGION: ${AWS_DEFAULT_REGION:-us-east-1}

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
  minio-bucket:  # profile s3 only: the bucket exists before the API and workers start
    condition: service_completed_successfully
    required: false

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
      - ${WORKER_DATA_VOLUME:-artifacts}:/data  # compose-s3.env: scratch, no volume shared with the API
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

  # profile s3: an S3-compatible object store for datasets and artifacts, and its bucket
  minio:
    image: minio/minio:latest
    profiles: [s3]
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${AWS_ACCESS_KEY_ID:-qshape}
      MINIO_ROOT_PASSWORD: ${AWS_SECRET_ACCESS_KEY:-qshape-secret}
    volumes:
      - objects:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 10
    restart: unless-stopped

  minio-bucket:
    image: minio/mc:latest
    profiles: [s3]
    depends_on:
      minio:
        condition: service_healthy
    environment:
      MINIO_ROOT_USER: ${AWS_ACCESS_KEY_ID:-qshape}
      MINIO_ROOT_PASSWORD: ${AWS_SECRET_ACCESS_KEY:-qshape-secret}
    # the bucket of QSHAPE_STORE_URL (MinIO drops incomplete multipart uploads after a day itself)
    entrypoint: ["sh", "-c", "mc alias set store http://minio:9000 \"$$MINIO_ROOT_USER\" \"$$MINIO_ROOT_PASSWORD\" && mc mb --ignore-existing store/qshape"]
    restart: "no"

volumes:
  artifacts: {}
  # profile s3: the workers' scratch (staging folders, downloaded datasets), and MinIO's objects
  scratch: {}
  objects: {}
  # the compiled kernels: filled from the image's cache, and kept for a host whose CPU the image's
  # build machine did not match (numba keys its cache on the CPU), so they compile once, not per container
  kernels: {}
  pgdata: {}
  redisdata: {}
