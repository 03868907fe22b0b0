# PhysReg Bench image: API, Celery worker, migrations and CLI share one image (docker/compose.yaml runs them).
# Build from the repository root:  docker build -f docker/Dockerfile -t physreg-bench .
# The install step is docker/install.sh, the one `make setup` runs, so the image and the README cannot drift.

# -- builder: the project and its dependencies in a venv ------------------------------------------
FROM python:3.11-slim AS builder
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY physreg ./physreg
COPY solver ./solver
COPY service ./service
COPY benchmarks ./benchmarks
COPY docker/install.sh ./docker/install.sh
RUN PY=python3 sh docker/install.sh /opt/venv app

# -- runtime: the venv, the migrations and the entry point; no build tools, no source tree ---------
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PATH=/opt/venv/bin:$PATH \
    PHYSREG_DATA_DIR=/data PHYSREG_HOST=0.0.0.0 PHYSREG_PORT=8000 MPLCONFIGDIR=/tmp/matplotlib
RUN useradd --no-log-init --create-home --uid 10001 physreg && mkdir -p /data && chown physreg:physreg /data
WORKDIR /app
COPY --from=builder /opt/venv /opt/venv
COPY alembic.ini ./
COPY alembic ./alembic
COPY docs ./docs
COPY --chmod=0755 docker/entrypoint.sh ./docker/entrypoint.sh
USER 10001:10001
VOLUME ["/data"]
EXPOSE 8000
# Liveness through the entry point's stdlib urllib probe (slim has no curl). The start period covers the
# demo suite that the API builds on a first start with an empty volume (20 to 30 minutes on 2 cores).
HEALTHCHECK --interval=30s --timeout=5s --start-period=40m --retries=3 CMD ["/app/docker/entrypoint.sh", "healthcheck"]
ENTRYPOINT ["/app/docker/entrypoint.sh"]
CMD ["api"]
