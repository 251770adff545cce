"""A training run's step checkpoints: written atomically, restored into model and optimiser."""

import torch

from ctrl_world_ros.training.step_checkpoints import (
    restore_training_state, write_step_checkpoint)


def _model_and_optimizer(seed):
    torch.manual_seed(seed)
    model = torch.nn.Linear(3, 2)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model(torch.ones(1, 3)).sum().backward()
    optimizer.step()
    return model, optimizer


def test_a_step_checkpoint_round_trips_and_replaces_a_stale_partial(tmp_path):
    model, optimizer = _model_and_optimizer(0)
    stale = tmp_path / 'checkpoints' / 'step_0000007.partial'
    stale.mkdir(parents=True)
    (stale / 'junk').write_text('left by a killed run')
    saved = []

    def save_model(partial):  # what a trainer's model checkpoint writer does: makes it
        partial.mkdir()
        (partial / 'model.bin').write_bytes(b'weights')
        saved.append(partial.name)

    folder = write_step_checkpoint(tmp_path, 7, model, optimizer, 'state.pt', save_model)
    assert folder == tmp_path / 'checkpoints' / 'step_0000007'
    assert saved == ['step_0000007.partial']
    assert sorted(p.name for p in folder.iterdir()) == ['model.bin', 'state.pt']
    assert not stale.exists()
    other, other_optimizer = _model_and_optimizer(1)
    assert restore_training_state(folder / 'state.pt', other, other_optimizer) == 7
    for mine, theirs in zip(model.parameters(), other.parameters()):
        assert torch.equal(mine, theirs)
    assert (other_optimizer.state_dict()['state'][0]['exp_avg'].tolist()
            == optimizer.state_dict()['state'][0]['exp_avg'].tolist())
