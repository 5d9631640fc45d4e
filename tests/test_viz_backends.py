"""Each render backend that works here draws the known scene with the right colours in the right places.

A backend whose system library is missing is skipped with the reason (the splat backend always runs).
"""

from __future__ import annotations

import numpy as np
import pytest

from test_viz import BUILDING, CAR, CAR_CENTRE, ROAD, WALL_X, color, make_scene, pixel_of, street_view
from viz import colors as vc
from viz.render import available_backends, render_points

BACKENDS = ["splat", "open3d", "filament"]


@pytest.fixture(scope="module")
def scene():
    return make_scene(density=0.5)


def _need(backend):
    problem = available_backends()[backend]
    if problem:
        pytest.skip(problem)


def _close(px, expect, tol=6):
    return np.abs(np.asarray(px, int) - np.asarray(expect, int)).max() <= tol


@pytest.mark.parametrize("backend", BACKENDS)
def test_backend_draws_known_scene(scene, backend):
    _need(backend)
    view = street_view(320, 240)
    rgb, _ = vc.colorize(scene, "label")
    # UTM-sized coordinates: the OpenGL backends must keep their precision (shifted to the eye)
    offset = np.array([550_000.0, 5_800_000.0, 60.0])
    from viz.views import look_at
    far_view = look_at(view.centre + offset, offset + [20.0, 0.0, 1.0], width=320, height=240, fov_deg=70)
    img = render_points(scene.xyz + offset, rgb, far_view, backend=backend, point_size=3)
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    r, c = pixel_of(view, CAR_CENTRE - [1.0, 0, 0])
    assert _close(img[r, c], color(CAR)), img[r, c]
    assert c < 160                                          # world left is image left
    r, c = pixel_of(view, (WALL_X, -6.0, 5.0))
    assert _close(img[r, c], color(BUILDING)), img[r, c]
    r, c = pixel_of(view, (20.0, -3.0, 0.0))
    assert _close(img[r, c], color(ROAD)), img[r, c]
    assert _close(img[2, 2], (255, 255, 255))                  # sky stays background
    top, left = pixel_of(view, (WALL_X, 9.5, 7.5))
    bottom, right = pixel_of(view, (WALL_X, -9.5, 0.5))
    blank = (img[top:bottom, left:right] == 255).all(axis=2)
    assert blank.mean() < 0.01                                 # nothing blank on the wall


@pytest.mark.parametrize("backend", ["open3d", "filament"])
def test_backend_agrees_with_splat(scene, backend):
    _need(backend)
    view = street_view(200, 150)
    rgb, _ = vc.colorize(scene, "label")
    ref = render_points(scene.xyz, rgb, view, backend="splat", point_size=3)
    img = render_points(scene.xyz, rgb, view, backend=backend, point_size=3)
    differ = np.abs(img.astype(int) - ref.astype(int)).max(axis=2) > 30
    # Where points are dense (the wall, the car, the far road) the pictures agree up to object
    # edges; on the sparse near road, point-size conventions differ between renderers.
    dense_rows, _ = pixel_of(view, (15.0, 0.0, 0.0))
    assert differ[:dense_rows].mean() < 0.03, differ[:dense_rows].mean()


def test_unknown_backend():
    from toolkit.errors import InputError
    with pytest.raises(InputError, match="unknown backend"):
        render_points(np.zeros((1, 3)), np.zeros((1, 3), np.uint8), street_view(), backend="vtk")
