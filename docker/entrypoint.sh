#!/bin/sh
# PhysReg Bench processes, in the image (its ENTRYPOINT) and outside it (from a checkout or any copy of alembic/):
#   docker/entrypoint.sh migrate        wait for the database (PHYSREG_DB_WAIT_S, default 60 s), then alembic upgrade head
#   docker/entrypoint.sh api [ARGS]     physreg serve on $PHYSREG_HOST:$PHYSREG_PORT (default 127.0.0.1:8000; the image
#                                       sets 0.0.0.0); ARGS go to serve, e.g. --no-demo
#   docker/entrypoint.sh worker [ARGS]  physreg worker (Celery when PHYSREG_BROKER_URL is set, else the embedded scorer)
#   docker/entrypoint.sh healthcheck    exit 0 if GET /healthz on 127.0.0.1:$PHYSREG_PORT answers 200 (the image's HEALTHCHECK)
#   docker/entrypoint.sh CMD [ARGS]     any other command, e.g. physreg admin create-team mylab
# Programs come from $PHYSREG_VENV/bin if set, else from the checkout's .venv/bin if there is one, else from PATH.
set -eu
root=$(CDPATH='' cd -- "$(dirname -- "$0")/.." && pwd)
# A relative data dir means the caller's directory: resolve it before moving to the root.
case "${PHYSREG_DATA_DIR:-}" in
  "" | /*) ;;
  *) PHYSREG_DATA_DIR="$PWD/$PHYSREG_DATA_DIR"; export PHYSREG_DATA_DIR ;;
esac
if [ -n "${PHYSREG_VENV:-}" ]; then
  PATH="$PHYSREG_VENV/bin:$PATH"
elif [ -x "$root/.venv/bin/physreg" ]; then
  PATH="$root/.venv/bin:$PATH"
fi
export PATH
cd "$root"  # alembic.ini and alembic/ are here (the image's /app, or the checkout), where physreg serve looks too

case "${1:-}" in
  migrate)
    python - <<'PY'
import os
import sys

from service.config import Settings
from service.server import wait_for_database

url = Settings().database_url
print(f"waiting for the database {url.split('@')[-1]}", file=sys.stderr)
try:
    wait_for_database(url, timeout_s=float(os.environ.get("PHYSREG_DB_WAIT_S", "60")))
except RuntimeError as exc:
    sys.exit(str(exc))
PY
    exec alembic -c "$root/alembic.ini" upgrade head
    ;;
  api)
    shift
    exec physreg serve --host "${PHYSREG_HOST:-127.0.0.1}" --port "${PHYSREG_PORT:-8000}" "$@"
    ;;
  worker)
    shift
    exec physreg worker "$@"
    ;;
  healthcheck)
    exec python - <<'PY'
import os
import sys
import urllib.request

url = f"http://127.0.0.1:{os.environ.get('PHYSREG_PORT', '8000')}/healthz"
opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # never through an HTTP proxy
try:
    with opener.open(url, timeout=float(os.environ.get("PHYSREG_HEALTH_TIMEOUT_S", "4"))) as r:
        sys.exit(0 if r.status == 200 else 1)
except Exception as exc:  # refused, timed out, or an HTTP error status
    sys.exit(f"unhealthy: {url}: {exc}")
PY
    ;;
  "")
    sed -n '2,8p' "$0" >&2
    exit 2
    ;;
  *)
    exec "$@"
    ;;
esac
