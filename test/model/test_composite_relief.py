"""The flange camera's relief: objects of the first frame seen where they stand from a new pose."""

import cv2
import numpy as np

from ctrl_world_ros.model.composite.relief import (bare_reference, reference_relief,
                                                   relief_source)
from ctrl_world_ros.robot.camera import (CameraCalibration, pixel_rays, plane_homography,
                                         project_points)

WIDTH, HEIGHT = 160, 96
BOX_CENTRE = np.array([0.5, 0.1])
BOX_SIZE = 0.05
TABLE, TOP, SIDE = (200, 160, 120), (230, 40, 40), (140, 25, 25)


def _camera(eye, target) -> CameraCalibration:
    """Return a 160 x 96 pinhole camera at ``eye`` looking at ``target`` (base frame, m)."""
    forward = np.asarray(target, float) - np.asarray(eye, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:  # looking straight down
        right = np.array([0.0, -1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = eye
    return CameraCalibration(width=WIDTH, height=HEIGHT, fx=110.0, fy=110.0, cx=79.5,
                             cy=47.5, pose=pose)


def _render(camera: CameraCalibration) -> np.ndarray:
    """Return a ray-cast [H, W, 3] uint8 red box on a beige table (top lit, sides shaded)."""
    rows, cols = np.mgrid[0:HEIGHT, 0:WIDTH]
    origin, directions = pixel_rays(camera, np.stack([cols, rows], -1).astype(float))
    low = np.array([*(BOX_CENTRE - BOX_SIZE / 2), 0.0])
    high = np.array([*(BOX_CENTRE + BOX_SIZE / 2), BOX_SIZE])
    with np.errstate(divide='ignore', invalid='ignore'):
        first = (low - origin) / directions
        second = (high - origin) / directions
    near = np.nanmax(np.minimum(first, second), axis=-1)
    far = np.nanmin(np.maximum(first, second), axis=-1)
    image = np.empty((HEIGHT, WIDTH, 3), np.uint8)
    image[:] = TABLE
    hit = (near <= far) & (far > 0)
    point = origin + near[..., None] * directions
    image[hit] = SIDE
    image[hit & (np.abs(point[..., 2] - BOX_SIZE) < 1e-6)] = TOP
    return image


def _scene():
    """Return the first frame of two fixed cameras and a flange camera far back, and them."""
    cameras = (_camera([0.35, 0.55, 0.45], [0.5, 0.05, 0.0]),
               _camera([0.35, -0.4, 0.45], [0.5, 0.1, 0.0]),
               _camera([0.1, 0.0, 0.4], [0.5, 0.1, 0.0]))
    return np.stack([_render(camera) for camera in cameras]), cameras


def test_the_relief_puts_a_box_top_at_its_height_and_the_table_at_zero():
    images, cameras = _scene()
    relief = reference_relief(images, cameras, (False, False, True), 2)
    top = np.all(images[2] == TOP, axis=-1)
    table = np.all(images[2] == TABLE, axis=-1)
    assert top.sum() > 20
    assert abs(float(np.median(relief[top])) - BOX_SIZE) < 0.008
    assert np.all(relief[table] == 0.0)
    # the sides lie between the table and the top
    side = np.all(images[2] == SIDE, axis=-1)
    assert np.all(relief[side] <= relief[top].max() + 1e-6)
    # without two fixed views there is nothing to tell heights from
    assert reference_relief(images, cameras, (False, True, True), 2) is None


def test_a_moved_flange_camera_sees_the_box_top_where_it_is():
    images, cameras = _scene()
    relief = reference_relief(images, cameras, (False, False, True), 2)
    above = _camera([0.5, 0.1, 0.2], [0.5, 0.1, 0.0])  # right above the box, close
    truth = _render(above)
    grid = np.stack(np.meshgrid(np.arange(WIDTH), np.arange(HEIGHT)), -1).astype(np.float32)
    source, bare = relief_source(above, cameras[2], relief, grid)
    centre, _ = project_points(above, np.array([*BOX_CENTRE, BOX_SIZE]))
    col, row = np.round(centre).astype(int)
    u, v = np.round(source[row, col]).astype(int)
    assert np.all(images[2][v, u] == TOP)  # the top's centre comes from the top
    seen = np.all(truth == TOP, axis=-1)
    shown = np.zeros_like(seen)
    inside = (np.abs(source[..., 0] - 80) < 80) & (np.abs(source[..., 1] - 48) < 48)
    rounded = np.round(source).astype(int)
    shown[inside] = np.all(images[2][rounded[inside][:, 1], rounded[inside][:, 0]] == TOP,
                           axis=-1)
    relief_overlap = (seen & shown).sum() / seen.sum()
    # the table-plane homography flattens the box onto the table: it lands elsewhere
    flat = np.round(_source_of_plane(above, cameras[2], grid)).astype(int)
    flat_inside = (flat[..., 0] >= 0) & (flat[..., 0] < WIDTH) & (flat[..., 1] >= 0) & (
        flat[..., 1] < HEIGHT)
    flat_shown = np.zeros_like(seen)
    flat_shown[flat_inside] = np.all(
        images[2][flat[flat_inside][:, 1], flat[flat_inside][:, 0]] == TOP, axis=-1)
    assert relief_overlap > 0.6
    assert (seen & flat_shown).sum() / seen.sum() < relief_overlap - 0.3
    # where the camera sees the table the first frame hid behind the box: bare
    assert bare.sum() > seen.sum() / 2 and (bare & seen).sum() < 0.02 * seen.sum()


def _source_of_plane(target, reference, grid):
    """Return the table-plane homography's source pixels [H, W, 2] (the flattened warp)."""
    matrix = plane_homography(target, reference)
    points = np.concatenate([grid, np.ones(grid.shape[:2] + (1,), np.float32)], -1) @ matrix.T
    return points[..., :2] / points[..., 2:]


def test_the_bare_reference_inpaints_the_objects_away():
    images, cameras = _scene()
    relief = reference_relief(images, cameras, (False, False, True), 2)
    bare = bare_reference(images[2], relief)

    def red(image):
        return (image[..., 0].astype(int) - image[..., 1]) > 60

    assert red(images[2]).sum() > 100
    assert red(bare).sum() < 0.15 * red(images[2]).sum()
    near = cv2.dilate(red(images[2]).astype(np.uint8), np.ones((11, 11), np.uint8)) > 0
    far = np.all(images[2] == TABLE, axis=-1) & ~near
    assert np.all(bare[far] == images[2][far])  # the table away from the box is kept
