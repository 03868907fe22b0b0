#!/bin/sh
# The one install step of `make setup` and of the image (docker/Dockerfile), so the two cannot drift:
#   docker/install.sh VENV dev   a venv with the project editable plus its test tools: `make setup`, `make run`
#   docker/install.sh VENV app   a venv with the project alone, not editable: the image's builder stage
# Both create VENV with $PY (default python3), upgrade pip in it and install this checkout's pyproject.toml.
set -eu
venv=${1:?usage: docker/install.sh VENV dev|app}
mode=${2:?usage: docker/install.sh VENV dev|app}
root=$(CDPATH='' cd -- "$(dirname -- "$0")/.." && pwd)
case "$mode" in
  dev) set -- -e "${root}[test]" ;;
  app) set -- "$root" ;;
  *) echo "docker/install.sh: mode must be dev or app, not '$mode'" >&2; exit 2 ;;
esac
"${PY:-python3}" -m venv "$venv"
"$venv/bin/pip" install --quiet --upgrade pip
"$venv/bin/pip" install --quiet "$@"
