import os

# Headless MuJoCo rendering; must be set before mujoco is imported anywhere.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="session")
def _torch_threads():
    # Tests run on 2 cores, often beside other processes: one torch thread keeps them predictable.
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    yield
