"""Drawing: coloured points with a chosen backend; legends, titles, side-by-side panels, PNGs.

(Re-exported by :mod:`viz.render`, the render stage, where callers import them from.)

``backend``: ``splat`` (numpy/numba z-buffer, always works, applies lens distortion),
``open3d`` (legacy Visualizer on EGL), ``filament`` (Open3D OffscreenRenderer on Vulkan), or
``auto`` — the splat renderer, which is as fast as the others here and exact; name an OpenGL
backend to get its look.

>>> from viz.views import look_at
>>> v = look_at((0, 0, 0), (10, 0, 0), width=40, height=30)
>>> img = render_points(np.array([[10.0, 0, 0]]), np.array([[0, 0, 142]], np.uint8), v, point_size=3)
>>> img.shape, img[15, 20].tolist()
((30, 40, 3), [0, 0, 142])
"""

from __future__ import annotations

import numpy as np

from toolkit.errors import InputError

from .colors import Legend
from .splat import render_splat

BACKENDS = ("auto", "splat", "open3d", "filament")


def available_backends() -> dict[str, str | None]:
    """Backend name -> None if it runs here, else the reason it cannot."""
    from .open3d_render import backend_problem

    return {"splat": None, "open3d": backend_problem("open3d"), "filament": backend_problem("filament")}


def render_points(xyz: np.ndarray, rgb: np.ndarray, view, backend: str = "auto", point_size: float = 2.0,
                  world_size: float | None = None, background=(255, 255, 255)) -> np.ndarray:
    """(h, w, 3) uint8 image of the points seen from ``view``."""
    if backend in ("auto", "splat"):
        return render_splat(xyz, rgb, view, point_size, world_size, background=background).image
    if backend == "open3d":
        from .open3d_render import render_legacy
        return render_legacy(xyz, rgb, view, point_size, background)
    if backend == "filament":
        from .open3d_render import render_filament
        return render_filament(xyz, rgb, view, point_size, background)
    raise InputError("--backend", f"unknown backend {backend!r}", f"use one of {', '.join(BACKENDS)}")


def render_panel(cloud, mode: str, view, backend: str = "auto", point_size: float = 2.0,
                 world_size: float | None = None, background=None, legend: bool = True, title: str | None = None,
                 **color_options) -> np.ndarray:
    """One picture of a :class:`~toolkit.records.PointCloud` in a colour mode, with legend and title.

    ``color_options`` go to :func:`viz.colors.colorize` (``seed``, ``label_field``, ``cluster_names``).
    """
    from .colors import colorize

    rgb, leg = colorize(cloud, mode, **color_options)
    img = render_points(cloud.xyz, rgb, view, backend, point_size, world_size,
                        background=leg.background if background is None else background)
    if legend:
        img = draw_legend(img, leg)
    return draw_title(img, mode if title is None else title)


# -- annotation ---------------------------------------------------------------------------------

_FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX


def _text_size(text: str, scale: float) -> tuple[int, int]:
    import cv2

    (tw, th), base = cv2.getTextSize(text, _FONT, scale, 1)
    return tw, th + base


