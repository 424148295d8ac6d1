"""`pip install qshape` is the library and the local CLI; `qshape[service]` adds the API, the
workers and the client.  The local commands are run here with the service extra's modules made
unimportable, as on a machine that installed the library alone."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from qcore.synthetic import articulated_tube
from service.cli import SERVICE_MODULES
from service_helpers import REPO

PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())

#: run `qshape ARGV` with every module of the service extra hidden
BLOCKED = """
import importlib.abc, sys
blocked = set(sys.argv[1].split(","))
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in blocked:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
sys.meta_path.insert(0, Block())
from service.cli import main
sys.exit(main(sys.argv[2:]))
"""


def qshape_without_service(*argv, cwd):
    return subprocess.run([sys.executable, "-c", BLOCKED, ",".join(sorted(SERVICE_MODULES)), *map(str, argv)],
                          cwd=cwd, capture_output=True, text=True, timeout=300)


def names(requirements) -> set:
    return {re.split(r"[<>=!~;\[ ]", r, maxsplit=1)[0].lower().replace("_", "-") for r in requirements}


def test_the_library_does_not_pull_in_the_service():
    core = names(PYPROJECT["project"]["dependencies"])
    service = names(PYPROJECT["project"]["optional-dependencies"]["service"])
    assert not core & service
    assert {"fastapi", "celery", "sqlalchemy", "psycopg2-binary", "httpx"} <= service
    assert {"numpy", "scipy", "numba", "llvmlite"} <= core
    # the compiled kernels have upper bounds: a numba or llvmlite release may break them
    bounded = {names([r]).pop() for r in PYPROJECT["project"]["dependencies"] if "<" in r}
    assert {"numba", "llvmlite"} <= bounded
    # the tests install the service too
    assert "qshape[service]" in PYPROJECT["project"]["optional-dependencies"]["test"]


def test_local_commands_run_without_the_service_extra(tmp_path):
    vertices, faces = articulated_tube(12, n_around=8, n_along=10, seed=1)
    np.savez(tmp_path / "bar.npz", vertices=vertices.astype(np.float32), faces=faces)
    run = qshape_without_service("decompose", "bar.npz", "--method", "qpca", "-k", "3", "--out", "out", cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout)["n_components"] == 3
    run = qshape_without_service("encode", "--model", "out/model.npz", "bar.npz", "--out", "w.npy", cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    run = qshape_without_service("decode", "--model", "out/model.npz", "w.npy", "--out", "frames.npz", cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    frames = np.load(tmp_path / "frames.npz")["vertices"]
    assert frames.shape == vertices.shape


@pytest.mark.parametrize("argv", [["serve"], ["worker"], ["keys", "list"], ["status", "job_x"], ["schema"]])
def test_service_commands_name_the_missing_extra(tmp_path, argv):
    run = qshape_without_service(*argv, cwd=tmp_path)
    assert run.returncode == 2
    assert "needs the service extra" in run.stderr and "pip install 'qshape[service]'" in run.stderr, run.stderr
    assert "Traceback" not in run.stderr
