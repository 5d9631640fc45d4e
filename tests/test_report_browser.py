"""The report in a real browser: headless Chromium (Debian's ``chromium``; ``make browser``
installs it as root) loads report.html from disk with no network, and we check what a person
would see — the 3-D view drawn, no script error, the picked point's histogram, a screenshot
whose view region holds the points in their label colours.

Skips with the reason when the chromium binary is absent.
"""

import html
import json
import os
import re
import shutil
import subprocess

import numpy as np
import pytest

from _report_scene import write_street

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="Debian chromium is not installed "
                                "(`make browser` installs it as root; `make test-browser` runs this test)")
# The flags of a headless run on a machine without display, GPU or network (software WebGL).
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--enable-unsafe-swiftshader", "--hide-scrollbars"]
WIDTH = 1400


def load_in_chromium(url: str, tmp_path, height: int = 1200) -> tuple[str, str, np.ndarray]:
    """(DOM after the scripts ran, Chromium's log, screenshot as (h, w, 3) uint8) of one page load."""
    import cv2

    shot = tmp_path / "screenshot.png"
    cmd = [CHROMIUM, *FLAGS, f"--user-data-dir={tmp_path / 'profile'}", "--enable-logging=stderr", "--v=0",
           f"--window-size={WIDTH},{height}", "--virtual-time-budget=20000", f"--screenshot={shot}", "--dump-dom", url]
    # A guard against a hung browser only; the test asserts nothing about time.
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=dict(os.environ, LANG="C"))
    assert done.returncode == 0, done.stderr[-2000:]
    img = cv2.imread(str(shot))
    assert img is not None, f"no screenshot at {shot}: {done.stderr[-1000:]}"
    return done.stdout, done.stderr, img[:, :, ::-1]


def test_report_3d_view_in_headless_chromium(tmp_path):
    from viz.pipeline_report import build_report

    out = tmp_path / "out"
    write_street(out / "08_clean" / "points", n=8000)
    html_path, _ = build_report(out / "12_report", {"clean": out / "08_clean"},
                                {"out_dir": str(out), "seed": 0, "report": {"view_points": 4000}})
    dom, log, img = load_in_chromium(html_path.as_uri() + "#cloud3d-point=7", tmp_path)

    # Initialised: plotly drew the graph (its container and WebGL canvas) and our script finished.
    view = re.search(r"<div id=\"cloud3d\"[^>]*>", dom)
    assert view, "the 3-D view's div is missing"
    tag = view.group(0)
    assert "js-plotly-plot" in tag and 'data-ready="1"' in tag, tag
    assert "gl-container" in dom and "<canvas" in dom
    # No script error: the page's own catcher (window errors, rejections, console.error) and the log.
    errors = re.search(r"data-errors=\"([^\"]*)\"", dom)
    assert errors is None, html.unescape(errors.group(1))
    console = [line for line in log.splitlines() if "CONSOLE" in line]
    assert not [line for line in console if re.search(r"Uncaught|Error|error:", line)], console
    # The point named in the URL is described, with its label histogram drawn as a bar chart.
    assert re.search(r"<b>point 7</b> \([\d.]+, [\d.]+, [\d.]+ m\)", dom)
    hist = dom[dom.index("class=\"c3-hist"):]
    assert "main-svg" in hist[:20000] and "label histogram (votes)" in hist[:20000]
    # Six colourings, the first one on.
    buttons = re.findall(r"<button type=\"button\"(?: class=\"(on)?\")?>([^<]+)</button>", dom)
    assert [b[1] for b in buttons] == ["majority label", "cleaned label", "cluster", "v (recurrence)",
                                       "ground truth", "error"] and buttons[0][0]

    # The screenshot: the view's region is not blank and shows the points in label colours.
    x, y, w, h = (int(v) for v in re.search(r"data-rect=\"([\d,]+)\"", tag).group(1).split(","))
    assert w > 600 and h > 400 and x + w <= WIDTH
    region = img[y:min(y + h, img.shape[0]), x:x + w].astype(int)
    assert region.size and region.std() > 20, region.std()
    road, building = np.array([128, 64, 128]), np.array([70, 70, 70])
    for colour, name in ((road, "road"), (building, "building")):
        near = (np.abs(region - colour).max(axis=2) <= 12).mean()
        assert near > 0.003, f"{name} colour covers {near:.2%} of the view"
    shutil.copyfile(tmp_path / "screenshot.png", tmp_path / "report_1400px.png")
    print(f"screenshot: {tmp_path / 'report_1400px.png'}", json.dumps({"view": [x, y, w, h]}))
