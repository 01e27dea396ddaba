# The annotation service for many annotators: PostgreSQL + the service (2 worker processes).
#
#   docker compose up            # then open the sign-in links printed in `docker compose logs app`
#   LOREL_SERVE_ARGS=--demo docker compose up      # with a small simulated dataset, as on a laptop
#
# Episodes to label: put MCAP folders under ./data (mounted at /data) and run
#   docker compose exec app lorel ingest /data/episodes/NAME
# Sign-in links: docker compose exec app lorel users add NAME [--admin | --role planner]
# The source tree is mounted, so no image build is needed; the first start installs the package (CPU torch).
name: lorel

services:
  db:
    image: postgres:15
    environment:
      POSTGRES_USER: lorel
      POSTGRES_PASSWORD: lorel          # change for anything reachable from outside this host
      POSTGRES_DB: lorel
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U lorel -d lorel"]
      interval: 2s
      timeout: 3s
      retries: 30
    restart: unless-stopped

  app:
    image: python:3.11-slim
    depends_on:
      db:
        condition: service_healthy
    working_dir: /srv/lorel
    volumes:
      - ./:/srv/lorel
      - ./data:/data
      - pip-cache:/root/.cache/pip
    environment:
      LOREL_DATABASE_URL: postgresql+psycopg://lorel:lorel@db:5432/lorel
      LOREL_DATA_DIR: /data
      LOREL_PUBLIC_URL: http://localhost:8000   # the address annotators use; printed in sign-in links
      MUJOCO_GL: egl                            # software EGL (Mesa) for `--demo`'s simulated episodes
      LOREL_SERVE_ARGS: ${LOREL_SERVE_ARGS:-}
    command:
      - sh
      - -c
      - >
        apt-get update -qq && apt-get install -y -qq --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri
        libglib2.0-0 >/dev/null &&
        pip install -q --extra-index-url https://download.pytorch.org/whl/cpu -e '.[postgres]' &&
        exec lorel serve --host 0.0.0.0 --port 8000 --workers 2 $$LOREL_SERVE_ARGS
    ports:
      - "127.0.0.1:8000:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/annotate')"]
      interval: 10s
      timeout: 5s
      start_period: 300s
    restart: unless-stopped

volumes:
  pgdata:
  pip-cache:
