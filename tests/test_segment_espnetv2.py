"""ESPNetv2 (s = 2.0 and 1.5) against the real Cityscapes weights and the reference label maps in
../shared/data/espnetv2_cityscapes (skips cleanly without it).

The reference maps were made by an independent implementation of the README's specification; a
wrong layer, dilation or pyramid scale still loads the weights strictly but disagrees on many
pixels. The maps are compared through lt-segment's own path (fused BatchNorm, channels-last).
"""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conftest import shared_path  # noqa: E402
from toolkit.errors import InputError  # noqa: E402
from toolkit.segment import espnetv2  # noqa: E402
from toolkit.segment.models import (ESPNetv2Segmenter, Frame, ModelSpec, MultiScaleSegmenter,  # noqa: E402
                                    OnnxSegmenter, TorchScriptSegmenter, detect_model_kind, parse_scales)
from toolkit.segment.jobs import jobs_for_folder  # noqa: E402

pytestmark = [pytest.mark.shared_data, pytest.mark.usefixtures("one_torch_thread")]

IMAGES = {
    "kitti_000000": ("kitti_object", "training", "image_2", "000000.png"),
    "kitti_000002": ("kitti_object", "training", "image_2", "000002.png"),
    "nuscenes_CAM_FRONT": ("nuscenes_sample", "n015-2018-07-24-11-22-45+0800__CAM_FRONT__1532402927612460.jpg"),
    "nuscenes_CAM_BACK": ("nuscenes_sample", "n015-2018-07-24-11-22-45+0800__CAM_BACK__1532402927637525.jpg"),
}
WIDTHS = ("2.0", "1.5")
SIZES = ("1024x512", "native")
# The default run covers both widths and both sizes on KITTI and nuScenes (5 forwards, the large
# nuScenes native inputs left out); the other 11 reference maps run with -m slow.
FAST = {("2.0", "kitti_000000", "1024x512"), ("2.0", "kitti_000000", "native"), ("2.0", "nuscenes_CAM_FRONT", "1024x512"),
        ("1.5", "kitti_000002", "native"), ("1.5", "nuscenes_CAM_BACK", "1024x512")}
PARAMETERS = {"2.0": 789_242, "1.5": 468_362}     # the README's table


def weights(width: str):
    return shared_path("espnetv2_cityscapes", f"espnetv2_s_{width}_city_1024x512.pth")


def reference(name: str, width: str, size: str) -> np.ndarray:
    path = shared_path("espnetv2_cityscapes", "reference", f"{name}__s{width}_{size}.png")
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def photo(name: str) -> Frame:
    path = shared_path(*IMAGES[name])
    return Frame(cv2.imread(str(path), cv2.IMREAD_COLOR), name=str(path))


@pytest.fixture(scope="module")
def segmenters():
    cache = {}

    def get(width):
        if width not in cache:
            cache[width] = ESPNetv2Segmenter(weights(width))
        return cache[width]
    return get


CASES = [pytest.param(w, n, s, marks=() if (w, n, s) in FAST else pytest.mark.slow, id=f"s{w}-{n}-{s}")
         for w in WIDTHS for n in IMAGES for s in SIZES]


@pytest.mark.parametrize("width,name,size", CASES)
def test_reproduces_reference_map(segmenters, width, name, size):
    ref = reference(name, width, size)
    frame = photo(name)
    seg = segmenters(width).with_input(size)
    geom = seg.geometry(frame)
    if size == "native":       # the README's native size: W' = 16 floor(W / 16 + 0.5), stretched, no padding
        w, h = frame.size
        assert geom.valid == geom.padded == (16 * int(np.floor(w / 16 + 0.5)), 16 * int(np.floor(h / 16 + 0.5)))
    else:
        assert geom.padded == (1024, 512)
    labels = seg.segment([frame])[0].labels
    assert labels.shape == ref.shape == frame.bgr.shape[:2]
    agreement = float((labels == ref).mean())
    assert agreement >= 0.999, f"s={width} {name} {size}: {agreement:.5f} of pixels agree with the reference"
    assert len(np.unique(labels)) >= 5


@pytest.mark.parametrize("width", WIDTHS)
def test_strict_loading_reads_the_width_from_the_shapes(width):
    model, info = espnetv2.load_espnetv2(weights(width))
    assert info.width == float(width) and info.channels == espnetv2.WIDTHS[float(width)]
    assert info.parameters == PARAMETERS[width]
    state = torch.load(weights(width), map_location="cpu", weights_only=True)
    assert espnetv2.inspect_state_dict(state) == (float(width), info.channels)
    mine = model.state_dict()
    assert set(mine) == set(state)                 # strict: every key, nothing left at its initial value
    for key, tensor in state.items():
        expected = espnetv2.flush_subnormals(tensor)
        assert torch.equal(mine[key], expected), key
    assert detect_model_kind(weights(width)) == "espnetv2"


