"""Segmentation models behind one interface, checked against running the models directly:
TorchScript and ONNX (OpenCV dnn) with small nets made here, pass-through of label images made
elsewhere (labelIds / trainIds / palette / colour PNGs, checked against cityscapesscripts' own
label table), the input scales, and lt-segment over a dataset and a folder.
"""

from __future__ import annotations

import json
import os
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from toolkit.errors import InputError, MissingDependencyError
from toolkit.io.images import colorize, read_label_image, read_rgb
from toolkit.labels import CITYSCAPES
from toolkit.segment.models import (Frame, ModelConfig, ModelSpec, NetworkSegmenter, OnnxSegmenter,
                                    PassThroughSegmenter, TorchScriptSegmenter, convert_label_image,
                                    train_ids_from_colors)
from toolkit.segment.jobs import probability_path, preview_path, read_probabilities

torch = pytest.importorskip("torch")
F = torch.nn.functional

MEAN = (0.40, 0.45, 0.50)
STD = (0.25, 0.20, 0.22)


class TinyNet(torch.nn.Module):
    """Two convolutions, logits at half resolution (so the bilinear upsampling is exercised)."""

    def __init__(self, channels: int = 20):
        super().__init__()
        self.c1 = torch.nn.Conv2d(3, 8, 3, stride=2, padding=1)
        self.c2 = torch.nn.Conv2d(8, channels, 3, padding=1)

    def forward(self, x):
        return self.c2(torch.relu(self.c1(x)))


class ArgmaxNet(torch.nn.Module):
    """Returns class indices (N, h, w) instead of scores."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, x):
        return self.net(x).argmax(1)


class DictNet(torch.nn.Module):
    """torchvision-style output: {"out": logits, "aux": ...}."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, x):
        y = self.net(x)
        return {"aux": -y, "out": y}


def tiny_net(channels=20, seed=3):
    torch.manual_seed(seed)
    return TinyNet(channels).eval()


