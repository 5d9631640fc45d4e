"""ESPNetv2 with its shape-dependent choices fixed (:func:`toolkit.segment.espnetv2.set_static_shapes`):
``torch.fx`` traces it (what FX-graph int8 quantization needs), the traced graph and the fixed model
compute exactly what the plain graph computes, and the fixed model refuses another size instead of
computing a wrong one. (int8 itself was measured and not adopted: docs/results/espnetv2_speed.md.)"""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from toolkit.segment import espnetv2  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize("width,size", [(2.0, (160, 96)), (1.5, (208, 80))])
def test_static_graph_traces_and_matches_plain(width, size):
    torch.manual_seed(3)
    model = espnetv2.ESPNetv2(espnetv2.WIDTHS[width]).eval()
    w, h = size
    x = torch.randn(1, 3, h, w, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        plain, plain_half = model(x), model(x, full_size=False)
    espnetv2.set_static_shapes(model, size)
    traced = torch.fx.symbolic_trace(model, concrete_args={"full_size": True})
    # Tracing went through every block: no shape-dependent Python left as a call_module leaf.
    assert sum(n.op == "call_module" for n in traced.graph.nodes) > 100
    with torch.no_grad():
        assert torch.equal(model(x), plain)
        assert torch.equal(model(x, full_size=False), plain_half)
        assert torch.equal(traced(x), plain)


def test_static_model_refuses_another_size():
    model = espnetv2.ESPNetv2(espnetv2.WIDTHS[2.0]).eval()
    espnetv2.set_static_shapes(model, (128, 64))
    with torch.no_grad(), pytest.raises(ValueError, match="fixed to 128x64"):
        model(torch.zeros(1, 3, 96, 160))
