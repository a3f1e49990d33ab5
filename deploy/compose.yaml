# kinopt beyond one machine (docs/distributed.md): two API replicas on one PostgreSQL job store, plans on a
# Ray cluster (a head and workers, all from the kinopt image built with Ray:
#   docker build --build-arg WITH_RAY=1 -t kinopt:ray .
# ). Scale the planners with `docker compose up --scale ray-worker=N`. Ray (2.61 on) authenticates every node
# and client with one token: `export RAY_AUTH_TOKEN=$(python3 -c 'import secrets; print(secrets.token_hex(32))')`
# before `docker compose up`.
x-ray-auth: &ray-auth
  RAY_AUTH_MODE: token
  RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN to one secret shared by the Ray nodes and the API}

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: kinopt
      POSTGRES_PASSWORD: kinopt
      POSTGRES_DB: kinopt
    volumes: ["pgdata:/var/lib/postgresql/data"]
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "kinopt"]
      interval: 2s
      retries: 30

  ray-head:
    image: kinopt:ray
    command: ["ray", "start", "--head", "--port=6379", "--num-cpus=0", "--include-dashboard=false", "--block"]
    environment: *ray-auth
    shm_size: 2g

  ray-worker:
    image: kinopt:ray
    command: ["ray", "start", "--address=ray-head:6379", "--block"]
    environment: *ray-auth
    depends_on: [ray-head]
    shm_size: 2g
    deploy:
      replicas: 2

  api:
    image: kinopt:ray
    command: ["kinopt", "serve", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      <<: *ray-auth
      KINOPT_DB_URL: postgresql://kinopt:kinopt@postgres:5432/kinopt
      KINOPT_EXECUTOR: ray
      KINOPT_RAY_ADDRESS: ray-head:6379
      KINOPT_WORKERS: "2"  # planner actors per replica
    depends_on:
      postgres: {condition: service_healthy}
      ray-head: {condition: service_started}
    ports: ["8000-8001:8000"]
    deploy:
      replicas: 2

volumes:
  pgdata: {}
