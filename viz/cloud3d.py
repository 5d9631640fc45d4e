"""An interactive 3-D view of a labelled cloud for the HTML report (plotly, works offline).

A deterministic subsample of the strips' points (at most ``max_points``, chosen by a seeded
generator, so a rebuilt report shows the same points) is drawn as one plotly ``scatter3d``
trace. The page can colour it by every mode the points have — majority label, cleaned label,
histogram cluster, voxel recurrence v, ground truth, error — with the colours and legends of
:func:`viz.colors.colorize` (the same as the renders). Clicking a point shows its 20-bin label
histogram and its fields beside the view.

Colours travel as small integer codes per point into a per-mode palette: plotly draws them
through a stepwise colour scale (``marker.colorscale``), and switching mode is one
``Plotly.restyle``. Histograms travel sparse (bin, votes) per point. plotly.js itself is not in
the fragment: :class:`viz.report.Report` embeds the bundle inline once per page
(:func:`plotly_bundle`), so the single HTML file needs no network.

>>> from toolkit.records import PointCloud
>>> pc = PointCloud.from_fields(x=np.arange(4.0), y=np.zeros(4), z=np.zeros(4),
...                             label=np.array([0, 0, 13, 255], np.uint8))
>>> data = view_data(pc)
>>> [m["key"] for m in data["modes"]], data["modes"][0]["palette"]
(['label'], ['#804080', '#00008e', '#d7d7d7'])
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from toolkit.io.las import LasSource
from toolkit.labels import CITYSCAPES
from toolkit.records import PointCloud

from .colors import cluster_colors, colorize

DEFAULT_MAX_POINTS = 60_000
# (mode, button text, the field that must be there)
MODES = (("label", "majority label", None), ("clean", "cleaned label", "clean_label"),
         ("cluster", "cluster", "cluster"), ("v_norm", "v (recurrence)", "v_norm"),
         ("gt", "ground truth", "gt_label"), ("error", "error", "gt_label"))
_FIELDS = ("label", "clean_label", "keep", "cluster", "v_norm", "v_count", "gt_label", "n_views")


def sample_points(strips: Sequence[Path], max_points: int = DEFAULT_MAX_POINTS, seed: int = 0,
                  chunk_size: int = 1_000_000) -> tuple[PointCloud, int]:
    """(subsample, total points): at most ``max_points`` points of all ``strips``, picked
    uniformly at random with ``seed`` (the same points on every call), in file order."""
    sources = [LasSource(p) for p in strips]
    total = sum(s.point_count for s in sources)
    m = min(int(max_points), total)
    pick = np.sort(np.random.default_rng(seed).choice(total, size=m, replace=False)) if m < total else \
        np.arange(total)
    parts, offset = [], 0
    for src in sources:
        for chunk in src.chunks(chunk_size):
            lo, hi = np.searchsorted(pick, [offset, offset + len(chunk)])
            if hi > lo:
                keep = [n for n in ("x", "y", "z", *CITYSCAPES.field_names, *_FIELDS) if n in chunk]
                sub = chunk[pick[lo:hi] - offset]
                parts.append(PointCloud.from_fields(**{n: sub[n] for n in keep}))
            offset += len(chunk)
    if not parts:
        return PointCloud.from_fields(x=np.zeros(0), y=np.zeros(0), z=np.zeros(0)), total
    names = set.intersection(*(set(p.field_names) for p in parts))
    return PointCloud.concatenate([PointCloud.from_fields(**{n: p[n] for n in p.field_names if n in names})
                                   for p in parts]), total


def _hex(c) -> str:
    return "#{:02x}{:02x}{:02x}".format(*(int(v) for v in c))


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def _codes(rgb: np.ndarray, legend) -> dict:
    """Per-point palette indices for colours ``rgb``; palette in the legend's order (most
    frequent first), then any colour it does not name; names from the legend's entries."""
    keys = (rgb[:, 0].astype(np.int64) << 16) | (rgb[:, 1].astype(np.int64) << 8) | rgb[:, 2]
    present = np.unique(keys)
    named = {}
    for name, c in legend.entries:
        named.setdefault((int(c[0]) << 16) | (int(c[1]) << 8) | int(c[2]), name)
    palette = [k for k in named if k in set(present.tolist())]
    palette += [int(k) for k in present if int(k) not in named]
    order = np.array(palette, np.int64)
    rank = np.argsort(order)
    codes = rank[np.searchsorted(order[rank], keys)]
    cols = [((k >> 16) & 255, (k >> 8) & 255, k & 255) for k in palette]
    return {"codes": codes.astype(np.uint8 if len(palette) <= 256 else np.uint16),
            "palette": [_hex(c) for c in cols], "names": [named.get(k, "") for k in palette]}


