# aerotri: the REST API and its workers (`aerotri serve`) on one data volume.
#
#   docker build -f docker/Dockerfile -t aerotri .          (from the repository's root)
#   docker run -p 8000:8000 -v aerotri-data:/data aerotri
#
# The first start creates an API key and prints it once in the log ("API key (shown once)");
# more with `docker exec <container> aerotri keys create NAME --data-dir /data`.
# Settings are AEROTRI_* variables (service/config.py); AEROTRI_WORKERS sets --workers.

FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
# Only what the package needs (pyproject.toml names README.md as its readme).
COPY pyproject.toml README.md ./
COPY api ./api
COPY cli ./cli
COPY service ./service
COPY workers ./workers
# Every dependency ships as a manylinux wheel (OpenCV headless, pycolmap, pyproj with PROJ,
# numba/llvmlite, psycopg binary): no compiler and no system library beyond the slim image.
RUN python -m venv /opt/aerotri \
    && /opt/aerotri/bin/pip install --upgrade "pip>=24" \
    && /opt/aerotri/bin/pip install ".[postgres]" \
    && /opt/aerotri/bin/aerotri --version

FROM python:3.11-slim
ENV PATH=/opt/aerotri/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    AEROTRI_WORKERS=1 \
    NUMBA_CACHE_DIR=/home/aerotri/.cache/numba
COPY --from=build /opt/aerotri /opt/aerotri
# A fixed non-root user; /data belongs to it, so a new named volume does too.
RUN groupadd --system --gid 10001 aerotri \
    && useradd --system --uid 10001 --gid aerotri --create-home --home-dir /home/aerotri aerotri \
    && mkdir -p /data /home/aerotri/.cache/numba \
    && chown -R aerotri:aerotri /data /home/aerotri
USER aerotri
WORKDIR /home/aerotri
VOLUME /data
EXPOSE 8000
# No curl in the slim image: the check is Python's urllib (the interpreter is there anyway).
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; r = urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4); sys.exit(0 if r.status == 200 else 1)"]
# exec: aerotri is PID 1 and gets SIGTERM itself (uvicorn stops, the workers give their job
# back to the queue); a shell form keeps ${AEROTRI_WORKERS} expanded at start.
CMD ["sh", "-c", "exec aerotri serve --host 0.0.0.0 --port 8000 --data-dir /data --workers \"${AEROTRI_WORKERS:-1}\""]
