# kinopt service image: `kinopt serve` on port 8000, jobs in /data (mount a volume to keep them).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    KINOPT_DB_PATH=/data/jobs.db

RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin kinopt \
 && mkdir -p /data && chown kinopt:kinopt /data

WORKDIR /app

# Dependencies first, from pyproject.toml alone: this layer is rebuilt only when the dependencies change.
COPY pyproject.toml ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" \
      > /tmp/requirements.txt \
 && pip install -r /tmp/requirements.txt \
 && rm /tmp/requirements.txt

# Ray (the KINOPT_EXECUTOR=ray executor, and the image as a Ray worker: `ray start --address=...`) only on
# request: it adds about 250 MB. docker build --build-arg WITH_RAY=1 .
ARG WITH_RAY=0
RUN if [ "$WITH_RAY" = "1" ]; then pip install "ray>=2.9"; fi

# Then the source (no dependency resolution: everything is already installed).
COPY README.md ./
COPY core ./core
COPY ocp ./ocp
COPY service ./service
COPY planning ./planning
COPY kinopt ./kinopt
COPY examples ./examples
# The import check runs outside /app: there the source folder kinopt/ (the front door alone) would shadow the
# installed package.
RUN pip install --no-deps . && cd / && python -c "import kinopt.service.app, casadi, fcl"

# Run from the data folder, not the source tree, for the same reason.
WORKDIR /data

USER kinopt
EXPOSE 8000
VOLUME ["/data"]
# Liveness (/healthz: the process answers HTTP, nothing else), what a restart policy should act on; a locked
# or damaged job store or a missing worker is readiness (/readyz, 503), for a load balancer to route around:
# restarting would not fix it.
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
  CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"]
CMD ["kinopt", "serve", "--host", "0.0.0.0", "--port", "8000"]