def view_data(cloud: PointCloud, cluster_names: dict | None = None, seed: int = 0) -> dict:
    """Everything the page needs but the coordinates: colour modes (codes, palettes, legends),
    the sparse histograms and the per-point values shown on a click."""
    modes = []
    for key, text, need in MODES:
        if need is not None and need not in cloud:
            continue
        if key == "label" and "label" not in cloud and CITYSCAPES.field_names[0] not in cloud:
            continue
        if key == "cluster":        # every cluster named, not only the 12 a render's legend has room for
            rgb, legend = cluster_colors(cloud["cluster"], seed, max_entries=256, names=cluster_names)
        else:
            rgb, legend = colorize(cloud, key, seed=seed, cluster_names=cluster_names)
        mode = {"key": key, "text": text, "title": legend.title, "background": _hex(legend.background)}
        if legend.ramp is not None:
            v = np.asarray(cloud["v_norm"], np.float64) if key == "v_norm" else None
            codes = np.clip(np.round(np.nan_to_num(v, nan=0.0) * 255), 0, 255).astype(np.uint8)
            mode.update(codes=codes, palette=[_hex(c) for c in legend.ramp], names=[], ramp=True,
                        ramp_labels=list(legend.ramp_labels))
        else:
            mode.update(_codes(rgb, legend), ramp=False)
        modes.append(mode)
    hist = cloud.histogram() if CITYSCAPES.field_names[0] in cloud else np.zeros((len(cloud), 0), np.uint16)
    nz = hist > 0
    counts = nz.sum(axis=1)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.uint32)
    rows, bins = np.nonzero(nz)
    votes = hist[rows, bins]
    return {"n": len(cloud), "modes": modes, "hist_offsets": offsets, "hist_bins": bins.astype(np.uint8),
            "hist_votes": np.minimum(votes, 65535).astype(np.uint16),
            "bin_names": list(CITYSCAPES.names), "bin_colors": [_hex(c) for c in CITYSCAPES.colors]}


def plotly_bundle() -> str:
    """plotly.js (minified) from the installed plotly package, to embed inline."""
    from plotly.offline import get_plotlyjs

    return get_plotlyjs()


def _figure(xyz: np.ndarray, first: dict):
    import plotly.graph_objects as go

    n = max(1, len(first["palette"]))
    fig = go.Figure([
        go.Scatter3d(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], mode="markers", hoverinfo="none", showlegend=False,
                     marker=dict(size=2, color=first["codes"], colorscale=colorscale(first["palette"], first["ramp"]),
                                 cmin=-0.5 if not first["ramp"] else 0, cmax=n - 0.5 if not first["ramp"] else 255,
                                 showscale=False, line=dict(width=0))),
        # The picked point: an open diamond, black on light backgrounds, white on dark ones.
        go.Scatter3d(x=[None], y=[None], z=[None], mode="markers", hoverinfo="none", showlegend=False,
                     marker=dict(size=12, symbol="diamond-open", color="#000")),
    ])
    axis = dict(showbackground=False, gridcolor="#ccc", zerolinecolor="#999", color="#555")
    fig.update_layout(template="none", margin=dict(l=0, r=0, t=0, b=0), height=620, paper_bgcolor="white",
                      scene=dict(aspectmode="data", bgcolor=first["background"], dragmode="orbit",
                                 xaxis=dict(title=dict(text="x [m]"), **axis),
                                 yaxis=dict(title=dict(text="y [m]"), **axis),
                                 zaxis=dict(title=dict(text="z [m]"), **axis),
                                 camera=dict(eye=dict(x=-1.35, y=-1.95, z=1.3))))
    return fig


