#!/usr/bin/env bash
# Installs what Faisceau needs on a Debian machine, idempotently: system packages (Python,
# a C toolchain, SuiteSparse for CHOLMOD with OpenBLAS, a Redis server binary for the tests)
# and the virtualenv .venv with the project, its server (solver, API, workers) and its test and
# opencl extras. Sourced by serve.sh/test.sh.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)

missing=()
command -v python3 >/dev/null || missing+=(python3)
python3 -c "import ensurepip, venv" 2>/dev/null || missing+=(python3-venv)
python3 -c "import sysconfig, os; assert os.path.exists(sysconfig.get_paths()['include'] + '/Python.h')" \
  2>/dev/null || missing+=(python3-dev)
command -v gcc >/dev/null || missing+=(build-essential)
dpkg -s libsuitesparse-dev >/dev/null 2>&1 || missing+=(libsuitesparse-dev)
# CHOLMOD calls the system BLAS; Debian's default reference BLAS factors 4-20x slower.
dpkg -s libopenblas0-pthread >/dev/null 2>&1 || missing+=(libopenblas0-pthread)
command -v redis-server >/dev/null || missing+=(redis-server)
# Debian's PoCL (LLVM 15) compiles OpenCL kernels for CPUs newer than the PoCL inside the
# pyopencl wheel knows (that one fails with "unknown target CPU" on e.g. Zen 5).
dpkg -s pocl-opencl-icd >/dev/null 2>&1 || missing+=(pocl-opencl-icd)
command -v chromium >/dev/null || missing+=(chromium)            # web page e2e tests
command -v chromedriver >/dev/null || missing+=(chromium-driver)
if [ ${#missing[@]} -gt 0 ]; then
  echo "bootstrap: installing system packages: ${missing[*]}" >&2
  sudo=""; [ "$(id -u)" -eq 0 ] || sudo="sudo"
  $sudo env DEBIAN_FRONTEND=noninteractive apt-get update -qq
  $sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

venv="$root/.venv"
stamp="$venv/.faisceau-installed"
want=$(sha256sum "$root/pyproject.toml" | cut -d' ' -f1)
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "bootstrap: installing the project into $venv" >&2
  "$venv/bin/python" -m pip install -q --upgrade pip
  # compat: the checkout goes on sys.path through a one-line .pth. The default editable
  # mode installs an import hook that every Python process of the venv imports at start-up
  # (pathlib, importlib.util): 25 ms of each CLI run. setuptools calls compat transitional;
  # where it is gone, the default mode.
  "$venv/bin/python" -m pip install -q -e "$root[server,test,opencl]" \
    --config-settings editable_mode=compat 2>/dev/null \
    || "$venv/bin/python" -m pip install -q -e "$root[server,test,opencl]"
  echo "$want" > "$stamp"
fi
# pip byte-compiles what it installs, but not an editable checkout: where the environment sets
# PYTHONDONTWRITEBYTECODE, every process would compile the project's sources again (a CLI
# solve of Ladybug: 1.1 s instead of 0.67 s). compileall skips what is up to date.
"$venv/bin/python" -m compileall -q "$root/solver" "$root/service" "$root/worker" "$root/client" \
  "$root/bench" >/dev/null
