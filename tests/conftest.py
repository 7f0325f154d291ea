import importlib.util
import sys
from pathlib import Path

import pytest
import torch as th

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def one_torch_thread():
    # The CI machine has 2 cores; one thread per process keeps the small updates fast and repeatable.
    th.set_num_threads(1)


@pytest.fixture(scope="session")
def load_script():
    """Load a script of the repository that is not in the package (``benchmarks/``, ``examples/``) as
    a module: ``load_script("benchmarks/pomdp.py")``, a fresh module each call. It is registered in
    ``sys.modules`` under the file's stem, because dataclasses look their module up."""

    def load(relative_path: str):
        path = REPO / relative_path
        spec = importlib.util.spec_from_file_location(path.stem, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module
        spec.loader.exec_module(module)
        return module

    return load
