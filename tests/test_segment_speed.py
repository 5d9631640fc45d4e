"""ESPNetv2's CPU inference graph (:func:`toolkit.segment.espnetv2.optimize_for_cpu`) computes the
network as specified: the same logits up to float rounding as the plain graph, for both widths and
for sizes whose pyramid pooling does and does not divide evenly. (Speed is measured by lt-bench's
``segmentation_espnetv2`` case, never in a test; the reference maps are checked through the default
segmenter, which runs this graph, in tests/test_segment_espnetv2.py.)"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conftest import shared_path  # noqa: E402
from toolkit.segment import espnetv2  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _random_model(width: float, seed: int):
    """A plain ESPNetv2 with random weights and BatchNorm statistics (negative scales included)."""
    torch.manual_seed(seed)
    model = espnetv2.ESPNetv2(espnetv2.WIDTHS[width])
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.weight.uniform_(-1.5, 1.5)
                m.bias.uniform_(-0.5, 0.5)
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
            elif isinstance(m, torch.nn.PReLU):
                m.weight.uniform_(-0.3, 0.5)
    return model.eval()


def _compare(plain, fast, size, seed=0):
    w, h = size
    x = torch.randn(1, 3, h, w, generator=torch.Generator().manual_seed(seed))
    with torch.inference_mode():
        a = plain(x)
        b = fast(x.contiguous(memory_format=torch.channels_last))
    assert a.shape == b.shape == (1, espnetv2.NUM_CLASSES, h, w)
    return a, b


@pytest.mark.parametrize("width,size", [(2.0, (128, 64)), (1.5, (96, 80)), (2.0, (160, 48))])
def test_fast_graph_computes_the_plain_network(width, size):
    import copy

    plain = _random_model(width, seed=int(width * 10))
    fast = espnetv2.optimize_for_cpu(copy.deepcopy(plain))
    assert not any(isinstance(m, (espnetv2.Shuffle, espnetv2.EfficientPyrPool, torch.nn.Conv2d)) for m in fast.modules())
    a, b = _compare(plain, fast, size)
    scale = float(a.abs().max())
    assert float((a - b).abs().max()) < 1e-4 * scale, float((a - b).abs().max()) / scale
    # A wrong fold (say the shuffle's stage order reversed) moves the logits by far more.
    broken = copy.deepcopy(fast)
    with torch.no_grad():
        broken.bu_dec_l4.merges[0].weight.mul_(-1.0)
    _, c = _compare(plain, broken, size)
    assert float((a - c).abs().max()) > 1e-2 * scale


@pytest.mark.shared_data
@pytest.mark.parametrize("width", ["2.0", "1.5"])
def test_fast_graph_with_the_authors_weights(width):
    path = shared_path("espnetv2_cityscapes", f"espnetv2_s_{width}_city_1024x512.pth")
    plain, _ = espnetv2.load_espnetv2(path)
    fast, _ = espnetv2.load_espnetv2(path)
    espnetv2.optimize_for_cpu(fast)
    a, b = _compare(plain, fast, (256, 128), seed=1)
    assert float((a - b).abs().max()) < 1e-4 * float(a.abs().max())
    assert float((a.argmax(1) == b.argmax(1)).float().mean()) >= 0.9999


@pytest.mark.shared_data
def test_segmenter_plain_option_runs_the_specified_graph():
    from toolkit.segment.models import ESPNetv2Segmenter, Frame

    path = shared_path("espnetv2_cityscapes", "espnetv2_s_1.5_city_1024x512.pth")
    fast = ESPNetv2Segmenter(path, input_size=(256, 128))
    plain = ESPNetv2Segmenter(path, input_size=(256, 128), optimized=False, fuse=False, channels_last=False)
    assert fast.describe()["optimized"] and not plain.describe()["optimized"]
    assert not any(isinstance(m, espnetv2.FastConv) for m in plain.module.modules())
    rng = np.random.default_rng(0)
    import cv2

    photo = cv2.resize(rng.integers(0, 256, (12, 20, 3)).astype(np.uint8), (300, 180))
    frame = Frame(photo, name="blobs")
    a = fast.segment([frame], probabilities=True)[0]
    b = plain.segment([frame], probabilities=True)[0]
    assert (a.labels == b.labels).mean() >= 0.999
    np.testing.assert_allclose(a.probabilities, b.probabilities, atol=1e-4)


@pytest.mark.parametrize("out_size", [(1242, 375), (100, 37), (256, 128)])
def test_labels_from_half_logits_match_upsampling_then_argmax(out_size):
    import cv2

    from toolkit.segment.models import channel_train_ids

    rng = np.random.default_rng(3)
    half = rng.normal(size=(20, 32, 64)).astype(np.float32)
    lut = channel_train_ids("train_ids", 20)
    full = torch.nn.functional.interpolate(torch.from_numpy(half)[None], size=(64, 128), mode="bilinear",
                                           align_corners=True)[0].numpy()
    expected = cv2.resize(lut[full.argmax(0)], out_size, interpolation=cv2.INTER_NEAREST)
    got = espnetv2.labels_from_half(half, (128, 64), out_size, lut)
    assert got.shape == expected.shape == (out_size[1], out_size[0])
    assert (got == expected).mean() >= 0.9999 and (got == 255).any()
    # Channel-last memory (what the segmenter hands over) gives the same map.
    hwc = np.ascontiguousarray(half.transpose(1, 2, 0))
    assert (espnetv2.labels_from_half(hwc.transpose(2, 0, 1), (128, 64), out_size, lut) == got).all()