def draw_legend(image: np.ndarray, legend: Legend, corner: str = "top-right", scale: float | None = None) -> np.ndarray:
    """A copy of ``image`` with ``legend`` drawn in a box in one corner."""
    import cv2

    img = np.ascontiguousarray(image.copy())
    h, w = img.shape[:2]
    scale = scale or float(np.clip(min(h, w) / 900.0, 0.3, 0.8))
    # Shrink the text until the entries fit the image height, then drop the rarest entries.
    n_rows = (1 if legend.title else 0) + len(legend.entries) + (2 if legend.ramp is not None else 0)
    while scale > 0.3 and n_rows * (max(_text_size("Ag", scale)[1], 18 * scale) + 4 * scale) > 0.9 * h:
        scale -= 0.05
    fit = int((0.9 * h) // (max(_text_size("Ag", scale)[1], 18 * scale) + 4 * scale))
    if n_rows > fit and legend.entries:
        keep = max(1, fit - (n_rows - len(legend.entries)) - 1)
        extra = len(legend.entries) - keep
        legend = Legend(legend.title, tuple(legend.entries[:keep]) + ((f"+{extra} more", (255, 255, 255)),),
                        legend.ramp, legend.ramp_labels, legend.background)
    pad = max(3, int(8 * scale))
    sw = max(8, int(18 * scale))                      # swatch size
    lines = [legend.title] if legend.title else []
    widths = [_text_size(t, scale)[0] for t in lines]
    rows = list(legend.entries)
    widths += [sw + pad + _text_size(name, scale)[0] for name, _ in rows]
    ramp_w = 0
    if legend.ramp is not None:
        lo, hi = legend.ramp_labels or ("", "")
        ramp_w = max(int(160 * scale), _text_size(lo, scale)[0] + _text_size(hi, scale)[0] + pad)
        widths.append(ramp_w)
    if not widths:
        return img
    line_h = max(_text_size("Ag", scale)[1], sw) + pad // 2
    box_w = max(widths) + 2 * pad
    n_lines = len(lines) + len(rows) + (2 if legend.ramp is not None else 0)
    box_h = n_lines * line_h + 2 * pad
    box_w, box_h = min(box_w, w), min(box_h, h)
    x0 = w - box_w - pad if "right" in corner else pad
    y0 = pad if "top" in corner else h - box_h - pad
    x0, y0 = max(x0, 0), max(y0, 0)
    region = img[y0:y0 + box_h, x0:x0 + box_w].astype(np.float32)
    img[y0:y0 + box_h, x0:x0 + box_w] = (0.2 * region + 0.8 * 255).astype(np.uint8)
    cv2.rectangle(img, (x0, y0), (x0 + box_w - 1, y0 + box_h - 1), (90, 90, 90), 1)
    y = y0 + pad
    black = (20, 20, 20)
    for t in lines:
        cv2.putText(img, t, (x0 + pad, y + line_h - pad // 2 - 2), _FONT, scale, black, 1, cv2.LINE_AA)
        y += line_h
    for name, col in rows:
        if y + line_h > y0 + box_h:
            break
        cv2.rectangle(img, (x0 + pad, y + 1), (x0 + pad + sw - 1, y + sw), tuple(int(c) for c in col), -1)
        cv2.rectangle(img, (x0 + pad, y + 1), (x0 + pad + sw - 1, y + sw), (60, 60, 60), 1)
        cv2.putText(img, name, (x0 + 2 * pad + sw, y + sw - 2), _FONT, scale, black, 1, cv2.LINE_AA)
        y += line_h
    if legend.ramp is not None and y + 2 * line_h <= y0 + box_h + 1:
        bar = np.repeat(legend.ramp[np.linspace(0, 255, ramp_w).astype(np.intp)][None], sw, axis=0)
        img[y + 1:y + 1 + sw, x0 + pad:x0 + pad + ramp_w] = bar[: max(0, min(sw, h - y - 1)), : max(0, min(ramp_w, w - x0 - pad))]
        y += line_h
        lo, hi = legend.ramp_labels or ("", "")
        cv2.putText(img, lo, (x0 + pad, y + line_h - pad // 2 - 2), _FONT, scale, black, 1, cv2.LINE_AA)
        cv2.putText(img, hi, (x0 + pad + ramp_w - _text_size(hi, scale)[0], y + line_h - pad // 2 - 2),
                    _FONT, scale, black, 1, cv2.LINE_AA)
    return img


def draw_title(image: np.ndarray, title: str, scale: float | None = None) -> np.ndarray:
    """A copy of ``image`` with a title strip at the top-left."""
    import cv2

    if not title:
        return image
    img = np.ascontiguousarray(image.copy())
    h, w = img.shape[:2]
    scale = scale or float(np.clip(min(h, w) / 800.0, 0.4, 0.9))
    tw, th = _text_size(title, scale)
    pad = 4
    img[0:th + 2 * pad, 0:min(w, tw + 2 * pad)] = (255, 255, 255)
    cv2.putText(img, title, (pad, th + pad - 3), _FONT, scale, (20, 20, 20), 1, cv2.LINE_AA)
    return img


def side_by_side(panels: list[np.ndarray], gap: int = 4, color=(255, 255, 255), columns: int | None = None) -> np.ndarray:
    """Tile equally sized panels left to right (``columns`` per row), separated by ``gap`` pixels."""
    if not panels:
        raise InputError("panels", "nothing to tile", "")
    h = max(p.shape[0] for p in panels)
    w = max(p.shape[1] for p in panels)
    cols = columns or len(panels)
    rows = (len(panels) + cols - 1) // cols
    out = np.empty((rows * h + (rows - 1) * gap, cols * w + (cols - 1) * gap, 3), np.uint8)
    out[:] = color
    for i, p in enumerate(panels):
        r, c = divmod(i, cols)
        out[r * (h + gap):r * (h + gap) + p.shape[0], c * (w + gap):c * (w + gap) + p.shape[1]] = p
    return out


def save_png(path, image: np.ndarray, overwrite: bool = True, palette: bool = False) -> None:
    """Write an RGB image as PNG atomically; ``palette`` quantises to 256 colours (for documents)."""
    import cv2

    from toolkit.io.atomic import atomic_path

    if palette:
        from PIL import Image

        from toolkit.labels import CITYSCAPES

        from .colors import CORRECT, FLIPPED, KEPT, REMOVED, REMOVED_GREY, UNKNOWN, VOID_GREY, WRONG
        # The label and decision colours stay exact; the photo and ramps share the other entries.
        fixed = np.unique(np.vstack([CITYSCAPES.colors, [CORRECT, WRONG, UNKNOWN, KEPT, FLIPPED, REMOVED,
                                                         REMOVED_GREY, VOID_GREY, (255, 255, 255)]]), axis=0)
        img = Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8))
        rest = img.quantize(256 - len(fixed), method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
        pal = np.asarray(rest.getpalette()[: 3 * (256 - len(fixed))], dtype=np.uint8).reshape(-1, 3)
        pal_img = Image.new("P", (1, 1))
        pal_img.putpalette(np.vstack([fixed.astype(np.uint8), pal]).ravel().tolist())
        with atomic_path(path, overwrite) as tmp:
            img.quantize(palette=pal_img, dither=Image.Dither.NONE).save(tmp, format="PNG", optimize=True)
        return
    with atomic_path(path, overwrite) as tmp:
        params = [cv2.IMWRITE_PNG_COMPRESSION, 9] if tmp.suffix.lower() == ".png" else []
        ok = cv2.imwrite(str(tmp), np.ascontiguousarray(image[..., ::-1]), params)
        if not ok:
            raise InputError(path, "could not write the PNG", "check the directory is writable and ends in .png")


def benchmark_backends(n_points: int = 1_000_000, width: int = 640, height: int = 480, repeats: int = 3,
                       seed: int = 0) -> dict:
    """Median seconds per frame of each backend that runs here, on ``n_points`` random coloured points.

    The first frame of an OpenGL backend (context start-up) is timed separately as ``first_s``.
    """
    import time

    from .views import look_at

    rng = np.random.default_rng(seed)
    xyz = np.c_[rng.uniform(5, 60, n_points), rng.uniform(-20, 20, n_points), rng.uniform(0, 10, n_points)]
    rgb = rng.integers(0, 256, (n_points, 3)).astype(np.uint8)
    view = look_at((0.0, 0.0, 2.0), (30.0, 0.0, 3.0), width=width, height=height, fov_deg=70)
    out = {"points": n_points, "size": [width, height], "repeats": repeats, "backends": {}}
    for name, problem in available_backends().items():
        if problem:
            out["backends"][name] = {"unavailable": problem}
            continue
        t0 = time.perf_counter()
        img = render_points(xyz, rgb, view, backend=name)
        first = time.perf_counter() - t0
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            img = render_points(xyz, rgb, view, backend=name)
            times.append(time.perf_counter() - t0)
        out["backends"][name] = {"first_s": round(first, 3), "median_s": round(float(np.median(times)), 3),
                                 "points_per_s": round(n_points / float(np.median(times))),
                                 "covered": round(float((img != 255).any(axis=2).mean()), 3)}
    return out
