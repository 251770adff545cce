"""The held object as a layer of its own: found at the grasp point, carried, let go."""

import numpy as np
import pytest

from ctrl_world_ros.model.composite.grasp_fit import fits_between_fingers
from ctrl_world_ros.model.composite.held_object import find_held_object, HeldObjectLayer
from ctrl_world_ros.robot.camera import project_points

TABLE = (180, 140, 100)
BLOCK = (30, 80, 200)


def _table_with_block(rig, point, views=3, height=96, width=160):
    """Return a plain table memory [V, H, W, 3] with a 3x3 block at ``point`` in fixed views."""
    memory = np.empty((views, height, width, 3), np.uint8)
    memory[:] = TABLE
    painted = np.zeros((views, height, width), bool)
    for view, camera in enumerate(rig.cameras):
        if rig.on_flange[view]:
            continue
        u, v = np.round(project_points(camera, point)[0]).astype(int)
        painted[view, v - 1:v + 2, u - 1:u + 2] = True
    memory[painted] = BLOCK
    return memory, painted


def test_the_object_at_the_grasp_point_is_found_and_cleared_from_the_memory(scene):
    rig, point, flange = scene
    memory, painted = _table_with_block(rig, point)
    valid = np.ones(memory.shape[:3], bool)
    held, cleared = find_held_object(memory, valid, rig.at(flange), rig.on_flange, point)
    assert held is not None
    assert np.array_equal(held.mask, painted)
    assert np.array_equal(held.colour, BLOCK)
    assert held.rest_height == pytest.approx(point[2])
    assert np.abs(cleared.astype(int) - TABLE).max() <= 2  # the table behind it, edges too
    # nothing there (or nothing remembered there): the grasp missed
    empty = np.empty_like(memory)
    empty[:] = TABLE
    assert find_held_object(empty, valid, rig.at(flange), rig.on_flange, point)[0] is None
    unseen = find_held_object(memory, np.zeros_like(valid), rig.at(flange), rig.on_flange,
                              point)
    assert unseen[0] is None and unseen[1] is memory


def test_the_objects_shaded_face_goes_with_it_and_leaves_no_ghost(scene):
    """A yellow block's face in shade is nearer the table's RGB than the lit top's."""
    rig, point, flange = scene
    memory, painted = _table_with_block(rig, point)
    top = np.array([220, 220, 30])
    shade = (top * 0.6).astype(np.uint8)  # the same chromaticity, darker
    assert np.linalg.norm(shade - np.asarray(TABLE)) < np.linalg.norm(shade - top)
    face = np.roll(painted, 2, axis=1) & ~painted  # two columns beside the top
    memory[painted] = top
    memory[face] = shade
    held, cleared = find_held_object(memory, np.ones(memory.shape[:3], bool),
                                     rig.at(flange), rig.on_flange, point)
    assert np.array_equal(held.mask, painted | face)
    assert np.abs(cleared.astype(int) - TABLE).max() <= 2  # no ghost of the face left


def test_a_held_object_moves_with_the_grasp_point_and_comes_to_rest_below_it(scene):
    rig, point, flange = scene
    memory, painted = _table_with_block(rig, point)
    held, cleared = find_held_object(memory, np.ones(memory.shape[:3], bool),
                                     rig.at(flange), rig.on_flange, point)
    layer = HeldObjectLayer(rig.on_flange)
    layer.grasp(held)
    lifted = point + np.array([0.0, 0.0, 0.12])
    lifted_flange = flange.copy()
    lifted_flange[2, 3] += 0.12
    frame = memory.copy()
    no_arm = np.zeros(memory.shape[:3], bool)
    drawn = layer.draw(frame, cleared, no_arm, rig.at(lifted_flange), lifted, released=False)
    for view in (0, 1):
        offset = np.round(project_points(rig.cameras[view], lifted)[0]
                          - project_points(rig.cameras[view], point)[0]).astype(int)
        assert np.abs(offset).max() >= 2  # the lift moves the object in this view
        moved = np.roll(np.roll(painted[view], offset[1], axis=0), offset[0], axis=1)
        assert np.array_equal(drawn[view], moved)
        assert np.all(frame[view][moved] == BLOCK)
        left = painted[view] & ~moved
        assert np.array_equal(frame[view][left], cleared[view][left])  # where it was
    assert drawn[2].any() and np.all(frame[2][drawn[2]] == BLOCK)  # the wrist's cube
    # what the arm covered when the object left is cleared once the arm is gone
    layer.grasp(held)
    covering = np.zeros_like(no_arm)
    covering[0] = painted[0]
    frame = memory.copy()
    layer.draw(frame, cleared, covering, rig.at(lifted_flange), lifted, released=False)
    assert np.all(frame[0][painted[0] & ~drawn[0]] == BLOCK)  # behind the arm: untouched
    layer.draw(frame, cleared, no_arm, rig.at(lifted_flange), lifted, released=False)
    assert np.array_equal(frame[0][painted[0] & ~drawn[0]], cleared[0][painted[0] & ~drawn[0]])
    # let go above where it was grasped: it rests where it was
    cube = drawn[2]
    frame = cleared.copy()
    frame[2][cube] = BLOCK
    rest = layer.draw(frame, cleared, no_arm, rig.at(lifted_flange), lifted, released=True)
    assert np.array_equal(rest[:2], painted[:2]) and not rest[2].any()
    assert np.array_equal(frame[2], cleared[2])  # the wrist sees what is below the fingers
    assert layer.held is None
    later = cleared.copy()
    assert np.array_equal(layer.draw(later, cleared, no_arm, rig.at(flange), point, False),
                          rest)  # the later frames show it there, but for the arm
    assert np.all(later[rest] == BLOCK)
    arm = np.zeros_like(no_arm)
    arm[0][rest[0]] = True
    assert not layer.draw(cleared.copy(), cleared, arm, rig.at(flange), point, False)[0].any()
    layer.grasp(None)  # a new grasp (here a missed one) forgets it
    assert not layer.draw(cleared.copy(), cleared, no_arm, rig.at(flange), point, False).any()