def scene_photo(w=120, h=80, seed=0):
    """A smooth colour photo with a few blobs (so the tiny nets give several classes)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([xx / w * 255, yy / h * 255, (xx + yy) / (w + h) * 255], axis=-1)
    for _ in range(6):
        cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(5, 20)
        img[(xx - cx) ** 2 + (yy - cy) ** 2 < r * r] = rng.uniform(0, 255, 3)
    return np.clip(img + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8)


def direct_logits(net, bgr, size, channel_order="rgb", scale=1 / 255, mean=MEAN, std=STD, pad_to=None):
    """Run ``net`` by hand: normalise, resize to ``size`` (w, h), optional edge padding, upsample to the input."""
    img = bgr.astype(np.float32)
    if channel_order == "rgb":
        img = img[..., ::-1]
    img = (img * np.float32(scale) - np.float32(mean)) / np.float32(std)
    img = cv2.resize(np.ascontiguousarray(img), size, interpolation=cv2.INTER_LINEAR)
    if pad_to is not None:
        img = np.pad(img, ((0, pad_to[1] - size[1]), (0, pad_to[0] - size[0]), (0, 0)), mode="edge")
    x = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))[None]
    with torch.no_grad():
        logits = net(x)
        logits = F.interpolate(logits, size=x.shape[-2:], mode="bilinear", align_corners=False)
    return logits[0, :, :size[1], :size[0]]


def labels_from_logits(logits, photo_size, channel_ids):
    lab = channel_ids[logits.argmax(0).numpy()]
    return cv2.resize(lab, photo_size, interpolation=cv2.INTER_NEAREST)


def train_ids_of_channels_20():
    return np.array(list(range(19)) + [255], dtype=np.uint8)


def save_torchscript(net, path, example=(1, 3, 40, 64)):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)     # torch 2.13 deprecates TorchScript
        scripted = torch.jit.trace(net, torch.zeros(*example), strict=False)
        torch.jit.save(scripted, str(path))
    return path


def save_onnx(net, path, example=(1, 3, 40, 64)):
    pytest.importorskip("onnx")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(net, (torch.zeros(*example),), str(path), dynamo=False, opset_version=17,
                          input_names=["image"], output_names=["logits"],
                          dynamic_axes={"image": {0: "n", 2: "h", 3: "w"}, "logits": {0: "n", 2: "h", 3: "w"}})
    return path


def write_sidecar(model_path, **cfg):
    base = {"channel_order": "rgb", "scale": 1 / 255, "mean": list(MEAN), "std": list(STD), "input_size": [64, 40],
            "output": "logits", "classes": "train_ids"}
    base.update(cfg)
    model_path.with_suffix(".json").write_text(json.dumps(base))


# ---------------------------------------------------------------------------------------------
# TorchScript and ONNX against the model run directly
# ---------------------------------------------------------------------------------------------

def test_torchscript_matches_direct_run_with_sidecar(tmp_path):
    net = tiny_net()
    path = save_torchscript(net, tmp_path / "tiny.pt")
    write_sidecar(path)
    seg = TorchScriptSegmenter(path)
    assert seg.config.input_size == (64, 40) and seg.input_scale == "train"
    photos = [scene_photo(seed=s) for s in range(3)]
    results = seg.segment([Frame(p) for p in photos], probabilities=True)
    for bgr, res in zip(photos, results):
        logits = direct_logits(net, bgr, (64, 40))
        expected = labels_from_logits(logits, (120, 80), train_ids_of_channels_20())
        assert res.labels.shape == (80, 120) and res.labels.dtype == np.uint8
        assert (res.labels == expected).mean() > 0.999
        assert len(np.unique(res.labels)) >= 3
        probs = F.softmax(logits, dim=0).numpy().transpose(1, 2, 0)
        probs = cv2.resize(np.ascontiguousarray(probs), (120, 80), interpolation=cv2.INTER_LINEAR)
        np.testing.assert_allclose(res.probabilities, probs, atol=1e-5)
        np.testing.assert_allclose(res.probabilities.sum(-1), 1.0, atol=1e-5)


def test_bgr_order_and_options_override_the_sidecar(tmp_path):
    net = tiny_net(seed=5)
    path = save_torchscript(net, tmp_path / "m.pt")
    write_sidecar(path, channel_order="rgb")
    spec = ModelSpec("torchscript", str(path), config={"channel_order": "bgr", "input_size": [48, 32]})
    seg = spec.build()
    assert seg.config.channel_order == "bgr" and seg.config.input_size == (48, 32)
    bgr = scene_photo()
    expected = labels_from_logits(direct_logits(net, bgr, (48, 32), channel_order="bgr"), (120, 80),
                                  train_ids_of_channels_20())
    assert (seg.segment([Frame(bgr)])[0].labels == expected).mean() > 0.999
    rgb_run = labels_from_logits(direct_logits(net, bgr, (48, 32), channel_order="rgb"), (120, 80),
                                 train_ids_of_channels_20())
    assert (rgb_run != expected).any()   # the channel order matters for this net


def test_onnx_through_opencv_matches_torch(tmp_path):
    net = tiny_net(seed=7)
    path = save_onnx(net, tmp_path / "tiny.onnx")
    write_sidecar(path)
    seg = OnnxSegmenter(path)
    photos = [scene_photo(seed=s) for s in (4, 5)]
    results = seg.segment([Frame(p) for p in photos], probabilities=True)   # one batch of 2
    for bgr, res in zip(photos, results):
        logits = direct_logits(net, bgr, (64, 40))
        expected = labels_from_logits(logits, (120, 80), train_ids_of_channels_20())
        assert (res.labels == expected).mean() > 0.999
        np.testing.assert_allclose(res.probabilities.sum(-1), 1.0, atol=1e-5)
    with pytest.raises(InputError, match="CPU"):
        OnnxSegmenter(path, device="cuda")


def test_onnx_native_input_scale_without_input_size(tmp_path):
    net = tiny_net(seed=8)
    path = save_onnx(net, tmp_path / "native.onnx")
    write_sidecar(path, input_size=None, size_multiple=2)
    seg = OnnxSegmenter(path)
    assert seg.input_scale == "native"
    bgr = scene_photo(w=75, h=51)    # odd sizes: padded to 76 x 52, the padding cut off again
    expected = labels_from_logits(direct_logits(net, bgr, (75, 51), pad_to=(76, 52)), (75, 51),
                                  train_ids_of_channels_20())
    assert (seg.segment([Frame(bgr)])[0].labels == expected).mean() > 0.999


def test_label_ids_output_folds_probabilities_into_train_id_bins(tmp_path):
    labels_mod = pytest.importorskip("cityscapesscripts.helpers.labels")
    net = tiny_net(channels=34, seed=11)
    path = save_torchscript(net, tmp_path / "labelids.pt")
    write_sidecar(path, classes="label_ids")
    res = TorchScriptSegmenter(path).segment([Frame(scene_photo())], probabilities=True)[0]
    # The independent label table: cityscapesscripts' labelId -> trainId (255 / -1 = ignored).
    lut = np.array([labels_mod.id2label[i].trainId for i in range(34)])
    lut = np.where((lut < 0) | (lut == 255), 255, lut).astype(np.uint8)
    logits = direct_logits(net, scene_photo(), (64, 40))
    assert (res.labels == labels_from_logits(logits, (120, 80), lut)).mean() > 0.999
    soft = F.softmax(logits, dim=0).numpy()
    binned = np.zeros((20,) + soft.shape[1:], dtype=np.float32)
    for label_id in range(34):
        binned[19 if lut[label_id] == 255 else lut[label_id]] += soft[label_id]
    binned = cv2.resize(np.ascontiguousarray(binned.transpose(1, 2, 0)), (120, 80), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_allclose(res.probabilities, binned, atol=1e-5)


def test_label_output_and_dict_output_and_class_list(tmp_path):
    net = tiny_net(channels=34, seed=13)
    path = save_torchscript(ArgmaxNet(net), tmp_path / "argmax.pt")
    write_sidecar(path, output="labels", classes="label_ids")
    res = TorchScriptSegmenter(path).segment([Frame(scene_photo())], probabilities=True)[0]
    with torch.no_grad():
        x = torch.from_numpy(np.ascontiguousarray(
            ((cv2.resize(scene_photo()[..., ::-1].astype(np.float32), (64, 40)) / 255 - MEAN) / STD)
            .astype(np.float32).transpose(2, 0, 1)))[None]
        idx = net(x).argmax(1)[0].numpy()
    expected = cv2.resize(CITYSCAPES.train_ids_from_label_ids(idx), (120, 80), interpolation=cv2.INTER_NEAREST)
    assert (res.labels == expected).mean() > 0.99
    assert set(np.unique(res.probabilities)) <= {0.0, 1.0}    # hard labels give one-hot probabilities

    three = tiny_net(channels=3, seed=17)
    path = save_torchscript(DictNet(three), tmp_path / "dict.pt")
    write_sidecar(path, classes=[13, 0, 255])
    res = TorchScriptSegmenter(path).segment([Frame(scene_photo())])[0]
    expected = labels_from_logits(direct_logits(three, scene_photo(), (64, 40)), (120, 80),
                                  np.array([13, 0, 255], dtype=np.uint8))
    assert (res.labels == expected).mean() > 0.999
    assert set(np.unique(res.labels)) <= {0, 13, 255}


def test_model_config_errors_name_the_key(tmp_path):
    with pytest.raises(InputError, match="unknown key"):
        ModelConfig.from_dict({"means": [0, 0, 0]}, "m.json")
    with pytest.raises(InputError, match="std"):
        ModelConfig.from_dict({"std": [1, 0, 1]}, "m.json")
    with pytest.raises(InputError, match="input_size"):
        ModelConfig.from_dict({"input_size": [64]}, "m.json")
    path = save_torchscript(tiny_net(channels=7), tmp_path / "seven.pt")
    write_sidecar(path)
    with pytest.raises(InputError, match="7 output channels"):
        TorchScriptSegmenter(path).segment([Frame(scene_photo())])
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    with pytest.raises(InputError, match="TorchScript"):
        TorchScriptSegmenter(tmp_path / "bad.pt")


# ---------------------------------------------------------------------------------------------
# Input scales
# ---------------------------------------------------------------------------------------------

def test_input_scale_geometry():
    cfg = ModelConfig(input_size=(1024, 512), size_multiple=8, target_focal=2262.52 / 2)
    frame = Frame(np.zeros((375, 1242, 3), np.uint8), focal=721.5377)   # a KITTI frame
    factor = (2262.52 / 2) / 721.5377
    g = NetworkSegmenter(cfg, "focal").geometry(frame)
    assert g.valid == (round(1242 * factor), round(375 * factor)) == (1947, 588)
    assert g.padded == (1952, 592)
    assert NetworkSegmenter(cfg, "train").geometry(frame).padded == (1024, 512)
    fit = NetworkSegmenter(cfg, "fit").geometry(frame)
    assert fit.valid == (1024, 309) and fit.padded == (1024, 312)
    assert NetworkSegmenter(cfg, "native").geometry(frame).padded == (1248, 376)
    with pytest.raises(InputError, match="focal"):
        NetworkSegmenter(cfg, "focal").geometry(Frame(frame.bgr))
    with pytest.raises(InputError, match="input_size"):
        NetworkSegmenter(ModelConfig(), "train")


def test_focal_scale_matches_a_direct_run_on_the_scaled_photo(tmp_path):
    net = tiny_net(seed=19)
    path = save_torchscript(net, tmp_path / "f.pt")
    write_sidecar(path, size_multiple=4, target_focal=100.0)
    seg = TorchScriptSegmenter(path, input_scale="focal")
    bgr = scene_photo(w=120, h=80)
    res = seg.segment([Frame(bgr, focal=150.0)])[0]     # scale 2/3: 80 x 53 (+3 rows of padding)
    logits = direct_logits(net, bgr, (80, 53), pad_to=(80, 56))
    expected = labels_from_logits(logits, (120, 80), train_ids_of_channels_20())
    assert res.labels.shape == (80, 120)
    assert (res.labels == expected).mean() > 0.999


# ---------------------------------------------------------------------------------------------
# Pass-through of label images made elsewhere
# ---------------------------------------------------------------------------------------------

@pytest.fixture
def cs_labels():
    return pytest.importorskip("cityscapesscripts.helpers.labels")


def label_id_image(rng, h=30, w=40):
    return rng.integers(0, 34, size=(h, w)).astype(np.uint8)


def test_label_ids_grey_and_auto_detection(tmp_path, rng, cs_labels):
    ids = label_id_image(rng)
    path = tmp_path / "a_labelIds.png"
    cv2.imwrite(str(path), ids)
    expected = np.array([cs_labels.id2label[int(i)].trainId for i in ids.ravel()]).reshape(ids.shape)
    expected = np.where((expected < 0) | (expected == 255), 255, expected)
    out, kind = convert_label_image(path)
    assert kind == "label_ids" and np.array_equal(out, expected)
    plain = tmp_path / "b.png"                    # no name hint: values 19..33 say labelIds
    cv2.imwrite(str(plain), ids)
    assert convert_label_image(plain)[1] == "label_ids"
    assert np.array_equal(convert_label_image(plain, "label_ids")[0], expected)


def test_train_ids_grey_palette_and_colour(tmp_path, rng):
    from PIL import Image

    train = rng.integers(0, 19, size=(30, 40)).astype(np.uint8)
    train[:5] = 255
    cv2.imwrite(str(tmp_path / "grey.png"), train)
    out, kind = convert_label_image(tmp_path / "grey.png")
    assert kind == "train_ids" and np.array_equal(out, train)

    pal = Image.fromarray(train, mode="P")
    pal.putpalette(CITYSCAPES.palette().ravel().tolist())
    pal.save(tmp_path / "pal.png")
    assert cv2.imread(str(tmp_path / "pal.png"), cv2.IMREAD_UNCHANGED).ndim == 3   # OpenCV would expand it
    out, _ = convert_label_image(tmp_path / "pal.png", "train_ids")
    assert np.array_equal(out, train)

    rgb = colorize(train)
    cv2.imwrite(str(tmp_path / "c_color.png"), rgb[..., ::-1])
    out, kind = convert_label_image(tmp_path / "c_color.png")
    assert kind == "color" and np.array_equal(out, train)

    with pytest.raises(InputError, match="outside the label set"):
        bad = train.copy()
        bad[0, 0] = 40
        cv2.imwrite(str(tmp_path / "bad.png"), bad)
        convert_label_image(tmp_path / "bad.png", "train_ids")
    with pytest.raises(InputError, match="colour image"):
        convert_label_image(tmp_path / "c_color.png", "train_ids")


def test_colour_images_with_cityscapes_void_colours(cs_labels, rng):
    # Cityscapes' *_color.png paint every labelId in its own colour; classes outside the 19 are void.
    ids = label_id_image(rng, 20, 20)
    rgb = np.array([cs_labels.id2label[int(i)].color for i in ids.ravel()], dtype=np.uint8).reshape(20, 20, 3)
    expected = CITYSCAPES.train_ids_from_label_ids(ids)
    got = train_ids_from_colors(rgb)
    # labelIds whose colour a train class shares map to that class only if they are that class.
    same = np.array([cs_labels.id2label[int(i)].color in [tuple(c) for c in CITYSCAPES.colors[:-1]] for i in ids.ravel()])
    assert np.array_equal(got.ravel()[~same], np.full((~same).sum(), 255))
    assert np.array_equal(got.ravel()[same & (expected.ravel() != 255)], expected.ravel()[same & (expected.ravel() != 255)])
    with pytest.raises(InputError, match="no Cityscapes class colour"):
        train_ids_from_colors(rng.integers(1, 255, (10, 10, 3)).astype(np.uint8))


def test_pass_through_segmenter_finds_cityscapes_names_and_resizes(tmp_path, rng):
    labels = tmp_path / "gt"
    labels.mkdir()
    train = rng.integers(0, 19, size=(40, 60)).astype(np.uint8)
    cv2.imwrite(str(labels / "aachen_000000_000019_gtFine_labelTrainIds.png"), train)
    seg = PassThroughSegmenter(labels)
    res = seg.segment([Frame(np.zeros((80, 120, 3), np.uint8), name="x/aachen_000000_000019_leftImg8bit.png")],
                      probabilities=True)[0]
    assert res.labels.shape == (80, 120)
    assert np.array_equal(res.labels, cv2.resize(train, (120, 80), interpolation=cv2.INTER_NEAREST))
    assert np.array_equal(res.probabilities.argmax(-1), res.labels) and seg.resized == 1
    with pytest.raises(InputError, match="no label image"):
        seg.segment([Frame(np.zeros((8, 8, 3), np.uint8), name="other.png")])


# ---------------------------------------------------------------------------------------------
# lt-segment over a dataset and a folder
# ---------------------------------------------------------------------------------------------

def make_dataset(root: Path, n=3, size=(64, 40), corrupt=()):
    """A minimal manifest with one camera and one campaign of ``n`` photos (``corrupt`` indices broken)."""
    cdir = root / "c1"
    (cdir / "img").mkdir(parents=True)
    (cdir / "strip.laz").write_bytes(b"")         # not read by lt-segment
    (cdir / "traj.csv").write_text("t,x,y,z,roll,pitch,yaw\n0,0,0,0,0,0,0\n")
    rows = ["image,camera,time"]
    for i in range(n):
        name = f"c1/img/{i:04d}.png"
        if i in corrupt:
            (root / name).write_bytes(b"\x89PNG\r\n\x1a\n garbage")
        else:
            cv2.imwrite(str(root / name), scene_photo(*size, seed=i))
        rows.append(f"{name},cam,{i * 0.1:.3f}")
    (cdir / "images.csv").write_text("\n".join(rows) + "\n")
    (root / "dataset.toml").write_text(
        '[dataset]\nname = "t"\n\n[cameras.cam]\nwidth = %d\nheight = %d\nfx = 80.0\nfy = 80.0\ncx = 32.0\ncy = 20.0\n\n'
        '[[campaigns]]\nname = "c1"\ntrajectory = "c1/traj.csv"\nimages = "c1/images.csv"\nlabels_dir = "c1/labels"\n'
        'strips = ["c1/strip.laz"]\n' % size)
    return root


@pytest.fixture
def model_file(tmp_path):
    net = tiny_net(seed=23)
    path = save_torchscript(net, tmp_path / "model.pt")
    write_sidecar(path)          # input_size 64 x 40 = the photos' size
    return net, path


def test_lt_segment_dataset_writes_labels_probabilities_previews(tmp_path, model_file, capsys):
    from tools.segment import run

    net, model = model_file
    ds = make_dataset(tmp_path / "ds", corrupt=(1,))
    argv = ["--dataset", str(ds), "--model", "torchscript", "--weights", str(model), "--probabilities",
            "--previews", "--batch", "2", "-q"]
    assert run(argv) == 2                    # one corrupt photo: reported, the others done
    err = capsys.readouterr().err
    assert "0001.png" in err and "cannot decode" in err
    labels_dir = ds / "c1" / "labels"
    assert sorted(p.name for p in labels_dir.glob("*.png")) == ["0000.png", "0002.png"]
    for i in (0, 2):
        label = labels_dir / f"{i:04d}.png"
        bins = read_label_image(label, expected_size=(64, 40))          # the spine's reader accepts it
        train = CITYSCAPES.train_ids_from_bins(bins)
        expected = labels_from_logits(direct_logits(net, scene_photo(64, 40, seed=i), (64, 40)), (64, 40),
                                      train_ids_of_channels_20())
        assert (train == expected).mean() > 0.999
        probs = np.load(probability_path(label), allow_pickle=False)
        assert probs.dtype == np.float16 and probs.shape == (40, 64, 20)
        np.testing.assert_allclose(probs.astype(np.float32).sum(-1), 1.0, atol=2e-2)
        assert (probs.argmax(-1) == bins).mean() > 0.99
        assert np.array_equal(read_rgb(preview_path(label)), colorize(train))
        assert read_probabilities(probability_path(label)).shape == (40, 64, 20)

    # Fix the corrupt photo; a rerun does only that one and keeps the others untouched.
    before = (labels_dir / "0000.png").stat().st_mtime_ns
    cv2.imwrite(str(ds / "c1" / "img" / "0001.png"), scene_photo(64, 40, seed=1))
    report = tmp_path / "report.json"
    assert run(argv + ["--report", str(report)]) == 0
    rep = json.loads(report.read_text())
    assert (rep["segmented"], rep["skipped"], rep["failed"]) == (1, 2, [])
    assert (labels_dir / "0000.png").stat().st_mtime_ns == before
    assert run(argv + ["--report", str(report)]) == 2            # the report is not replaced silently
    assert run(argv + ["--report", str(report), "--overwrite"]) == 0
    assert json.loads(report.read_text())["segmented"] == 3


def test_lt_segment_rejects_photos_of_the_wrong_size(tmp_path, model_file, capsys):
    from tools.segment import run

    ds = make_dataset(tmp_path / "ds", n=2)
    cv2.imwrite(str(ds / "c1" / "img" / "0001.png"), scene_photo(50, 30))
    assert run(["--dataset", str(ds), "--model", "torchscript", "--weights", str(model_file[1]), "-q"]) == 2
    assert "camera 'cam' is 64x40" in capsys.readouterr().err
    assert (ds / "c1" / "labels" / "0000.png").is_file()


def test_lt_segment_folder_and_pass_through(tmp_path, model_file, rng, capsys):
    from tools.segment import run

    photos = tmp_path / "photos"
    (photos / "sub").mkdir(parents=True)
    for name in ("a.png", "sub/b.jpg"):
        cv2.imwrite(str(photos / name), scene_photo(64, 40))
    out = photos / "labels"                        # inside the photo tree: never taken for photos
    argv = ["--images", str(photos), "--out", str(out), "--model", "torchscript", "--weights", str(model_file[1]), "-q"]
    assert run(argv) == 0
    assert (out / "a.png").is_file() and (out / "sub" / "b.png").is_file()
    capsys.readouterr()
    assert run(argv) == 0 and capsys.readouterr().out == ""          # -q: no summary line
    assert run(argv[:-1]) == 0 and "2 already done" in capsys.readouterr().out
    assert run(["--images", str(photos), "--out", str(photos), "--weights", str(model_file[1]),
                "--model", "torchscript"]) == 2
    assert "other than --images" in capsys.readouterr().err

    # Pass-through: Cityscapes labelIds made elsewhere become our trainIds.
    ds = make_dataset(tmp_path / "ds", n=2)
    made = tmp_path / "made"
    made.mkdir()
    ids = [label_id_image(rng, 40, 64) for _ in range(2)]
    for i, arr in enumerate(ids):
        cv2.imwrite(str(made / f"{i:04d}_gtFine_labelIds.png"), arr)
    assert run(["--dataset", str(ds), "--model", "labels", "--labels-from", str(made), "-q"]) == 0
    for i, arr in enumerate(ids):
        got = CITYSCAPES.train_ids_from_bins(read_label_image(ds / "c1" / "labels" / f"{i:04d}.png"))
        assert np.array_equal(got, CITYSCAPES.train_ids_from_label_ids(arr))


def test_lt_segment_bad_options_exit_2(tmp_path, model_file, capsys):
    from tools.segment import run

    ds = make_dataset(tmp_path / "ds", n=1)
    assert run(["--dataset", str(ds), "--model", "espnet"]) == 2
    assert "--weights" in capsys.readouterr().err
    assert run(["--images", str(ds)]) == 2
    assert run(["--images", str(ds / "c1" / "img"), "--out", str(tmp_path / "o"), "--weights",
                str(model_file[1]), "--model", "torchscript", "--input-scale", "focal"]) == 2
    assert "--focal" in capsys.readouterr().err
    assert run(["--dataset", str(ds), "--weights", str(tmp_path / "missing.pth")]) == 2
    assert "weight file not found" in capsys.readouterr().err


def test_missing_torch_raises_with_install_hint(monkeypatch):
    from toolkit.segment._deps import require_torch

    monkeypatch.setitem(sys.modules, "torch", None)      # makes `import torch` fail
    with pytest.raises(MissingDependencyError, match=r"lidar-label-transfer\[segment\]"):
        require_torch()
    with pytest.raises(MissingDependencyError):
        ModelSpec("espnet", "w.pth").build()


def test_throughput_function_and_input_scale_copy(tmp_path):
    from toolkit.bench.segment import segmenter_throughput

    path = save_torchscript(tiny_net(), tmp_path / "b.pt")
    write_sidecar(path, size_multiple=2)
    seg = TorchScriptSegmenter(path)
    rep = segmenter_throughput(seg, size=(64, 40), batch=2, repeats=1, warmup=0)
    assert rep["images_per_second"] > 0 and rep["cpu_seconds_per_image"] >= 0 and rep["batch"] == 2
    native = seg.with_input_scale("native")
    assert native.module is seg.module and (native.input_scale, seg.input_scale) == ("native", "train")
    frame = Frame(scene_photo(w=90, h=60))
    assert native.geometry(frame).padded == (90, 60) and seg.geometry(frame).padded == (64, 40)


@pytest.mark.slow
def test_lt_bench_segmentation_case():
    from toolkit.bench.segment import bench_espnet_variants as bench_segmentation

    m = bench_segmentation(0.3)       # real weights when ../shared/data is there, random ones otherwise
    assert m.name == "segmentation" and m.ours > 0 and m.baseline > 0
    assert m.extra["decoder_cpu_seconds_per_image"] > m.extra["encoder_cpu_seconds_per_image"] * 0.5


def test_without_torch_pass_through_works_and_espnet_says_how_to_install(tmp_path, rng):
    import subprocess

    ds = make_dataset(tmp_path / "ds", n=1)
    made = tmp_path / "made"
    made.mkdir()
    cv2.imwrite(str(made / "0000.png"), rng.integers(0, 19, (40, 64)).astype(np.uint8))
    script = (
        "import sys; sys.modules['torch'] = None\n"          # as if torch were not installed
        "from tools.segment import run\n"
        f"a = run(['--dataset', {str(ds)!r}, '--model', 'labels', '--labels-from', {str(made)!r}, '-q'])\n"
        f"b = run(['--dataset', {str(ds)!r}, '--model', 'espnet', '--weights', 'w.pth', '--overwrite', '-q'])\n"
        "print(a, b)\n")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1], timeout=300)
    assert out.stdout.splitlines()[-1].split() == ["0", "2"], out.stderr
    assert "pip install 'lidar-label-transfer[segment]'" in out.stderr
    assert (ds / "c1" / "labels" / "0000.png").is_file()


# -- blocks of images as Dask tasks ------------------------------------------------------------

def test_lt_segment_on_two_dask_workers_gives_the_same_labels(tmp_path, model_file, capsys):
    """Blocks of images on an embedded 2-worker LocalCluster (one torch thread each) write the same
    label PNGs and probabilities, byte for byte, as one in-process run; a bad photo is still one line."""
    from tools.segment import run

    _, model = model_file
    outputs = {}
    for name, extra in (("sync", ["--threads", "1"]), ("dask", ["--workers", "2", "--block", "2"])):
        ds = make_dataset(tmp_path / name, n=7, corrupt=(4,))
        report = tmp_path / f"{name}.json"
        code = run(["--dataset", str(ds), "--model", "torchscript", "--weights", str(model), "--probabilities",
                    "--report", str(report), "-q"] + extra)
        assert code == 2 and "0004.png" in capsys.readouterr().err
        rep = json.loads(report.read_text())
        assert (rep["total"], rep["segmented"], len(rep["failed"])) == (7, 6, 1)
        labels = ds / "c1" / "labels"
        outputs[name] = {p.name: p.read_bytes() for p in sorted(labels.glob("*")) if p.is_file()}
    assert sorted(outputs["sync"]) == sorted(outputs["dask"]) and len(outputs["sync"]) == 12   # 6 PNG + 6 npy
    assert outputs["sync"] == outputs["dask"]
    assert len({v for k, v in outputs["sync"].items() if k.endswith(".png")}) > 1   # not trivially equal


def test_segment_blocks_build_the_model_once_per_process(tmp_path, model_file):
    from toolkit.parallel import Executor
    from toolkit.segment.models import ModelSpec
    from toolkit.segment.jobs import jobs_for_dataset, segment_in_blocks, segmenter_for

    _, model = model_file
    spec = ModelSpec("torchscript", str(model))
    first = segmenter_for(spec)
    assert segmenter_for(ModelSpec("torchscript", str(model))) is first       # same spec: same model object
    ds = make_dataset(tmp_path / "ds", n=5)
    with Executor("sync") as ex:
        rep = segment_in_blocks(spec, jobs_for_dataset(ds), ex, block=2)
    assert (rep.segmented, rep.outputs["blocks"]) == (5, 3) and segmenter_for(spec) is first
    again = segment_in_blocks(spec, jobs_for_dataset(ds), Executor("sync"), block=2)
    assert (again.segmented, again.skipped, again.outputs["blocks"]) == (0, 5, 0)   # done images: no tasks
    os.utime(model, ns=(1, 1))                                                     # a new model file is reloaded
    assert segmenter_for(spec) is not first
    with pytest.raises(InputError, match="--block"):
        segment_in_blocks(spec, jobs_for_dataset(ds), Executor("sync"), block=0)


# -- the stage as a library call -------------------------------------------------------------------

@pytest.mark.parametrize("label", ["../outside/0000.png", "/tmp/lt-outside-{uid}/0000.png"])
def test_label_column_outside_the_dataset_is_refused_before_writing(tmp_path, rng, capsys, label):
    """A 'label' path in images.csv that leaves the dataset directory (.. or absolute) is one error line
    naming the row, and nothing is written anywhere."""
    from tools.segment import run

    ds = make_dataset(tmp_path / "ds", n=2)
    made = tmp_path / "made"
    made.mkdir()
    for i in range(2):
        cv2.imwrite(str(made / f"{i:04d}.png"), rng.integers(0, 19, (40, 64)).astype(np.uint8))
    label = label.format(uid=tmp_path.name)
    rows = (ds / "c1" / "images.csv").read_text().splitlines()
    rows = [rows[0] + ",label", rows[1] + ",c1/labels/0000.png", rows[2] + f",{label}"]
    (ds / "c1" / "images.csv").write_text("\n".join(rows) + "\n")
    assert run(["--dataset", str(ds), "--model", "labels", "--labels-from", str(made), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "images.csv row 3" in err[0]
    assert "outside the dataset directory" in err[0] and "labels_dir" in err[0]
    target = (ds / label) if not label.startswith("/") else Path(label)
    assert not target.exists() and not target.parent.exists()
    assert not (ds / "c1" / "labels").exists()        # checked before the first image is written


def test_segment_run_is_the_cli_without_argv(tmp_path, model_file):
    """toolkit.segment.run with SegmentOptions writes the same label PNGs as lt-segment, for a dataset
    and for a folder; the options' defaults are the CLI's."""
    from tools.segment import build_parser, run as cli
    from toolkit import segment
    from toolkit.options import options_from_mapping

    _, model = model_file
    args = build_parser().parse_args(["--dataset", "x"])
    for name in ("model", "batch", "block", "device", "label_kind", "threads"):
        assert getattr(args, name) == getattr(segment.SegmentOptions(), name), name
    a, b = make_dataset(tmp_path / "a", n=3), make_dataset(tmp_path / "b", n=3)
    assert cli(["--dataset", str(a), "--model", "torchscript", "--weights", str(model), "--probabilities", "-q"]) == 0
    opts = options_from_mapping(segment.SegmentOptions, {"model": "torchscript", "weights": str(model),
                                                         "probabilities": True}, "test")
    rep = segment.run(b, opts, report=tmp_path / "rep.json")
    assert isinstance(rep, segment.SegmentReport) and (rep.total, rep.segmented, rep.failed) == (3, 3, ())
    assert json.loads((tmp_path / "rep.json").read_text())["segmented"] == 3
    files = lambda root: {p.name: p.read_bytes() for p in sorted((root / "c1" / "labels").glob("*"))  # noqa: E731
                          if p.is_file()}                       # labels and probabilities (not confidence/)
    assert files(a) == files(b) and len(files(a)) == 6
    again = segment.run(b, opts)                               # done images are skipped
    assert (again.segmented, again.skipped) == (0, 3)
    with pytest.raises(InputError, match="report exists already"):
        segment.run(b, opts, report=tmp_path / "rep.json")
    folder = segment.run(images=a / "c1" / "img", out=tmp_path / "folder", options=opts)
    assert folder.segmented == 3
    assert (tmp_path / "folder" / "0000.png").read_bytes() == (a / "c1" / "labels" / "0000.png").read_bytes()
    with pytest.raises(InputError, match="needs --out"):
        segment.run(images=a / "c1" / "img", options=opts)
    with pytest.raises(InputError, match="one source"):
        segment.run(options=opts)
    assert "Segmentation" in rep.markdown() and rep.summary_line() == rep.summary()


def test_pipeline_segment_stage_writes_into_its_own_directory(tmp_path, model_file):
    """The pipeline's [segment] stage (library call, no argv) segments through a relocated manifest:
    labels in the stage directory, byte-identical to lt-segment's on the source, the source untouched."""
    import copy

    from tools.pipeline import stage_segment
    from tools.segment import run as cli
    from toolkit.dataset import open_dataset
    from toolkit.pipeline import StageContext
    from toolkit.pipeline.config import DEFAULTS

    _, model = model_file
    src, ref = make_dataset(tmp_path / "src", n=3), make_dataset(tmp_path / "ref", n=3)
    before = sorted(p.relative_to(src) for p in src.rglob("*"))
    options = {k: v for k, v in copy.deepcopy(DEFAULTS["segment"]).items() if k != "enabled"}
    options.update(model="torchscript", weights=str(model), variant="decoder", probabilities=True)
    stage = tmp_path / "out" / "02_segment"
    stage.mkdir(parents=True)
    config = {"dataset": str(src), "_logs": tmp_path / "out" / "logs",
              "execution": {"scheduler": "sync", "workers": 1}}
    assert stage_segment(StageContext(stage, options, {}, config, None)) == {}
    assert sorted(p.relative_to(src) for p in src.rglob("*")) == before
    ds = open_dataset(stage / "dataset.toml")
    assert ds.campaigns[0].labels_dir == stage / "labels" / "c1"
    assert [im.path for im in ds.campaigns[0].images] == [im.path.resolve() for im in open_dataset(src).campaigns[0].images]
    assert cli(["--dataset", str(ref), "--model", "torchscript", "--weights", str(model), "--probabilities", "-q"]) == 0
    made = {p.name: p.read_bytes() for p in sorted((stage / "labels" / "c1").glob("*")) if p.is_file()}
    assert made == {p.name: p.read_bytes() for p in sorted((ref / "c1" / "labels").glob("*")) if p.is_file()} and len(made) == 6
    assert "3 segmented" in (tmp_path / "out" / "logs" / "segment.log").read_text()