def colorscale(palette: list[str], ramp: bool) -> list:
    """A plotly colour scale: a ramp as is, a categorical palette as steps (code i -> colour i)."""
    n = len(palette)
    if ramp or n == 0:
        return [[i / max(1, n - 1), c] for i, c in enumerate(palette)] or [[0, "#888"], [1, "#888"]]
    steps = []
    for i, c in enumerate(palette):
        steps += [[i / n, c], [(i + 1) / n, c]]
    return steps


_JS = r"""
(function(){
  var gd = document.getElementById("%(id)s"), box = document.getElementById("%(id)s-box");
  var D = JSON.parse(document.getElementById("%(id)s-data").textContent);
  function dec(s, T){ var b = atob(s), u = new Uint8Array(b.length); for (var i = 0; i < b.length; i++) u[i] = b.charCodeAt(i);
                      return new T(u.buffer); }
  D.modes.forEach(function(m){ m.arr = dec(m.codes, m.dtype === "u2" ? Uint16Array : Uint8Array); });
  var off = dec(D.hist_offsets, Uint32Array), hb = dec(D.hist_bins, Uint8Array), hv = dec(D.hist_votes, Uint16Array);
  var legend = box.querySelector(".c3-legend"), info = box.querySelector(".c3-info"), hdiv = box.querySelector(".c3-hist");
  function esc(t){ return String(t).replace(/[&<>]/g, function(c){ return {"&":"&amp;","<":"&lt;",">":"&gt;"}[c]; }); }
  function scale(m){
    var n = m.palette.length, s = [];
    if (m.ramp) { for (var i = 0; i < n; i++) s.push([i / (n - 1), m.palette[i]]); return s; }
    for (var j = 0; j < n; j++) { s.push([j / n, m.palette[j]]); s.push([(j + 1) / n, m.palette[j]]); }
    return s;
  }
  function showLegend(m){
    var h = "<b>" + esc(m.title) + "</b>";
    if (m.ramp) {
      h += "<div class='c3-ramp' style='background:linear-gradient(to right," + m.palette.filter(function(_, i){ return i %% 32 === 0 || i === 255; }).join(",") + ")'></div>"
         + "<div class='c3-ramp-labels'><span>" + esc(m.ramp_labels[0]) + "</span><span>" + esc(m.ramp_labels[1]) + "</span></div>";
    } else {
      var cnt = new Array(m.palette.length).fill(0);
      for (var i = 0; i < m.arr.length; i++) cnt[m.arr[i]]++;
      h += "<ul>" + m.palette.map(function(c, i){
        return "<li><span class='c3-sw' style='background:" + c + "'></span>" + esc(m.names[i] || c) + " <small>(" + cnt[i].toLocaleString("en") + ")</small></li>";
      }).join("") + "</ul>";
    }
    legend.innerHTML = h;
  }
  var current = 0;
  function setMode(k){
    current = k; var m = D.modes[k];
    box.querySelectorAll(".c3-modes button").forEach(function(b, i){ b.classList.toggle("on", i === k); });
    showLegend(m);
    var dark = parseInt(m.background.slice(1, 3), 16) < 128;
    return Plotly.update(gd, {"marker.color": [m.arr], "marker.colorscale": [scale(m)],
                              "marker.cmin": [m.ramp ? 0 : -0.5], "marker.cmax": [m.ramp ? 255 : m.palette.length - 0.5]},
                         {"scene.bgcolor": m.background}, [0])
      .then(function(){ return Plotly.restyle(gd, {"marker.color": dark ? "#fff" : "#000"}, [1]); });
  }
  box.querySelectorAll(".c3-modes button").forEach(function(b, i){ b.addEventListener("click", function(){ setMode(i); }); });
  function describe(p, x, y, z){
    var rows = D.modes.map(function(m){
      var c = m.arr[p];
      var v = m.ramp ? (c / 255).toFixed(2) : (m.names[c] || m.palette[c]);
      return "<tr><td>" + esc(m.text) + "</td><td>" + esc(v) + "</td></tr>";
    }).join("");
    var xyz = [x, y, z].map(function(v){ return Number(v).toFixed(2); }).join(", ");
    info.innerHTML = "<b>point " + p + "</b> (" + xyz + " m)<table>" + rows + "</table>";
    var names = [], votes = [], colors = [];
    for (var j = off[p]; j < off[p + 1]; j++) { names.push(D.bin_names[hb[j]]); votes.push(hv[j]); colors.push(D.bin_colors[hb[j]]); }
    if (!names.length) { Plotly.purge(hdiv); hdiv.innerHTML = "<p>no votes: no image saw this point</p>"; return; }
    Plotly.react(hdiv, [{type: "bar", x: names, y: votes, marker: {color: colors, line: {color: "#444", width: 1}}, hoverinfo: "x+y"}],
                 {margin: {l: 40, r: 8, t: 24, b: 70}, height: 220, title: {text: "label histogram (votes)", font: {size: 12}},
                  yaxis: {title: {text: "votes"}}, xaxis: {tickangle: -45}}, {displayModeBar: false, staticPlot: false});
    Plotly.restyle(gd, {x: [[x]], y: [[y]], z: [[z]]}, [1]);
  }
  gd.on("plotly_click", function(ev){
    var q = ev && ev.points && ev.points[0];
    if (q && q.curveNumber === 0) describe(q.pointNumber, q.x, q.y, q.z);
  });
  box.describe = describe;
  function pickFromHash(){      // report.html#cloud3d-point=123 shows point 123 (a link to a point)
    var m = location.hash.match(new RegExp("%(id)s-point=(\\d+)"));
    if (!m) return;
    var p = Math.min(+m[1], D.n - 1), t = gd._fullData[0];
    describe(p, t.x[p], t.y[p], t.z[p]);
  }
  setMode(0).then(function(){
    // For tests and scripts: the view is drawn, and where it is on the page.
    var r = gd.getBoundingClientRect();
    gd.dataset.rect = [r.left + window.scrollX, r.top + window.scrollY, r.width, r.height].map(Math.round).join(",");
    pickFromHash();
    gd.dataset.ready = "1";
  });
  window.addEventListener("hashchange", pickFromHash);
})();
"""

