"""ESPNet / ESPNet-C against the real Cityscapes weights and the reference label maps in
../shared/data/espnet_cityscapes (skips cleanly without it).

The reference maps were made by an independent implementation of the same specification; a wrong
layer or concatenation order still loads the weights strictly but disagrees on most pixels.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conftest import shared_path  # noqa: E402
from toolkit.errors import InputError  # noqa: E402
from toolkit.segment.espnet import ESPNet, ESPNetC, inspect_state_dict, load_espnet  # noqa: E402
from toolkit.segment.models import ESPNetSegmenter, Frame  # noqa: E402

pytestmark = [pytest.mark.shared_data, pytest.mark.usefixtures("one_torch_thread")]

IMAGES = {
    "kitti_000000": ("kitti_object", "training", "image_2", "000000.png"),
    "kitti_000002": ("kitti_object", "training", "image_2", "000002.png"),
    "nuscenes_CAM_FRONT": ("nuscenes_sample", "n015-2018-07-24-11-22-45+0800__CAM_FRONT__1532402927612460.jpg"),
    "nuscenes_CAM_BACK": ("nuscenes_sample", "n015-2018-07-24-11-22-45+0800__CAM_BACK__1532402927637525.jpg"),
}
# Two images per variant in the default run (one KITTI, one nuScenes); the rest with -m slow.
FAST = {"kitti_000000", "nuscenes_CAM_FRONT"}


def weights(variant: str, q: int):
    return shared_path("espnet_cityscapes", variant, f"espnet_p_2_q_{q}.pth")


@pytest.fixture(scope="module")
def segmenters():
    cache = {}

    def get(variant):
        if variant not in cache:
            cache[variant] = ESPNetSegmenter(weights(variant, 8), variant=variant)
        return cache[variant]
    return get


def photo(name: str) -> Frame:
    path = shared_path(*IMAGES[name])
    return Frame(cv2.imread(str(path), cv2.IMREAD_COLOR), name=str(path))


CASES = [pytest.param(v, n, marks=() if n in FAST else pytest.mark.slow, id=f"{v}-{n}")
         for v in ("decoder", "encoder") for n in IMAGES]


@pytest.mark.parametrize("variant,name", CASES)
def test_reproduces_reference_map(segmenters, variant, name):
    ref_path = shared_path("espnet_cityscapes", "reference", f"{name}__{variant}_q8.png")
    ref = cv2.imread(str(ref_path), cv2.IMREAD_UNCHANGED)
    frame = photo(name)
    result = segmenters(variant).segment([frame], probabilities=True)[0]
    assert result.labels.shape == ref.shape == frame.bgr.shape[:2]
    agreement = float((result.labels == ref).mean())
    assert agreement > 0.999, f"{variant} {name}: {agreement:.5f} of pixels agree with the reference"
    # The map holds several classes (not a constant), and probabilities are proper distributions.
    assert len(np.unique(result.labels)) >= 5
    probs = result.probabilities
    assert probs.shape == ref.shape + (20,) and probs.min() >= 0
    np.testing.assert_allclose(probs.sum(axis=-1), 1.0, atol=1e-4)


@pytest.mark.parametrize("variant", ["decoder", "encoder"])
@pytest.mark.parametrize("q", [3, 5])
def test_strict_loading_q3_q5(variant, q):
    model, info = load_espnet(weights(variant, q), variant=variant)
    assert (info.variant, info.p, info.q) == (variant, 2, q)
    assert isinstance(model, ESPNet if variant == "decoder" else ESPNetC)
    blocks = model.encoder.level3 if variant == "decoder" else model.level3
    assert len(blocks) == q
    # Every checkpoint tensor went into the model (strict load), none left at its initial value.
    state = torch.load(weights(variant, q), map_location="cpu", weights_only=True)
    mine = model.state_dict()
    for key, tensor in state.items():
        tiny = torch.finfo(torch.float32).tiny
        expected = torch.where(tensor.abs() < tiny, torch.zeros_like(tensor), tensor)
        assert torch.equal(mine[key], expected), key
    with torch.inference_mode():
        out = model(torch.zeros(1, 3, 64, 128))
    stride = 1 if variant == "decoder" else 8
    assert tuple(out.shape) == (1, 20, 64 // stride, 128 // stride) and torch.isfinite(out).all()


def test_strict_loading_rejects_missing_keys_and_wrong_variant(tmp_path):
    state = torch.load(weights("encoder", 3), map_location="cpu", weights_only=True)
    assert inspect_state_dict(state) == ("encoder", 2, 3)
    with pytest.raises(InputError, match="--variant decoder"):
        load_espnet(weights("encoder", 3), variant="decoder")
    broken = dict(state)
    del broken["b3.act.weight"]
    path = tmp_path / "broken.pth"
    torch.save(broken, path)
    with pytest.raises(InputError, match="does not match"):
        load_espnet(path)
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="cannot read"):
        load_espnet(tmp_path / "junk.pth")


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["decoder", "encoder"])
@pytest.mark.parametrize("q", [3, 5])
def test_q3_q5_segment_like_q8(variant, q):
    # Smaller models of the same family agree with the q=8 map on most of a real street scene
    # (measured 0.67-0.76); a mis-wired network agrees on far fewer.
    ref = cv2.imread(str(shared_path("espnet_cityscapes", "reference", f"nuscenes_CAM_FRONT__{variant}_q8.png")),
                     cv2.IMREAD_UNCHANGED)
    labels = ESPNetSegmenter(weights(variant, q)).segment([photo("nuscenes_CAM_FRONT")])[0].labels
    assert (labels == ref).mean() > 0.6
