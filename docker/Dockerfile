# PhysReg Bench image: API, worker and CLI share one image.
# Build from the repository root:  docker build -f docker/Dockerfile -t physreg-bench .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PHYSREG_DATA_DIR=/data
WORKDIR /app

COPY pyproject.toml README.md alembic.ini ./
COPY physreg ./physreg
COPY solver ./solver
COPY service ./service
COPY benchmarks ./benchmarks
COPY alembic ./alembic
RUN pip install --no-cache-dir .

COPY docker/prestart.sh /usr/local/bin/physreg-prestart
RUN chmod +x /usr/local/bin/physreg-prestart && useradd --create-home physreg && mkdir -p /data && chown physreg /data
USER physreg
VOLUME ["/data"]
EXPOSE 8000
CMD ["sh", "-c", "physreg-prestart && physreg serve --host 0.0.0.0 --port 8000"]