_ERRORS = """<script>(function(){function note(msg){var b=document.documentElement;var l=b.dataset.errors?JSON.parse(b.dataset.errors):[];
l.push(String(msg));b.dataset.errors=JSON.stringify(l);var s=document.querySelectorAll('.c3-status');
s.forEach(function(e){e.textContent='The 3-D view failed: '+msg;e.style.display='block';});}
window.addEventListener('error',function(e){note(e.message||e);});
var ce=console.error;console.error=function(){note(Array.prototype.join.call(arguments,' '));return ce.apply(console,arguments);};
window.addEventListener('unhandledrejection',function(e){note(e.reason&&e.reason.message||e.reason);});})();</script>"""

CSS = """
.c3-box{display:flex;gap:12px;align-items:flex-start;margin:0.8em 0;flex-wrap:wrap}
.c3-view{flex:1 1 640px;min-width:0;border:1px solid #ddd;position:relative}
.c3-side{flex:0 0 300px;font-size:0.85em;order:2}.c3-side ul{list-style:none;padding:0;margin:0.3em 0;max-height:230px;overflow-y:auto}
.c3-side li{margin:1px 0;white-space:nowrap;overflow:hidden;text-overflow:ellipsis}
.c3-sw{display:inline-block;width:12px;height:12px;border:1px solid #888;margin-right:5px;vertical-align:middle}
.c3-modes{margin:0 0 0.5em}.c3-modes button{margin:0 4px 4px 0;padding:3px 8px;border:1px solid #aaa;background:#f6f6f6;border-radius:3px;cursor:pointer}
.c3-modes button.on{background:#335;color:#fff;border-color:#335}
.c3-ramp{height:12px;border:1px solid #888;margin-top:4px}.c3-ramp-labels{display:flex;justify-content:space-between}
.c3-info table{margin:0.3em 0;font-size:1em}.c3-info td{padding:1px 6px}
.c3-status{display:none;color:#a00;font-weight:bold;padding:0.5em}
"""


