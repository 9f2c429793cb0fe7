import pytest
import torch

from pointvotenet.config import preset
from pointvotenet.model.network import FoldedPointVoteNet, PointVoteNet, fused_linear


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


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_fused_linear_layers_give_the_products_of_addmm(dtype):
    """The folded network's oneDNN fused layers (bias and ReLU inside the product) against
    the same layers as addmm and relu_."""
    if fused_linear(dtype) is None:
        pytest.skip(f"this PyTorch build or CPU has no oneDNN linear in {dtype}")
    torch.manual_seed(3)
    net = PointVoteNet(10, 8, preset("fast").network).eval()
    x = torch.randn(6, 10, 128)
    fused, plain = FoldedPointVoteNet(net, dtype), FoldedPointVoteNet(net, dtype)
    plain.fused = False
    with torch.inference_mode():
        (logit, seg), (logit_p, seg_p) = fused(x), plain(x)
    tolerance = 1e-5 if dtype == torch.float32 else 2e-2
    assert torch.allclose(logit, logit_p, atol=tolerance * float(logit_p.abs().max()))
    assert torch.allclose(seg, seg_p, atol=tolerance * float(seg_p.abs().max()))


def test_pytorch_cpu_build_has_the_fused_float32_linear():
    """The pip CPU wheels ship oneDNN; without it the folded network falls back to addmm."""
    if not torch.backends.mkldnn.is_available():
        pytest.skip("this PyTorch build has no oneDNN")
    assert fused_linear(torch.float32) is not None


def _by_convolution(net, x):
    """The reference: the network's module stacks themselves, on ``(B, C, N)``."""
    x = torch.cat([x[:, :3] * net.xyz_scale, x[:, 3:]], dim=1)
    if net.input_transform is not None:
        T = net.input_transform(x[:, :3])
        x = torch.cat([T @ x[:, :3], T @ x[:, 3:6], x[:, 6:]], dim=1)
    local = net.point_features(x)
    g = net.global_features(local).max(dim=2, keepdim=True).values
    return net.classifier(g)[:, 0, 0], net.segmenter(torch.cat([local, g.expand(-1, -1, local.shape[2])], dim=1))


@pytest.mark.parametrize("name", ["fast", "paper"])
def test_row_wise_network_is_the_convolutional_one(name):
    """The network runs its 1x1 convolutions as products over point rows: the same outputs,
    gradients and batch-norm statistics as the module stacks on (B, C, N)."""
    import copy

    torch.manual_seed(2)
    net = PointVoteNet(7, 9, preset(name).network)
    for m in net.modules():
        if isinstance(m, torch.nn.Dropout):
            m.p = 0.0  # no random draws, so that both see the same maps
    twin = copy.deepcopy(net)
    x = torch.randn(4, 7, 48)
    outputs, reference = net(x), _by_convolution(twin, x)  # training mode: batch statistics
    for a, b in zip(outputs, reference):
        assert a.shape == b.shape and torch.allclose(a, b, atol=1e-5)
    (outputs[0].sum() + outputs[1].square().mean()).backward()
    (reference[0].sum() + reference[1].square().mean()).backward()
    for p, q in zip(net.parameters(), twin.parameters()):  # float32 sums in another order
        assert float((p.grad - q.grad).abs().max()) <= 1e-2 * float(q.grad.abs().max()) + 1e-6
    for a, b in zip(net.buffers(), twin.buffers()):  # running statistics and batch counts
        assert torch.allclose(a.double(), b.double(), atol=1e-6)
    net.eval(), twin.eval()
    with torch.no_grad():
        for a, b in zip(net(x), _by_convolution(twin, x)):
            assert torch.allclose(a, b, atol=1e-5)
