import pytest
import torch as th


@pytest.fixture(autouse=True)
def one_torch_thread():
    # The CI machine has 2 cores; one thread per process keeps the small updates fast and repeatable.
    th.set_num_threads(1)
