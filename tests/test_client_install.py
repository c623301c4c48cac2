"""The client installs alone: a fresh virtualenv (no system site-packages) gets the
checkout the documented way, `pip install <checkout>`, and has none of the solver's or the
server's dependencies, yet its CLI, the `faisceau` script's client commands and the README's
Python example run against a real service with real workers.

pip installs from PyPI (the project's build backend, numpy, httpx, websockets, pydantic),
through pip's own cache: about a minute on a warm cache, so the test is marked slow."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest
from conftest import DUBROVNIK, ROOT, bal_cost

from solver import SolverOptions, read_bal, solve

pytestmark = [pytest.mark.integration, pytest.mark.slow]

# What the distribution is built from (pyproject.toml's packages and readme).
SOURCES = ("pyproject.toml", "README.md", "solver", "worker", "service", "client")
# Modules of the solver's and the server's dependencies (the distributions themselves are
# read from pyproject.toml's server and opencl extras).
SERVER_MODULES = ("scipy", "sksparse", "sparseqr", "numba", "fastapi", "starlette", "uvicorn",
                  "rq", "redis", "pyopencl", "pydantic_settings", "fakeredis")
OPTIONS = {"max_iterations": 6, "linear_solver": "dense_schur"}

# Run in the client venv: which server modules and distributions are there, and which
# server packages importing the client loads.
PROBE = """
import importlib.metadata, importlib.util, json, sys

wanted = json.loads(sys.argv[1])

def installed(name):
    try:
        return bool(importlib.metadata.distribution(name))
    except importlib.metadata.PackageNotFoundError:
        return False

missing = [m for m in wanted["modules"] if importlib.util.find_spec(m) is None]
present = [d for d in wanted["distributions"] if installed(d)]
import client, client.cli
loaded = sorted({m.split(".")[0] for m in sys.modules} & {"solver", "service", "worker"})
print(json.dumps({"missing": missing, "present": present, "loaded": loaded,
                  "prefix": sys.prefix, "base": sys.base_prefix, "path": sys.path}))
"""

README_EXAMPLE = """
import json, sys
from client import Client

with Client(sys.argv[1]) as faisceau:
    job = faisceau.submit(sys.argv[2], linear_solver="dense_schur", max_iterations=6)
    iterations = []
    for message in job.stream():
        if message["type"] == "iteration":
            iterations.append(message["iteration"])
    result = job.result()
    print(json.dumps({"id": job.id, "iterations": iterations,
                      "cameras": result.cameras.tolist(), "points": result.points.tolist()}))
"""


def server_distributions() -> list[str]:
    """Names of the distributions in pyproject.toml's server and opencl extras."""
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    return sorted({re.match(r"[A-Za-z0-9_.-]+", requirement).group(0)
                   for extra in ("server", "opencl") for requirement in extras[extra]})


def clean_env() -> dict[str, str]:
    """This machine's environment without the test venv's traces (PYTHONPATH pointing at
    the checkout, VIRTUAL_ENV, FAISCEAU_* settings)."""
    return {k: v for k, v in os.environ.items()
            if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")
            and not k.startswith("FAISCEAU_")} | {"PIP_DISABLE_PIP_VERSION_CHECK": "1"}


@pytest.fixture(scope="module")
def client_venv(tmp_path_factory) -> Path:
    """A fresh venv with the client installed as the README says; its bin/ directory."""
    if shutil.which("python3") is None:
        pytest.skip("no python3 on PATH")
    tmp = tmp_path_factory.mktemp("client-install")
    checkout = tmp / "faisceau"  # a copy: the build writes build/ and *.egg-info beside it
    checkout.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in SOURCES:
        source = ROOT / name
        if source.is_dir():
            shutil.copytree(source, checkout / name, ignore=ignore)
        else:
            shutil.copy2(source, checkout / name)
    venv = tmp / "venv"
    subprocess.run(["python3", "-m", "venv", str(venv)], check=True, env=clean_env(),
                   cwd=tmp, timeout=120)
    install = subprocess.run([str(venv / "bin" / "pip"), "install", "-q", str(checkout)],
                             env=clean_env(), cwd=tmp, capture_output=True, text=True,
                             timeout=600)
    assert install.returncode == 0, install.stdout + install.stderr
    return venv / "bin"


def run(bin_dir: Path, *args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    """`args[0]` from the venv's bin/, outside the checkout (no ./client on sys.path)."""
    return subprocess.run([str(bin_dir / args[0]), *args[1:]], env=clean_env(), cwd=cwd,
                          capture_output=True, text=True, timeout=180)


def test_client_install_has_no_server_dependency(client_venv, tmp_path):
    venv_python = client_venv / "python"
    distributions = server_distributions()
    assert {"fastapi", "rq", "scipy", "scikit-sparse", "numba"} <= set(distributions)
    probe = run(client_venv, "python", "-c", PROBE,
                json.dumps({"modules": SERVER_MODULES, "distributions": distributions}),
                cwd=tmp_path)
    assert probe.returncode == 0, probe.stderr
    found = json.loads(probe.stdout)
    assert found["present"] == [], "a server distribution is installed"
    assert found["missing"] == list(SERVER_MODULES), "a server dependency is importable"
    assert found["loaded"] == [], "the client imported a server package"
    assert found["prefix"] != found["base"] and str(venv_python.parent.parent) == found["prefix"]
    assert not any("dist-packages" in entry for entry in found["path"]), found["path"]
    helped = run(client_venv, "python", "-m", "client", "--help", cwd=tmp_path)
    assert helped.returncode == 0 and "submit" in helped.stdout, helped.stderr
    console = run(client_venv, "faisceau", "--help", cwd=tmp_path)
    assert console.returncode == 0 and "submit" in console.stdout, console.stderr


def test_client_install_submits_to_a_live_service(client_venv, tmp_path, api, service_url,
                                                  workers):
    """The CLI, the `faisceau` script and the README's Python example, from that venv."""
    problem = read_bal(DUBROVNIK)
    expected = solve(problem, SolverOptions(**OPTIONS)).final_cost

    submitted = run(client_venv, "python", "-m", "client", "--url", service_url, "submit",
                    str(DUBROVNIK), "--follow", "--linear-solver", "dense_schur",
                    "--max-iterations", "6", cwd=tmp_path)
    assert submitted.returncode == 0, submitted.stdout + submitted.stderr
    job_ids = re.findall(r"\b[0-9a-f]{32}\b", submitted.stdout + submitted.stderr)
    assert job_ids, submitted.stdout
    job = api.get(f"/v1/jobs/{job_ids[0]}").json()
    assert job["status"] == "succeeded", job
    assert job["summary"]["final_cost"] == pytest.approx(expected, rel=1e-9)

    listed = run(client_venv, "faisceau", "list", "--url", service_url, cwd=tmp_path)
    assert listed.returncode == 0 and job_ids[0][:8] in listed.stdout, listed.stderr

    script = tmp_path / "example.py"
    script.write_text(README_EXAMPLE)
    example = run(client_venv, "python", str(script), service_url, str(DUBROVNIK),
                  cwd=tmp_path)
    assert example.returncode == 0, example.stderr
    out = json.loads(example.stdout)
    assert out["iterations"][0] == 0 and out["iterations"] == sorted(set(out["iterations"]))
    cameras, points = np.array(out["cameras"]), np.array(out["points"])
    assert cameras.shape == (3, 9) and points.shape == (7, 3)
    assert bal_cost(problem, cameras, points) == pytest.approx(expected, rel=1e-9)