def test_fused_batchnorm_gives_the_same_logits():
    model, _ = espnetv2.load_espnetv2(weights("1.5"))
    fused, _ = espnetv2.load_espnetv2(weights("1.5"), fuse=True)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) and not isinstance(p, espnetv2.BR)
                   for p in fused.modules() for m in p.children() if isinstance(p, (espnetv2.CBR, espnetv2.CB)))
    x = torch.randn(1, 3, 64, 128, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        a, b = model(x), fused.to(memory_format=torch.channels_last)(x.contiguous(memory_format=torch.channels_last))
    assert float((a - b).abs().max()) < 1e-3 * float(a.abs().max())
    assert (a.argmax(1) == b.argmax(1)).float().mean() > 0.999


class Payload:
    """Any class: a pickled instance in a checkpoint is what weights_only loading refuses."""

    def __init__(self):
        self.value = 1


def test_pickled_objects_and_wrong_files_are_refused(tmp_path, capsys):
    from tools.segment import run

    state = torch.load(weights("1.5"), map_location="cpu", weights_only=True)
    pickled = tmp_path / "pickled.pth"
    torch.save({"state_dict": state, "extra": Payload()}, pickled)
    with pytest.raises(InputError, match="pickled object"):
        espnetv2.load_espnetv2(pickled)
    photos = tmp_path / "photos"
    photos.mkdir()
    shutil.copy(shared_path(*IMAGES["kitti_000000"]), photos / "a.png")
    for argv_model in ([], ["--model", "espnetv2"]):
        capsys.readouterr()
        code = run(["--images", str(photos), "--out", str(tmp_path / "out"), "--weights", str(pickled), "-q"] + argv_model)
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and err[0].startswith("error:") and "pickled object" in err[0], err
    broken = dict(state)
    del broken["bu_dec_l4.merge_layer.3.bias"]
    torch.save(broken, tmp_path / "broken.pth")
    with pytest.raises(InputError, match="not an ESPNetv2"):
        espnetv2.load_espnetv2(tmp_path / "broken.pth")
    del state["base_net.level4.6.module_act.weight"]
    torch.save(state, tmp_path / "short.pth")
    with pytest.raises(InputError, match="does not match"):
        espnetv2.load_espnetv2(tmp_path / "short.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="cannot read"):
        espnetv2.load_espnetv2(tmp_path / "junk.pth")


def test_cli_recognises_espnetv2_weights_and_writes_the_reference_map(tmp_path):
    from tools.segment import run

    root = tmp_path / "training"
    (root / "image_2").mkdir(parents=True)
    (root / "calib").mkdir()
    shutil.copy(shared_path(*IMAGES["kitti_000002"]), root / "image_2" / "000002.png")
    shutil.copy(shared_path("kitti_object", "training", "calib", "000002.txt"), root / "calib" / "000002.txt")
    out = tmp_path / "labels"
    report = tmp_path / "report.json"
    assert run(["--images", str(root / "image_2"), "--out", str(out), "--weights", str(weights("1.5")),
                "--input-size", "native", "--report", str(report), "-q"]) == 0
    labels = cv2.imread(str(out / "000002.png"), cv2.IMREAD_UNCHANGED)
    assert (labels == reference("kitti_000002", "1.5", "native")).mean() >= 0.999
    described = json.loads(report.read_text())["model"]
    assert described["kind"] == "espnetv2" and described["width"] == 1.5 and described["input_scale"] == "native"
    # Contradicting input options are refused with one line, before any work.
    for bad in (["--input-size", "native", "--input-scale", "focal"], ["--scales", "1024x512", "--input-size", "native"],
                ["--input-size", "1000x500"], ["--variant", "decoder"]):
        assert run(["--images", str(root / "image_2"), "--out", str(tmp_path / "x"), "--weights",
                    str(weights("1.5")), "-q"] + bad) == 2, bad


def test_each_kitti_frame_gets_its_own_focal_length(tmp_path):
    root = tmp_path / "training"
    (root / "image_2").mkdir(parents=True)
    (root / "calib").mkdir()
    calib = shared_path("kitti_object", "training", "calib", "000000.txt").read_text()
    fx0 = float(calib.split("P2:")[1].split()[0])
    other = calib.replace("P2: " + calib.split("P2: ")[1].split()[0], "P2: 721.5377", 1)
    for stem, text in (("000000", calib), ("000001", other)):
        shutil.copy(shared_path(*IMAGES["kitti_000000"]), root / "image_2" / f"{stem}.png")
        (root / "calib" / f"{stem}.txt").write_text(text)
    jobs = jobs_for_folder(root / "image_2", tmp_path / "out")
    assert [j.focal for j in jobs] == [pytest.approx(fx0), pytest.approx(721.5377)] and fx0 != pytest.approx(721.5377)
    assert [j.focal for j in jobs_for_folder(root / "image_2", tmp_path / "out", focal=700.0)] == [700.0, 700.0]
    seg = ESPNetv2Segmenter(weights("1.5"), input_scale="focal")
    frames = [Frame(np.zeros((375, 1242, 3), np.uint8), j.focal, j.image) for j in jobs]
    sizes = [seg.geometry(f).padded for f in frames]
    assert sizes[0] != sizes[1] and all(w % 16 == 0 and h % 16 == 0 for w, h in sizes)


def test_multiscale_averages_the_probabilities_of_each_size(segmenters):
    seg = segmenters("1.5")
    frame = Frame(cv2.resize(photo("kitti_000000").bgr, (320, 96), interpolation=cv2.INTER_AREA), name="small")
    fused = MultiScaleSegmenter(seg, parse_scales("256x128,native"))
    result = fused.segment([frame], probabilities=True)[0]
    parts = [seg.with_input(e).segment([frame], probabilities=True)[0].probabilities for e in ("256x128", "native")]
    expected = (parts[0] + parts[1]) / 2
    np.testing.assert_allclose(result.probabilities, expected, atol=1e-6)
    bins = expected.argmax(-1)
    assert (result.labels == np.where(bins < 19, bins, 255)).all()
    assert not np.allclose(parts[0], parts[1], atol=1e-2)          # the two sizes do differ
    spec_seg = ModelSpec("espnetv2", str(weights("1.5")), scales=("256x128", "native")).build()
    assert isinstance(spec_seg, MultiScaleSegmenter) and spec_seg.describe()["scales"] == ["256x128", "native"]
    with pytest.raises(InputError, match="twice"):
        parse_scales("native,native")


@pytest.mark.slow
def test_torchscript_and_onnx_exports_segment_like_the_module(tmp_path, segmenters):
    pytest.importorskip("onnx")
    seg = segmenters("1.5")
    frame = Frame(cv2.resize(photo("nuscenes_CAM_FRONT").bgr, (400, 225), interpolation=cv2.INTER_AREA), name="small")
    size = (256, 128)
    direct = seg.with_input_scale("train", size).segment([frame], probabilities=True)[0]
    ts = espnetv2.export(weights("1.5"), tmp_path / "espnetv2.pt", size)
    onnx_path = espnetv2.export(weights("1.5"), tmp_path / "espnetv2.onnx", size)
    sidecar = json.loads(ts.with_suffix(".json").read_text())
    assert sidecar["input_size"] == list(size) and sidecar["resize_first"] is True
    for other in (TorchScriptSegmenter(ts), OnnxSegmenter(onnx_path)):
        res = other.segment([frame], probabilities=True)[0]
        assert (res.labels == direct.labels).mean() >= 0.999, other.kind
        np.testing.assert_allclose(res.probabilities, direct.probabilities, atol=2e-3)
    assert detect_model_kind(ts) == "torchscript" and detect_model_kind(onnx_path) == "onnx"


def test_only_weights_given_picks_the_model_and_its_default_sizes():
    from tools.segment import build_parser, model_spec
    from toolkit.segment.models import DEFAULT_SCALES

    args = build_parser().parse_args(["--images", "x", "--out", "y", "--weights", str(weights("1.5"))])
    spec = model_spec(args)
    assert spec.kind == "espnetv2" and spec.scales == () and spec.input_scale is None
    default = spec.build()
    assert isinstance(default, MultiScaleSegmenter) and default.entries == DEFAULT_SCALES["espnetv2"]
    espnet = shared_path("espnet_cityscapes", "decoder", "espnet_p_2_q_8.pth")
    assert detect_model_kind(espnet) == "espnet"
    args = build_parser().parse_args(["--images", "x", "--out", "y", "--weights", str(espnet)])
    assert model_spec(args).kind == "espnet"
