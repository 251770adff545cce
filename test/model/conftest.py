"""Fixtures of the model tests."""

from dataclasses import replace

import pytest
import torch

from ctrl_world_ros.model.composite.config import get_composite_config
from ctrl_world_ros.model.composite.model import CompositeWorldModel
from ctrl_world_ros.model.shipped import SIM_START
from ctrl_world_ros.robot.arm_geometry import ArmRenderer
from ctrl_world_ros.rollout.initial_observation import from_episode_bag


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


@pytest.fixture(scope='module')
def start():
    """Return the shipped simulator start frame (with its calibration) at the tiny size."""
    config = get_composite_config('composite_tiny')
    return from_episode_bag(SIM_START).resized(config.view_height, config.view_width)


@pytest.fixture
def tiny_model():
    """Return a factory of seeded random composite_tiny models (config fields as keywords)."""
    def build(**fields) -> CompositeWorldModel:
        torch.manual_seed(0)
        return CompositeWorldModel(replace(get_composite_config('composite_tiny'),
                                           **fields)).eval()
    return build


@pytest.fixture(scope='module')
def scene():
    """Return (rig, grasp point, flange pose) of the start frame's arm at the model size."""
    start = from_episode_bag(SIM_START).resized(96, 160)
    renderer = ArmRenderer()
    flange = renderer.link_poses(start.joint_position[None])[0][renderer.flange_index]
    return start.calibration, renderer.tcp_point(flange), flange
