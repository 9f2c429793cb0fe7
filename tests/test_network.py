import pytest
import torch

from pointvotenet.config import preset
from pointvotenet.network import FoldedPointVoteNet, PointVoteNet


@pytest.mark.parametrize("name", ["cpu", "paper"])
def test_folded_network_matches_the_trained_one(name):
    torch.manual_seed(0)
    config = preset(name).network
    net = PointVoteNet(10, 20, config)
    net.train()
    with torch.no_grad():  # give the batch norms non-trivial running statistics
        for _ in range(3):
            net(torch.randn(8, 10, 64) * 2 + 0.5)
    net.eval()
    folded = FoldedPointVoteNet(net)
    x = torch.randn(4, 10, 64)
    with torch.inference_mode():
        logit, seg = net(x)
        logit_f, seg_f = folded(x)
        assert seg.shape == seg_f.shape == (4, 21, 64)
        assert torch.allclose(logit, logit_f, atol=1e-4) and torch.allclose(seg, seg_f, atol=1e-4)
        assert torch.allclose(net.classify(x), folded.classify(x), atol=1e-4)


def test_folded_network_in_bfloat16_stays_close_to_float32():
    torch.manual_seed(1)
    net = PointVoteNet(7, 12, preset("fast").network).eval()
    x = torch.randn(8, 7, 256)
    with torch.inference_mode():
        logit, seg = FoldedPointVoteNet(net)(x)
        logit_b, seg_b = FoldedPointVoteNet(net, torch.bfloat16)(x)
    assert logit_b.dtype == seg_b.dtype == torch.float32  # outputs come back in float32
    # bfloat16 keeps 8 bits of mantissa: about 2-3 significant digits through five layers.
    assert torch.allclose(logit, logit_b, atol=0.05 * float(logit.abs().max()) + 1e-3)
    assert (seg.argmax(dim=1) == seg_b.argmax(dim=1)).float().mean() > 0.9
