"""Shared by the interop tests: the interop venv, the reacher dataset, and reading an export back with the
library's own reader (tests/interop_read.py, run in the interop venv)."""

import json
import subprocess

import numpy as np
import pytest

from conftest import CONFIG, REPO
from oil_nodes import interop
from oil_nodes.dataset import Dataset
from oil_nodes.ingest import ingest

READ = REPO / "tests" / "interop_read.py"


@pytest.fixture(scope="module")
def python():
    """The interop venv's python; built by the setup step when absent (never skipped)."""
    if not interop.DEFAULT_PYTHON.is_file():
        subprocess.run(["bash", str(REPO / "scripts" / "setup.sh"), "--interop"], check=True)
    return interop.interop_python()


@pytest.fixture(scope="module")
def reacher(tmp_path_factory):
    path = tmp_path_factory.mktemp("reacher") / "r.oilds"
    ingest([REPO / "bags" / "reacher_mixed_mcap"], CONFIG / "reacher.yaml", path)
    return Dataset.load(path)


def read_back(python, tmp_path, *args):
    out = tmp_path / "read.npz"
    subprocess.run([str(python), str(READ), *map(str, args), str(out)], check=True)
    got = dict(np.load(out))
    info = json.loads(str(got.pop("info")))
    return {k.replace("|", "/"): v for k, v in got.items()}, info
