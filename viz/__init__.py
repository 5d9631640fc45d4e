"""Pictures of labelled point clouds: off-screen renders, overlays on photos, evaluation figures.

``viz`` depends on :mod:`toolkit`, never the reverse. Modules:

* :mod:`viz.views` — viewpoints (camera at an exposure, chase view, bird's-eye, explicit);
* :mod:`viz.colors` — colour modes (Cityscapes labels, clusters, v, intensity, entropy, ...) and legends;
* :mod:`viz.splat` — the numpy/numba z-buffer renderer that works everywhere;
* :mod:`viz.open3d_render` — Open3D's legacy Visualizer (EGL) and Filament OffscreenRenderer;
* :mod:`viz.drawing` — backend choice, legends, titles, side-by-side panels, PNG output;
* :mod:`viz.render` — the render stage ``viz.render.run(inputs, out, RenderOptions(...))`` (lt-render
  and the pipeline): inputs, views, colour modes, overlays, slices, figures; re-exports viz.drawing;
* :mod:`viz.overlay` — points over photos, occlusion decisions, voxel-grid slices, ICP residuals;
* :mod:`viz.figures` — matplotlib figures of an evaluation (confusion matrices, IoU bars, class shares).
"""
