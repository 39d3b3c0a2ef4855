import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))  # tests/reference.py


import pytest  # noqa: E402


@pytest.fixture()
def one_thread():
    """One torch intra-op thread: on 2 shared, loaded cores two threads made small ops many times slower."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def one_thread_module():
    """``one_thread`` for a whole module (its module-scoped fixtures train small models too)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture()
def torchrun_one_rank(monkeypatch):
    """The environment torchrun gives a run of one process (a free loopback port for the gloo group)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for k, v in {"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "RANK": "0", "WORLD_SIZE": "1",
                 "LOCAL_RANK": "0"}.items():
        monkeypatch.setenv(k, v)
