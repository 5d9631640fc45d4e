"""Off-screen renders through Open3D, with no display and no GPU.

Two paths (see ``../shared/guides/machine.md`` for what each needs and costs):

* ``open3d`` — the legacy :class:`open3d.visualization.Visualizer` with ``create_window(visible=False)``;
  without a display Open3D falls back to an EGL context on Mesa's software OpenGL. Needs the Debian
  packages ``libegl1 libegl-mesa0 libgl1-mesa-dri libgles2`` (and ``libusb-1.0-0`` for ``import open3d``).
* ``filament`` — :class:`open3d.visualization.rendering.OffscreenRenderer`, Open3D's physically based
  renderer, on Mesa's software Vulkan. Needs ``libvulkan1 mesa-vulkan-drivers``. Post-processing is
  switched off, otherwise tone mapping washes the label colours out.

Both draw unlit points in exactly the colours given, from the same :class:`viz.views.View` as the
splat renderer (an undistorted pinhole: OpenGL cannot apply lens distortion). Coordinates are
shifted to the camera centre before they reach the GPU so that UTM-sized numbers keep their
precision in float32. :func:`backend_problem` says, without crashing, why a backend cannot run.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes.util
import glob
import os

import numpy as np

from toolkit.errors import InputError


class BackendUnavailable(InputError):
    """A render backend cannot run here; the message names the missing library and the fix."""


_DEB_EGL = "libegl1 libegl-mesa0 libgl1-mesa-dri libgles2"
_DEB_VULKAN = "libvulkan1 mesa-vulkan-drivers"
_cache: dict = {}


def _open3d():
    try:
        import open3d as o3d
    except ImportError as exc:
        msg = str(exc)
        hint = ("install the Debian package libusb-1.0-0" if "libusb" in msg
                else "pip install 'lidar-label-transfer[open3d]' (open3d-cpu)")
        raise BackendUnavailable("open3d", f"cannot import open3d ({msg.splitlines()[0][:120]})", hint) from None
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)   # its EGL fallback notes are not news
    return o3d


def backend_problem(name: str) -> str | None:
    """None if ``name`` ('open3d' or 'filament') can render here, else the reason (one line)."""
    try:
        _open3d()
    except BackendUnavailable as exc:
        return exc.line()
    if name == "open3d":
        if not ctypes.util.find_library("EGL"):
            return f"open3d: needs Mesa EGL (libEGL.so.1 not found); install the Debian packages {_DEB_EGL}"
        if not glob.glob("/usr/lib/*/dri/swrast_dri.so") and not glob.glob("/usr/lib/*/dri/*_dri.so") \
                and not glob.glob("/usr/lib/dri/*_dri.so"):
            return f"open3d: needs a Mesa OpenGL driver (no *_dri.so found); install the Debian package libgl1-mesa-dri"
        return None
    if name == "filament":
        if not ctypes.util.find_library("vulkan"):
            return f"filament: needs Vulkan (libvulkan.so.1 not found); install the Debian packages {_DEB_VULKAN}"
        icds = [p for d in ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d") for p in glob.glob(f"{d}/*.json")]
        if not icds:
            return f"filament: no Vulkan driver (no ICD in /usr/share/vulkan/icd.d); install the Debian package mesa-vulkan-drivers"
        return None
    return f"{name}: not an Open3D backend"


def _require(name: str) -> None:
    problem = backend_problem(name)
    if problem:
        where, _, rest = problem.partition(": ")
        what, _, fix = rest.partition("; ")
        raise BackendUnavailable(f"--backend {where}", what, fix or "use --backend splat")


def _release_renderers() -> None:
    """Destroy cached Filament renderers before interpreter teardown (else Filament aborts at exit)."""
    import gc

    for key in [k for k in _cache if isinstance(k, tuple) and k[0] == "filament"]:
        renderer = _cache.pop(key)
        try:
            renderer.scene.clear_geometry()
        except Exception:  # pragma: no cover - best effort at exit
            pass
        del renderer
    gc.collect()


atexit.register(_release_renderers)


@contextlib.contextmanager
def _stdout_to_stderr():
    """Filament's engine logs to the C-level stdout; keep stdout for the tools' own output."""
    import sys

    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError):       # no real file descriptor (e.g. captured): nothing to protect
        yield
        return
    try:
        os.dup2(2, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _point_cloud(o3d, xyz: np.ndarray, rgb: np.ndarray, origin: np.ndarray):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, dtype=np.float64) - origin))
    pcd.colors = o3d.utility.Vector3dVector(np.asarray(rgb, dtype=np.float64) / 255.0)
    return pcd


def _shifted_extrinsic(view, origin: np.ndarray) -> np.ndarray:
    """world->camera for points already shifted by ``origin``."""
    T = view.world_to_camera()
    T = T.copy()
    T[:3, 3] = T[:3, 3] + T[:3, :3] @ origin
    return T


def render_legacy(xyz: np.ndarray, rgb: np.ndarray, view, point_size: float = 2.0,
                  background=(255, 255, 255)) -> np.ndarray:
    """(h, w, 3) uint8 through the legacy Visualizer on EGL."""
    _require("open3d")
    if _cache.get("filament_started"):
        # Once Filament has set GLFW up headless in this process, the legacy Visualizer cannot get
        # an EGL window any more: render in a fresh process instead.
        import concurrent.futures
        import multiprocessing

        with concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
            return pool.submit(_render_legacy_here, np.asarray(xyz), np.asarray(rgb), view, point_size,
                               tuple(background)).result()
    return _render_legacy_here(xyz, rgb, view, point_size, background)


def _render_legacy_here(xyz, rgb, view, point_size, background) -> np.ndarray:
    o3d = _open3d()
    w, h = view.width, view.height
    key = ("legacy", w, h)
    vis = _cache.get(key)
    if vis is None:
        # GLFW looks for XDG_RUNTIME_DIR before it falls back to EGL; an unset one only prints noise.
        os.environ.setdefault("XDG_RUNTIME_DIR", "/tmp")
        vis = o3d.visualization.Visualizer()
        if not vis.create_window(visible=False, width=w, height=h):
            raise BackendUnavailable("--backend open3d", "Open3D could not create an off-screen EGL context",
                                     f"install the Debian packages {_DEB_EGL}, or use --backend splat")
        _cache[key] = vis
    vis.clear_geometries()
    origin = view.centre
    vis.add_geometry(_point_cloud(o3d, xyz, rgb, origin), reset_bounding_box=True)
    opt = vis.get_render_option()
    opt.point_size = float(max(1.0, point_size))
    opt.background_color = np.asarray(background, dtype=np.float64) / 255.0
    opt.light_on = False
    ctr = vis.get_view_control()
    params = o3d.camera.PinholeCameraParameters()
    c = view.camera
    params.intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, c.fx, c.fy, c.cx, c.cy)
    params.extrinsic = _shifted_extrinsic(view, origin)
    ctr.set_constant_z_near(0.05)
    ctr.set_constant_z_far(1e5)
    if not ctr.convert_from_pinhole_camera_parameters(params, allow_arbitrary=True):
        raise InputError("view", "Open3D refused the camera parameters", "use --backend splat for this view")
    # capture_screen_float_buffer(do_render=True) draws the frame itself; update_renderer() first
    # would draw it twice.
    img = np.asarray(vis.capture_screen_float_buffer(do_render=True))
    return (np.clip(img, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)


def render_filament(xyz: np.ndarray, rgb: np.ndarray, view, point_size: float = 2.0,
                    background=(255, 255, 255)) -> np.ndarray:
    """(h, w, 3) uint8 through Filament's OffscreenRenderer (unlit points, no post-processing)."""
    _require("filament")
    o3d = _open3d()
    rendering = o3d.visualization.rendering
    w, h = view.width, view.height
    key = ("filament", w, h)
    renderer = _cache.get(key)
    if renderer is None:
        # Two live OffscreenRenderers make Filament abort the process at exit: keep one.
        _release_renderers()
        _cache["filament_started"] = True
        try:
            with _stdout_to_stderr():
                renderer = rendering.OffscreenRenderer(w, h)
        except RuntimeError as exc:
            raise BackendUnavailable("--backend filament", f"Open3D could not start Filament ({exc})",
                                     f"install the Debian packages {_DEB_VULKAN}, or use --backend splat") from None
        _cache[key] = renderer
        _cache["filament_started"] = True
    scene = renderer.scene
    scene.clear_geometry()
    scene.set_background(list(np.asarray(background, dtype=np.float64) / 255.0) + [1.0])
    scene.view.set_post_processing(False)
    mat = rendering.MaterialRecord()
    mat.shader = "defaultUnlit"
    mat.point_size = float(max(1.0, point_size))
    origin = view.centre
    scene.add_geometry("points", _point_cloud(o3d, xyz, rgb, origin), mat)
    c = view.camera
    K = np.array([[c.fx, 0.0, c.cx], [0.0, c.fy, c.cy], [0.0, 0.0, 1.0]])
    renderer.setup_camera(K, _shifted_extrinsic(view, origin), w, h)
    try:
        with _stdout_to_stderr():
            img = np.asarray(renderer.render_to_image())
    finally:
        # Filament aborts the process at exit if a material is still bound to geometry.
        scene.clear_geometry()
    return np.ascontiguousarray(img[..., :3]).astype(np.uint8)