def test_the_whole_object_is_found_but_not_what_touches_it(scene):
    rig, point, flange = scene
    memory, _ = _table_with_block(rig, point)
    u, v = np.round(project_points(rig.cameras[0], point)[0]).astype(int)
    bar = np.zeros(memory.shape[1:3], bool)
    bar[v - 5:v + 2, u - 1:u + 2] = True  # reaches beyond the search disk
    memory[0][bar] = BLOCK
    memory[0][v - 5:v + 2, u + 2:u + 6] = (235, 235, 235)  # a white bowl right beside it
    held, cleared = find_held_object(memory, np.ones(memory.shape[:3], bool),
                                     rig.at(flange), rig.on_flange, point)
    assert np.array_equal(held.mask[0], bar)
    assert np.all(cleared[0][v - 5:v + 2, u + 3:u + 6] == 235)  # the bowl stays


def _lowered(scene):
    """Return (rig, grasp point, flange) with the hand lowered to 7 cm above the table."""
    rig, point, flange = scene
    low = flange.copy()
    low[2, 3] -= point[2] - 0.07
    return rig, point - np.array([0.0, 0.0, point[2] - 0.07]), low


def test_a_finger_coming_down_on_the_object_grasps_nothing(scene):
    rig, point, flange = _lowered(scene)
    closing, pads = flange[:3, 1], flange[:3, 0]  # the fingers' axis, the pads' axis
    # wholly between the fingers and facing the pads: grasped; a finger on it: not
    assert fits_between_fingers(0.01 * closing, closing, pads, 0.04, 0.0425)
    assert not fits_between_fingers(0.03 * closing, closing, pads, 0.04, 0.0425)
    assert not fits_between_fingers(0.01 * closing, closing, pads, 0.04, 0.02)  # half shut
    assert fits_between_fingers(0.025 * pads, closing, pads, 0.04, 0.0425)
    assert not fits_between_fingers(0.035 * pads, closing, pads, 0.04, 0.0425)  # beside
    cameras = rig.at(flange)
    valid = np.ones((3, 96, 160), bool)
    beside, _ = _table_with_block(rig, point + 0.036 * closing)
    assert find_held_object(beside, valid, cameras, rig.on_flange, point)[0] is not None
    missed, kept = find_held_object(beside, valid, cameras, rig.on_flange, point, flange)
    assert not missed.grasped and kept is beside  # it stays in the memory
    # the layer leaves it in the fixed views; the wrist sees it stay below the fingers
    layer = HeldObjectLayer(rig.on_flange)
    layer.grasp(missed)
    assert layer.held is None and layer.closed
    frame = beside.copy()
    frame[2, 40:60, 70:90] = BLOCK  # the wrist frame shows it between the fingers
    static = np.empty_like(frame)
    static[:] = TABLE
    no_arm = np.zeros(valid.shape, bool)
    drawn = layer.draw(frame, static, no_arm, cameras, point, released=False)
    assert np.array_equal(frame[:2], beside[:2]) and not drawn[:2].any()
    assert drawn[2, 40:60, 70:90].all() and np.all(frame[2] == TABLE)
    layer.draw(frame, static, no_arm, cameras, point, released=True)  # the gripper opens
    assert layer.idle


def test_a_grasped_object_is_carried_centred_between_the_fingers(scene):
    rig, point, flange = _lowered(scene)
    closing = flange[:3, 1]
    off_centre = point + 0.02 * closing
    memory, painted = _table_with_block(rig, off_centre)
    cameras = rig.at(flange)
    held, cleared = find_held_object(memory, np.ones(memory.shape[:3], bool), cameras,
                                     rig.on_flange, point, flange)
    assert held is not None
    layer = HeldObjectLayer(rig.on_flange)
    layer.grasp(held)
    frame = memory.copy()
    no_arm = np.zeros(memory.shape[:3], bool)
    drawn = layer.draw(frame, cleared, no_arm, cameras, point, released=False)
    before, after = [], []
    for view in (0, 1):
        grasp_pixel = project_points(cameras[view], point)[0]
        for mask, distances in ((painted[view], before), (drawn[view], after)):
            rows, cols = np.nonzero(mask)
            distances.append(np.abs([cols.mean(), rows.mean()] - grasp_pixel).max())
        assert drawn[view].sum() == painted[view].sum()  # the same pixels, moved
    # off the grasp point, then on it to the pixel (the layer moves whole pixels)
    assert max(after) <= 1.0 and sum(after) <= sum(before) - 1.0
