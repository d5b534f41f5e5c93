import pytest
import torch

from torch_gtddp.core.problem import Problem


def pytest_addoption(parser):
    # The outcome checks: a test that asserts a status, an iteration count or a path-dependent
    # figure must give the same verdict when the last bits move. These options move them:
    # every Problem's x0 shifted by EPS, and torch's thread count (which changes the order
    # of reductions).
    parser.addoption("--perturb-start", type=float, default=0.0, metavar="EPS",
                     help="add EPS to every entry of every Problem's x0")
    parser.addoption("--torch-threads", type=int, default=1, metavar="N", help="torch's intra-op threads")


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "outcome: asserts a status, an iteration count or a path-dependent figure; "
        "CI runs it again with --perturb-start 1e-12 --torch-threads 2")


@pytest.fixture(autouse=True, scope="session")
def _threads(request):
    # One thread by default, module-scoped fixtures included: the tests' tensors are tiny,
    # and on a 2-core machine two threads cost more in synchronisation than they save (a
    # 64 x 64 layer at batch 128: 8 ms against 0.2 ms; MKL's batched LU on exactly
    # diagonal matrices: milliseconds against microseconds).
    previous = torch.get_num_threads()
    torch.set_num_threads(request.config.getoption("--torch-threads"))
    yield
    torch.set_num_threads(previous)


@pytest.fixture(autouse=True, scope="session")
def _perturbed_starts(request):
    eps = request.config.getoption("--perturb-start")
    if not eps:
        yield
        return
    check = Problem._check_x0

    def perturbed(self):
        check(self)
        object.__setattr__(self, "x0", self.x0 + eps)

    Problem._check_x0 = perturbed
    yield
    Problem._check_x0 = check


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield
