"""Where a let-go object comes to rest: the surface the two fixed views agree on."""

import numpy as np

from ctrl_world_ros.model.composite.support import support_height, SUPPORT_STEP
from ctrl_world_ros.robot.camera import project_points

TABLE = (180, 140, 100)


def test_a_let_go_object_lands_on_the_surface_both_views_agree_on(scene):
    rig, point, flange = scene
    memory = np.empty((3, 96, 160, 3), np.uint8)
    memory[:] = TABLE  # a plain table: the views agree at its height
    valid = np.ones(memory.shape[:3], bool)
    cameras = rig.at(flange)
    xy = point[:2]
    size = 0.04
    assert support_height(memory, valid, cameras, rig.on_flange, xy, 0.1, size) == 0.0
    # the views see different things everywhere but at a surface 5 cm up
    memory = np.random.default_rng(0).integers(0, 256, memory.shape, np.uint8)
    offsets = np.linspace(-size / 4, size / 4, 5)
    for dx in offsets:
        for dy in offsets:
            point = np.array([xy[0] + dx, xy[1] + dy, 0.05])
            (u0, v0), (u1, v1) = (np.round(project_points(cameras[view], point)[0]).astype(
                int) for view in (0, 1))
            memory[1, v1, u1] = memory[0, v0, u0]
    landed = support_height(memory, valid, cameras, rig.on_flange, xy, 0.1, size)
    assert abs(landed - 0.05) <= SUPPORT_STEP + 1e-9
    assert support_height(memory, valid, cameras, rig.on_flange, xy, 0.02, size) <= 0.02


def _box_views(rig, cameras, centre, edge, sides, top, views=3, height=96, width=160):
    """Return a table memory [V, H, W, 3] showing a box on the table (z-buffered).

    The box stands on the table at ``centre`` [2] (m), ``edge`` m on a side; its four sides
    are painted ``sides``, its top ``top``.
    """
    memory = np.empty((views, height, width, 3), np.uint8)
    memory[:] = TABLE
    half = edge / 2.0
    steps = np.linspace(-half, half, 80)
    a, b = (grid.ravel() for grid in np.meshgrid(steps, steps))
    lift = (b + half)  # a side's height above the table
    faces = [(np.stack([a, b, np.full_like(a, edge)], -1), top)]
    for axis in (0, 1):
        for sign in (-half, half):
            points = np.stack([a, a, lift], -1)
            points[:, axis] = sign
            faces.append((points, sides))
    for view, camera in enumerate(cameras):
        if rig.on_flange[view]:
            continue
        depth_buffer = np.full((height, width), np.inf)
        for points, colour in faces:
            world = points + np.array([centre[0], centre[1], 0.0])
            uv, depth = project_points(camera, world)
            uv = np.round(uv).astype(int)
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (
                uv[:, 1] < height)
            for (u, v), d in zip(uv[inside], depth[inside]):
                if d < depth_buffer[v, u]:
                    depth_buffer[v, u] = d
                    memory[view, v, u] = colour
    return memory


def test_a_block_let_go_just_above_another_lands_on_its_top(scene):
    rig, point, flange = scene
    cameras = rig.at(flange)
    xy = point[:2]
    edge, size = 0.05, 0.04
    memory = _box_views(rig, cameras, xy, edge, sides=(20, 60, 150), top=(40, 100, 240))
    valid = np.ones(memory.shape[:3], bool)
    # let go with its bottom 1.2 cm above the box: it lands on the top, not the table
    landed = support_height(memory, valid, cameras, rig.on_flange, xy, edge + 0.012, size)
    assert abs(landed - edge) <= SUPPORT_STEP + 1e-9
    # its bottom estimated from the grasp a few mm below the top: it still lands there,
    # no higher than it was let go
    landed = support_height(memory, valid, cameras, rig.on_flange, xy, edge - 0.004, size)
    assert edge - 0.004 - SUPPORT_STEP - 1e-9 <= landed <= edge - 0.004
    # let go high above it, the search keeps to the lowest surface the views agree on
    assert support_height(memory, valid, cameras, rig.on_flange, xy, 0.15, size) < edge


def _grid_pixels(camera, xy, size, level):
    """Return [25, 2] int the pixels (u, v) of the search's grid at ``level`` m."""
    offsets = np.linspace(-size / 4, size / 4, 5)
    grid = np.stack(np.meshgrid(offsets, offsets), axis=-1).reshape(-1, 2) + xy
    points = np.concatenate([grid, np.full((len(grid), 1), level)], axis=1)
    return np.round(project_points(camera, points)[0]).astype(int)


def test_a_view_that_cannot_tell_the_heights_apart_drops_the_object_to_the_table(scene):
    """A white bowl's inside: one view clipped to white, the other shaded, a bright band."""
    rig, point, flange = scene
    cameras = rig.at(flange)
    xy, size = point[:2], 0.04
    memory = np.empty((3, 96, 160, 3), np.uint8)
    memory[0] = 255  # clipped: alike at every height
    memory[1] = 180  # the far view's shaded inside ...
    for u, v in _grid_pixels(cameras[1], xy, size, 0.03):
        memory[1, v, u] = 250  # ... and a lit band it sees at 3 cm
    valid = np.ones(memory.shape[:3], bool)
    assert support_height(memory, valid, cameras, rig.on_flange, xy, 0.06, size) == 0.0
    # the first view seeing a top at 3 cm unlike the heights below it: a surface there
    for u, v in _grid_pixels(cameras[0], xy, size, 0.03):
        memory[0, v, u] = 250
    landed = support_height(memory, valid, cameras, rig.on_flange, xy, 0.06, size)
    assert abs(landed - 0.03) <= SUPPORT_STEP + 1e-9


def test_views_that_agree_at_no_height_drop_the_object_to_the_table(scene):
    rig, point, flange = scene
    memory = np.random.default_rng(1).integers(0, 256, (3, 96, 160, 3), np.uint8)
    valid = np.ones(memory.shape[:3], bool)
    assert support_height(memory, valid, rig.at(flange), rig.on_flange, point[:2], 0.08,
                          0.04) == 0.0


SMALL_BLOCK = 0.04
"""Edge of the simulator's small block, m."""

BLUE_SIDES = (20, 60, 150)


def _small_block_lit_and_shaded(rig, cameras, xy):
    """Return a memory [3, 96, 160, 3]: a small blue block, its top lit in one view, shaded in one.

    A 4 cm block's top is a pixel or two at the model size and blends with its edges, so
    the views disagree on it (the same chromaticity, other brightness).
    """
    memory = _box_views(rig, cameras, xy, SMALL_BLOCK, sides=BLUE_SIDES, top=(40, 100, 240))
    memory[1] = _box_views(rig, cameras, xy, SMALL_BLOCK, sides=BLUE_SIDES, top=(16, 40, 96))[1]
    return memory


def test_a_block_whose_small_top_the_views_disagree_on_still_carries_one_let_go_on_it(scene):
    rig, point, flange = scene
    cameras = rig.at(flange)
    xy, edge, size = point[:2], SMALL_BLOCK, 0.04
    memory = _small_block_lit_and_shaded(rig, cameras, xy)
    valid = np.ones(memory.shape[:3], bool)
    for above in (0.012, 0.02):  # it lands within 1 cm of the top (the hull reaches higher)
        landed = support_height(memory, valid, cameras, rig.on_flange, xy, edge + above, size)
        assert abs(landed - edge) <= 0.01 + 1e-9 and landed < edge + above
    assert support_height(memory, valid, cameras, rig.on_flange, xy, edge - 0.004,
                          size) <= edge - 0.004
    # where the memory holds none of the block, no solid is seen under the object
    valid[:] = False
    assert support_height(memory, valid, cameras, rig.on_flange, xy, edge + 0.012, size) == 0.0


def test_a_solid_whose_colour_spreads_wide_about_it_is_no_block_under_the_object(scene):
    """A bowl or a towel: its colour all about the footprint; its hull is not a block's."""
    rig, point, flange = scene
    cameras = rig.at(flange)
    xy, edge, size = point[:2], SMALL_BLOCK, 0.04
    memory = _small_block_lit_and_shaded(rig, cameras, xy)
    valid = np.ones(memory.shape[:3], bool)
    for angle in np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False):
        ring = xy + 0.06 * np.array([np.cos(angle), np.sin(angle)])  # 6 cm out
        for view in (0, 1):
            (u, v), = _grid_pixels(cameras[view], ring, 0.0, edge / 2)[:1]  # half-way up
            memory[view, v, u] = BLUE_SIDES
    assert support_height(memory, valid, cameras, rig.on_flange, xy, edge + 0.012, size) == 0.0
