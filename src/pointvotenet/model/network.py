"""PointNet (Qi et al., CVPR 2017) with one shared encoder, a classification and a segmentation head.

Input ``(B, C, N)``: per point centred xyz (m), normal, curvature[, rgb]. The encoder is a
shared per-point MLP (1x1 convolutions with batch norm and ReLU); its max-pooled global
feature feeds the binary classifier (one logit: is the object in this sphere?) and, joined to
every point's early feature, the (K+1)-way point segmenter (background or keypoint 1..K).
Coordinates enter multiplied by a fixed ``xyz_scale`` (10: decimetres), so that they
weigh like the unit normals and colours; a constant, unlike per-sample normalisation, keeps
the metric scale. The optional input transform (a T-Net predicting a 3x3 matrix) rotates xyz and normals alike.
"""
from __future__ import annotations

import functools

import torch
from torch import nn
from torch.nn import functional as F

from pointvotenet.config import NetworkConfig


def _mlp(widths: list[int], dropout: float = 0.0, last_plain: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(widths) - 1):
        plain = last_plain and i == len(widths) - 2
        layers.append(nn.Conv1d(widths[i], widths[i + 1], 1, bias=plain))
        if not plain:
            layers += [nn.BatchNorm1d(widths[i + 1]), nn.ReLU(inplace=True)]
            if dropout > 0:
                layers.append(nn.Dropout(dropout))
    return nn.Sequential(*layers)


class InputTransform(nn.Module):
    """T-Net: predicts a 3x3 matrix (initialised to the identity) from the xyz coordinates."""

    def __init__(self, widths: tuple[int, ...]):
        super().__init__()
        self.features = _mlp([3, *widths])
        self.head = nn.Linear(widths[-1], 9)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        g = self.features(xyz).max(dim=2).values
        return self.head(g).view(-1, 3, 3) + torch.eye(3, device=xyz.device, dtype=xyz.dtype)


class PointVoteNet(nn.Module):
    """Joint classifier and segmenter.

    Args:
        in_channels: 7 (xyz, normal, curvature) or 10 (with rgb).
        num_keypoints: K; the segmenter has K + 1 outputs (0 is background).
        config: widths and dropout.
    """

    def __init__(self, in_channels: int, num_keypoints: int, config: NetworkConfig):
        super().__init__()
        self.in_channels = in_channels
        self.num_keypoints = num_keypoints
        self.xyz_scale = config.xyz_scale
        enc = list(config.encoder_widths)
        self.input_transform = InputTransform(tuple(config.input_transform_widths)) if config.input_transform else None
        self.point_features = _mlp([in_channels, *enc[: config.point_feature_layer]])
        self.global_features = _mlp(enc[config.point_feature_layer - 1:])
        self.classifier = nn.Sequential(
            _mlp([enc[-1], *config.classifier_widths], dropout=config.dropout),
            nn.Conv1d(config.classifier_widths[-1], 1, 1),
        )
        point_width = enc[config.point_feature_layer - 1]
        self.segmenter = nn.Sequential(
            _mlp([point_width + enc[-1], *config.segmenter_widths]),
            nn.Conv1d(config.segmenter_widths[-1], num_keypoints + 1, 1),
        )

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-point features ``(B * N, D)`` (point-major rows) and global features ``(B, G)`` of
        ``x (B, C, N)``.

        The 1x1 convolutions run as matrix products over the rows of all points (the same
        maps and batch statistics as ``conv1d`` over ``(B, C, N)``, faster to train on CPUs:
        137 against 166 ms per batch of the ``fast`` preset, docs/results.md).
        """
        b, _, n = x.shape
        x = torch.cat([x[:, :3] * self.xyz_scale, x[:, 3:]], dim=1)
        if self.input_transform is not None:
            T = self.input_transform(x[:, :3])
            x = torch.cat([T @ x[:, :3], T @ x[:, 3:6], x[:, 6:]], dim=1)
        local = _rows(self.point_features, x.transpose(1, 2).reshape(b * n, -1))
        # max(relu(x)) = relu(max(x)), with the same gradients: the last ReLU runs on the B
        # pooled rows. The maximum's gradient goes to one point (``max``'s index), not shared
        # among ties as ``amax``'s, whose backward pass costs a tenth of a training step.
        *layers, last = [m for m in self.global_features.modules() if not isinstance(m, nn.Sequential)]
        if not isinstance(last, nn.ReLU):
            layers, last = [*layers, last], None
        g = _rows(layers, local).reshape(b, n, -1).max(dim=1).values
        return local, (F.relu(g) if last is not None else g)

    def classify(self, x: torch.Tensor) -> torch.Tensor:
        """``(B,)`` object-presence logits; skips the segmentation head (proposal stage)."""
        _, g = self.encode(x)
        return _rows(self.classifier, g)[:, 0]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B,)`` classification logits and ``(B, K + 1, N)`` segmentation logits.

        The segmenter's first layer reads each point's feature joined to the global one. Its
        product is split in two: the point part over the ``B * N`` rows, the global part once
        per sample, added to each of its points (the same map as the product of the joined
        rows, without a product over ``N`` copies of the global feature: a third of the
        ``fast`` preset's arithmetic per point, docs/results.md)."""
        b, _, n = x.shape
        local, g = self.encode(x)
        first, *rest = [m for m in self.segmenter.modules() if not isinstance(m, nn.Sequential)]
        w = first.weight[:, :, 0]
        d = local.shape[1]
        rows = (F.linear(local, w[:, :d]).reshape(b, n, -1) + F.linear(g, w[:, d:], first.bias)[:, None, :])
        seg = _rows(rest, rows.reshape(b * n, -1)).reshape(b, n, -1).transpose(1, 2)
        return _rows(self.classifier, g)[:, 0], seg


def _rows(module: nn.Module | list[nn.Module], rows: torch.Tensor) -> torch.Tensor:
    """A stack of 1x1 convolutions, batch norms, ReLUs and dropouts (a module, or a list of
    them) applied to ``(R, C)`` rows (each row one point), with the modules' own parameters,
    statistics and modes."""
    for m in module.modules() if isinstance(module, nn.Module) else module:
        if isinstance(m, nn.Conv1d):
            rows = F.linear(rows, m.weight[:, :, 0], m.bias)
        elif isinstance(m, nn.BatchNorm1d):
            momentum = m.momentum
            if m.training and m.track_running_stats:  # as nn.BatchNorm1d counts its batches
                m.num_batches_tracked.add_(1)
                momentum = momentum if momentum is not None else 1.0 / float(m.num_batches_tracked)
            rows = F.batch_norm(rows, m.running_mean, m.running_var, m.weight, m.bias,
                                m.training or not m.track_running_stats, momentum or 0.0, m.eps)
        elif isinstance(m, nn.ReLU):
            rows = F.relu(rows)
        elif isinstance(m, nn.Dropout):
            rows = F.dropout(rows, m.p, m.training)
    return rows


class FoldedPointVoteNet:
    """An inference-only copy of a trained :class:`PointVoteNet`, several times faster on CPUs.

    Each 1x1 convolution and the batch norm after it are folded into one affine map
    (eval-mode statistics), and the layers run as matrix products over ``(B * N, C)`` rows
    instead of ``conv1d`` over ``(B, C, N)``. Dropout is the identity at inference.
    Outputs equal the original network's in ``eval()`` mode up to float rounding.

    With ``dtype=torch.bfloat16`` the products run in bfloat16 (8-bit mantissa, float32
    range), which CPUs with AMX or AVX512-BF16 compute several times faster; the outputs are
    returned as float32.

    Each layer runs as oneDNN's fused linear (+ bias + ReLU) where PyTorch's CPU build has it
    (:func:`fused_linear`): the same outputs as ``addmm`` and ``relu_``, with the bias and the
    ReLU applied inside the product instead of as passes over its output (the encoder of the
    ``fast`` preset on 64 x 256 points: 2.0 against 8.6 ms in bfloat16, 7.1 against 11.9 ms
    in float32, docs/results.md).
    """

    def __init__(self, net: PointVoteNet, dtype: torch.dtype = torch.float32):
        net = net.eval()
        self.xyz_scale = net.xyz_scale
        self.dtype = dtype
        self.fused = True  # oneDNN's fused linear where it runs in the layer's dtype (else addmm)
        self.transform = None
        if net.input_transform is not None:  # the small 3x3 regressor stays in float32
            self.transform = (_fold(net.input_transform.features), net.input_transform.head)
        # Without the transform, the xyz scale is folded into the first layer's weights.
        self.point = _fold(net.point_features, dtype, None if self.transform is not None else self.xyz_scale)
        self.globl = _fold(net.global_features, dtype)
        self.cls = _fold(net.classifier, dtype)
        self.seg = _fold(net.segmenter, dtype)

    def _encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x (B, C, N)`` -> local features ``(B, N, D)`` and global feature ``(B, G)``."""
        b, c, n = x.shape
        rows = x.permute(0, 2, 1).reshape(b * n, c)
        if self.transform is not None:
            rows = torch.cat([rows[:, :3] * self.xyz_scale, rows[:, 3:]], 1)
            layers, head = self.transform
            g = self._run(layers, rows[:, :3]).reshape(b, n, -1).amax(dim=1)
            T = (head(g).view(-1, 3, 3) + torch.eye(3, dtype=x.dtype)).repeat_interleave(n, dim=0)
            rows = torch.cat([torch.bmm(T, rows[:, :3, None])[..., 0], torch.bmm(T, rows[:, 3:6, None])[..., 0], rows[:, 6:]], 1)
        local = self._run(self.point, rows.to(self.dtype))
        # max(relu(x)) = relu(max(x)): the widest layer's ReLU runs after the pooling, on B rows.
        glob = self._run(self.globl, local, last_relu=False).reshape(b, n, -1).amax(dim=1)
        glob = torch.relu_(glob) if self.globl[-1][2] else glob
        return local.reshape(b, n, -1), glob

    def classify(self, x: torch.Tensor) -> torch.Tensor:
        _, g = self._encode(x)
        return self._run(self.cls, g)[:, 0].float()

    def __call__(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        local, g = self._encode(x)
        b, n, d = local.shape
        # The segmenter's first layer split as PointVoteNet.forward splits it: the global part once per sample.
        (w, bias, relu), *rest = self.seg
        rows = (torch.mm(local.reshape(b * n, d), w[:, :d].t()).reshape(b, n, -1)
                + torch.addmm(bias, g, w[:, d:].t())[:, None, :]).reshape(b * n, -1)
        rows = torch.relu_(rows) if relu else rows
        seg = self._run(rest, rows).reshape(b, n, -1).permute(0, 2, 1)
        return self._run(self.cls, g)[:, 0].float(), seg.float()

    def _run(self, layers, rows: torch.Tensor, last_relu: bool = True) -> torch.Tensor:
        """The layers ``(weight (out, in), bias, relu)`` on ``(R, in)`` rows."""
        linear = fused_linear(rows.dtype) if self.fused else None
        for k, (w, b, relu) in enumerate(layers):
            relu = relu and (last_relu or k < len(layers) - 1)
            if linear is not None:
                rows = linear(rows, w, b, "relu" if relu else "none", [], "")
            else:
                rows = torch.addmm(b, rows, w.t())
                rows = torch.relu_(rows) if relu else rows
        return rows


def _fold(module: nn.Module, dtype: torch.dtype = torch.float32,
          xyz_scale: float | None = None) -> list[tuple[torch.Tensor, torch.Tensor, bool]]:
    """``(weight (out, in), bias, relu)`` per layer in ``dtype``, each batch norm folded (in
    float32) into its convolution; with ``xyz_scale``, the first layer's weights of the first
    three inputs are multiplied by it (the same map on unscaled coordinates)."""
    layers: list[tuple[torch.Tensor, torch.Tensor, bool]] = []
    mods = [m for m in module.modules() if isinstance(m, (nn.Conv1d, nn.BatchNorm1d, nn.ReLU))]
    for m in mods:
        if isinstance(m, nn.Conv1d):
            w = m.weight.detach()[:, :, 0].clone()
            b = m.bias.detach().clone() if m.bias is not None else torch.zeros(w.shape[0])
            layers.append((w, b, False))
        elif isinstance(m, nn.BatchNorm1d):
            w, b, _ = layers[-1]
            scale = m.weight.detach() / torch.sqrt(m.running_var + m.eps)
            layers[-1] = (w * scale[:, None], (b - m.running_mean) * scale + m.bias.detach(), False)
        else:
            w, b, _ = layers[-1]
            layers[-1] = (w, b, True)
    if xyz_scale is not None:
        w, b, relu = layers[0]
        layers[0] = (torch.cat([w[:, :3] * xyz_scale, w[:, 3:]], 1), b, relu)
    return [(w.contiguous().to(dtype), b.to(dtype), relu) for w, b, relu in layers]


@functools.lru_cache(maxsize=None)
def fused_linear(dtype: torch.dtype):
    """oneDNN's fused linear of PyTorch's CPU builds, ``op(x, weight, bias, "relu" | "none",
    [], "")``, if it runs in ``dtype`` here (a probe against ``addmm``, once per dtype); else None."""
    op = getattr(getattr(torch.ops, "mkldnn", None), "_linear_pointwise", None)
    if op is None or not torch.backends.mkldnn.is_available():
        return None
    x, w, b = (torch.linspace(-1, 1, n).reshape(shape).to(dtype) for n, shape in ((24, (4, 6)), (18, (3, 6)), (3, (3,))))
    try:
        with torch.inference_mode():
            fused, plain = op(x, w, b, "relu", [], ""), torch.relu(torch.addmm(b, x, w.t()))
            same = torch.allclose(fused.float(), plain.float(), rtol=1e-2, atol=1e-2)
    except RuntimeError:  # no oneDNN kernel for this dtype on this CPU
        return None
    return op if same else None


def torch_dtype(name: str, device: str) -> torch.dtype:
    """The torch dtype of a ``network_dtype`` setting on ``device``: ``auto`` is bfloat16 where
    it is computed natively (CPUs with AMX or AVX512-BF16, GPUs that support it), else float32."""
    if name == "auto":
        if device.startswith("cuda"):
            native = torch.cuda.is_bf16_supported()
        else:
            cpu = torch.cpu
            native = any(getattr(cpu, probe, lambda: False)() for probe in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"))
        name = "bfloat16" if native else "float32"
    return getattr(torch, name)
