import pytest
import torch


@pytest.fixture(autouse=True)
def _seed_and_threads():
    # One thread: the tests' tensors are tiny, and on a 2-core machine two threads cost more
    # in synchronisation than they save (a 64 x 64 layer at batch 128: 8 ms against 0.2 ms;
    # the learned model's continuous solve: minutes against 20 s).
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(previous)