def head_parts() -> list[tuple[str, str]]:
    """What a page holding views needs once in its <head>: the style, an error catcher that
    says on the page (and in ``body[data-errors]``) when a script failed, and plotly.js."""
    return [("cloud3d-css", f"<style>{CSS}</style>"), ("script-errors", _ERRORS),
            ("plotly.js", f"<script>{plotly_bundle()}</script>")]


def cloud_view_html(strips: Sequence[Path], max_points: int = DEFAULT_MAX_POINTS, seed: int = 0,
                    cluster_names: dict | None = None, div_id: str = "cloud3d") -> tuple[str, dict]:
    """(HTML fragment, summary) of the 3-D view of a subsample of ``strips``; the page must
    load plotly.js before it (``Report`` does)."""
    import plotly.io as pio

    cloud, total = sample_points(strips, max_points, seed)
    if len(cloud) == 0:
        return "<p>No points to show.</p>", {"points": 0, "total": total, "modes": []}
    data = view_data(cloud, cluster_names, seed)
    if not data["modes"]:
        return "<p>The points have no labels to show.</p>", {"points": len(cloud), "total": total, "modes": []}
    xyz = cloud.xyz
    origin = np.floor(xyz.min(axis=0))
    local = (xyz - origin).astype(np.float32)
    fig = _figure(local, data["modes"][0])
    payload = {k: (_b64(v) if isinstance(v, np.ndarray) else v) for k, v in data.items() if k != "modes"}
    payload["modes"] = [{k: (_b64(v) if isinstance(v, np.ndarray) else v) for k, v in m.items()}
                        | {"dtype": "u2" if m["codes"].dtype == np.uint16 else "u1"} for m in data["modes"]]
    post = _JS % {"id": div_id}
    plot = pio.to_html(fig, include_plotlyjs=False, full_html=False, div_id=div_id, post_script=post,
                       config={"displaylogo": False, "responsive": True, "scrollZoom": True})
    buttons = "".join(f"<button type='button'>{html.escape(m['text'])}</button>" for m in data["modes"])
    # "</" cannot end the JSON script early: base64 and our names hold no "<", but escape anyway.
    blob = json.dumps(payload, separators=(",", ":")).replace("</", "<\\/")
    fragment = (f"<div class='c3-box' id='{div_id}-box'>"
                # The side panel comes first so that it exists when the plot's script runs.
                f"<div class='c3-side'><div class='c3-modes'>{buttons}</div><div class='c3-legend'></div>"
                f"<div class='c3-info'><p>Click a point to see its label histogram. Drag to rotate, "
                f"scroll to zoom, right-drag to pan.</p></div><div class='c3-hist'></div></div>"
                f"<div class='c3-view'><div class='c3-status'></div>"
                f"<script type='application/json' id='{div_id}-data'>{blob}</script>{plot}</div></div>")
    summary = {"points": len(cloud), "total": total, "modes": [m["key"] for m in data["modes"]],
               "origin": origin.tolist()}
    return fragment, summary
