"""Fixtures of the model tests."""

import pytest
import torch


@pytest.fixture(autouse=True, scope='module')
def _one_thread():
    """Run each module on one torch thread, then restore the setting.

    Tiny tensors: a second intra-op thread only adds synchronisation (and stalls badly on
    a busy machine).
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
