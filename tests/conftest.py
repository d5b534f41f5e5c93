import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def _one_thread():
    # One thread for the whole session, module-scoped fixtures included: the tests' tensors
    # are tiny, and on a 2-core machine two threads cost more in synchronisation than they
    # save (a 64 x 64 layer at batch 128: 8 ms against 0.2 ms; MKL's batched LU on exactly
    # diagonal matrices: milliseconds against microseconds; the learned model's continuous
    # solve: minutes against 20 s).
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield
