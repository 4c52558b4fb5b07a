import pytest

from helpers import SmokePipelines

try:  # small models: one thread avoids oversubscription on the 2-core CI machine
    import torch

    torch.set_num_threads(1)
except ImportError:
    pass


@pytest.fixture(scope="session")
def smoke(tmp_path_factory):
    """The one smoke pipeline (generate, fit, evaluate, export) per benchmark and kind,
    shared by every test module that needs a trained or exported model."""
    return SmokePipelines(tmp_path_factory.mktemp("smoke"))
