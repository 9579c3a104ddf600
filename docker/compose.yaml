# aerotri on one host: the API and its workers in one container, the data on a named volume.
#
#   docker compose -f docker/compose.yaml up -d --build
#   docker compose -f docker/compose.yaml logs aerotri | grep "API key"     (printed once)
#   docker compose -f docker/compose.yaml exec aerotri aerotri keys create NAME --data-dir /data
#
# The default database is SQLite in the volume (/data/aerotri.db). For PostgreSQL, uncomment
# the `db` service, its volume and the two marked lines of `aerotri`.

name: aerotri

services:
  aerotri:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: aerotri:latest
    ports:
      - "8000:8000"
    environment:
      AEROTRI_WORKERS: "1"              # worker processes (one job each); about one per 2 cores
      AEROTRI_LEASE_SECONDS: "60"       # a running job's lease; a lost worker's job is retried after it
      AEROTRI_HEARTBEAT_SECONDS: "5"    # lease renewal and cancel check; shorter than the lease
      AEROTRI_MAX_ATTEMPTS: "3"         # claims of one job before a lost lease fails it
      AEROTRI_MAX_UPLOAD_BYTES: "8589934592"  # 8 GiB per image; 413 above
      # AEROTRI_DATABASE_URL: "postgresql+psycopg://aerotri:aerotri@db:5432/aerotri"   # PostgreSQL
    volumes:
      - aerotri-data:/data
    init: true                          # reaps any stray child process
    stop_grace_period: 30s              # workers hand their running job back on SIGTERM
    restart: unless-stopped
    # depends_on:                                                                      # PostgreSQL
    #   db:
    #     condition: service_healthy

  # db:
  #   image: postgres:16
  #   environment:
  #     POSTGRES_USER: aerotri
  #     POSTGRES_PASSWORD: aerotri      # change it; or use a secret
  #     POSTGRES_DB: aerotri
  #   volumes:
  #     - aerotri-db:/var/lib/postgresql/data
  #   healthcheck:
  #     test: ["CMD-SHELL", "pg_isready -U aerotri -d aerotri"]
  #     interval: 5s
  #     timeout: 5s
  #     retries: 10
  #   restart: unless-stopped

volumes:
  aerotri-data:
  # aerotri-db:
