# COMBOU on one Docker host: PostgreSQL (MLflow's backend store and Prefect's database), an MLflow
# tracking server that also serves the run artifacts, a Prefect server, a Dask scheduler with
# DASK_WORKERS worker containers, a volume for COMBOU_HOME that every worker mounts, and `runner`, which
# submits a grid to all of them. Ports are published on 127.0.0.1 only; inside the compose network the
# servers listen on 0.0.0.0 so the other containers reach them by service name.
#
#   docker compose -f docker/compose.yaml up -d --build postgres mlflow prefect dask-scheduler dask-worker
#   docker compose -f docker/compose.yaml run --rm runner                      # the default smoke grid
#   docker compose -f docker/compose.yaml run --rm runner grid --envs hopper walker2d --variants all --seeds 0 1 2 --profile cpu --runner dask --address tcp://dask-scheduler:8786
#   docker compose -f docker/compose.yaml down            # add -v to delete the volumes (databases, artifacts)
# See docker/README.md.

name: combou

x-image: &image
  image: ${COMBOU_IMAGE:-combou:cpu}
  build:
    context: ..
    dockerfile: docker/Dockerfile
  restart: unless-stopped

x-clients: &clients
  # How every COMBOU process finds the servers and the shared store.
  COMBOU_HOME: /data/combou
  PREFECT_API_URL: http://prefect:4200/api
  MLFLOW_TRACKING_URI: http://mlflow:5000
  PREFECT_SERVER_ANALYTICS_ENABLED: "false"
  PREFECT_LOGGING_LEVEL: WARNING
  # One thread per stage: a worker container runs one stage at a time (see flows/runners.py).
  OMP_NUM_THREADS: "1"
  MKL_NUM_THREADS: "1"
  OPENBLAS_NUM_THREADS: "1"

services:
  postgres:
    image: postgres:16-alpine
    restart: unless-stopped
    environment:
      POSTGRES_USER: combou
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-combou}
      POSTGRES_DB: combou
    volumes:
      - postgres-data:/var/lib/postgresql/data
      # Creates the mlflow and prefect databases on first start (an empty data volume only).
      - ./postgres-init.sql:/docker-entrypoint-initdb.d/10-databases.sql:ro
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U combou -d combou"]
      interval: 5s
      timeout: 5s
      retries: 30
    # No published port: only the services below reach it, on the compose network.

  mlflow:
    <<: *image
    entrypoint: ["mlflow"]
    command:
      - server
      - --backend-store-uri
      - postgresql://combou:${POSTGRES_PASSWORD:-combou}@postgres:5432/mlflow
      # Clients upload and download artifacts through the server (mlflow-artifacts:/ URIs), so the
      # workers need no access to the artifact volume.
      - --serve-artifacts
      - --artifacts-destination
      - /data/mlartifacts
      - --host
      - 0.0.0.0
      - --port
      - "5000"
      - --workers
      - "1"
      # MLflow 3 rejects Host headers other than localhost and private IPs unless listed here.
      - --allowed-hosts
      - mlflow,mlflow:5000,localhost,localhost:5000,127.0.0.1,127.0.0.1:5000
    environment:
      MLFLOW_SERVER_ENABLE_JOB_EXECUTION: "false"
    volumes:
      - mlflow-artifacts:/data/mlartifacts
    ports:
      - "127.0.0.1:5000:5000"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:5000/health', timeout=5)"]
      interval: 10s
      timeout: 10s
      retries: 30
      start_period: 30s

  prefect:
    <<: *image
    entrypoint: ["prefect"]
    command: ["server", "start", "--host", "0.0.0.0", "--port", "4200", "--analytics-off"]
    environment:
      PREFECT_HOME: /data/prefect
      PREFECT_API_DATABASE_CONNECTION_URL: postgresql+asyncpg://combou:${POSTGRES_PASSWORD:-combou}@postgres:5432/prefect
      # The address the UI (in a browser on the host) calls the API at.
      PREFECT_UI_API_URL: http://127.0.0.1:4200/api
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
    ports:
      - "127.0.0.1:4200:4200"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:4200/api/health', timeout=5)"]
      interval: 10s
      timeout: 10s
      retries: 30
      start_period: 30s

  dask-scheduler:
    <<: *image
    entrypoint: ["dask"]
    # No dashboard (it needs bokeh, and would bind :8787); not published: only the runner submits.
    command: ["scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 8786), 5)"]
      interval: 5s
      timeout: 5s
      retries: 30

  dask-worker:
    <<: *image
    entrypoint: ["dask"]
    # One worker process with one thread per container: one stage at a time. Scale with DASK_WORKERS
    # (at most one per core of the host, each stage using OMP_NUM_THREADS threads).
    command: ["worker", "tcp://dask-scheduler:8786", "--nworkers", "1", "--nthreads", "1", "--no-dashboard"]
    environment:
      <<: *clients
    volumes:
      - combou-home:/data/combou
    deploy:
      replicas: ${DASK_WORKERS:-2}
    depends_on:
      dask-scheduler:
        condition: service_healthy
      mlflow:
        condition: service_healthy
      prefect:
        condition: service_healthy

  # A worker that owns one GPU (profile "gpu"; image docker/Dockerfile.cuda). It declares the resource
  # GPU=1, which the dask runner requests for every GPU stage when run.device is cuda. For more GPUs,
  # copy this service once per GPU with another GPU_ID (a replica count would put them all on one GPU).
  dask-worker-gpu:
    <<: *image
    image: ${COMBOU_CUDA_IMAGE:-combou:cuda}
    build:
      context: ..
      dockerfile: docker/Dockerfile.cuda
    profiles: ["gpu"]
    entrypoint: ["dask"]
    command: ["worker", "tcp://dask-scheduler:8786", "--nworkers", "1", "--nthreads", "1", "--no-dashboard",
              "--resources", "GPU=1", "--name", "gpu-${GPU_ID:-0}"]
    environment:
      <<: *clients
    volumes:
      - combou-home:/data/combou
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              device_ids: ["${GPU_ID:-0}"]
              capabilities: [gpu]
    depends_on:
      dask-scheduler:
        condition: service_healthy

  # Submits a grid (the flow runs here; its stages run on the Dask workers) and exits. Any `combou`
  # arguments can replace the command: `docker compose run --rm runner grid ...`.
  runner:
    <<: *image
    restart: "no"
    profiles: ["run"]
    environment:
      <<: *clients
    volumes:
      - combou-home:/data/combou
    command: ["grid", "--envs", "hopper", "--variants", "all", "--seeds", "0", "--profile", "smoke",
              "--name", "compose-smoke", "--quiet", "--runner", "dask", "--address", "tcp://dask-scheduler:8786"]
    depends_on:
      dask-scheduler:
        condition: service_healthy
      mlflow:
        condition: service_healthy
      prefect:
        condition: service_healthy

  # The same with run.device=cuda (profile "gpu"): the device is checked where the grid is planned, so
  # the runner needs a GPU too. GPU stages then go to the GPU workers, the rest to any worker.
  runner-gpu:
    <<: *image
    image: ${COMBOU_CUDA_IMAGE:-combou:cuda}
    build:
      context: ..
      dockerfile: docker/Dockerfile.cuda
    restart: "no"
    profiles: ["gpu"]
    environment:
      <<: *clients
    volumes:
      - combou-home:/data/combou
    command: ["grid", "--envs", "hopper", "--variants", "all", "--seeds", "0", "--profile", "smoke",
              "--name", "compose-gpu", "--quiet", "--set", "run.device=cuda",
              "--runner", "dask", "--address", "tcp://dask-scheduler:8786"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    depends_on:
      dask-scheduler:
        condition: service_healthy
      mlflow:
        condition: service_healthy
      prefect:
        condition: service_healthy

volumes:
  postgres-data:
  mlflow-artifacts:
  combou-home:
