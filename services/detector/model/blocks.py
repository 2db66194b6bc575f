"""Building blocks of YOLOv8 and of the SCEW additions (SPD-Conv, C2f-CX, EMA).

Every block is an ``nn.Module`` with a typed ``__init__``. Attribute names of the YOLOv8 blocks
follow Ultralytics (``conv``/``bn``, ``cv1``/``cv2``/``m``) so that a foreign state dict maps onto
ours by layer index alone (see ``services.detector.model.yolo.map_ultralytics_state_dict``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

# Ultralytics trains with these BatchNorm settings; using them keeps weights interchangeable.
BN_EPS = 1e-3
BN_MOMENTUM = 0.03


def autopad(k: int, d: int = 1) -> int:
    """'Same' padding for an odd kernel ``k`` with dilation ``d``."""
    return (d * (k - 1) + 1) // 2


class Conv(nn.Module):
    """Conv2d (no bias) -> BatchNorm -> SiLU."""

    def __init__(self, c1: int, c2: int, k: int = 1, s: int = 1, g: int = 1, act: bool = True) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c1, c2, k, s, autopad(k), groups=g, bias=False)
        self.bn = nn.BatchNorm2d(c2, eps=BN_EPS, momentum=BN_MOMENTUM)
        self.act = nn.SiLU() if act else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))

    def fuse(self) -> Conv:
        """Fold the BatchNorm into the conv (eval-time statistics), in place; the block then runs Conv2d -> SiLU."""
        if not isinstance(self.bn, nn.Identity):
            self.conv, self.bn = fuse_conv_bn(self.conv, self.bn), nn.Identity()
        return self


def fuse_conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    """A Conv2d (with bias) equal to ``bn(conv(x))`` in eval mode: W * s, (b - mean) * s + beta, s = g / sqrt(var + eps).

    Folded in float64 so the fused weights round once, not at every step.
    """
    fused = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                      conv.dilation, conv.groups, bias=True, padding_mode=conv.padding_mode)
    with torch.no_grad():
        s = bn.weight.double() / torch.sqrt(bn.running_var.double() + bn.eps)
        b = conv.bias.double() if conv.bias is not None else torch.zeros_like(s)
        fused.weight.copy_(conv.weight.double() * s.view(-1, 1, 1, 1))
        fused.bias.copy_((b - bn.running_mean.double()) * s + bn.bias.double())
    return fused.to(device=conv.weight.device, dtype=conv.weight.dtype).requires_grad_(False)


class Bottleneck(nn.Module):
    """Two 3x3 Convs with an optional residual (only when shapes match)."""

    def __init__(self, c1: int, c2: int, shortcut: bool = True, e: float = 1.0) -> None:
        super().__init__()
        c_ = int(c2 * e)
        self.cv1 = Conv(c1, c_, 3)
        self.cv2 = Conv(c_, c2, 3)
        self.add = shortcut and c1 == c2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.cv2(self.cv1(x))
        return x + y if self.add else y


class GRN(nn.Module):
    """Global Response Normalization (ConvNeXt V2) on channels-first input (B, C, H, W).

    Gx = ||x||_2 over H, W per channel; Nx = Gx / mean_c(Gx); y = gamma * (x * Nx) + beta + x.
    gamma and beta start at zero, so a fresh GRN is the identity. They keep the official
    (1, 1, 1, C) shape so ConvNeXt V2 weights load unchanged.
    """

    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.zeros(1, 1, 1, dim))
        self.beta = nn.Parameter(torch.zeros(1, 1, 1, dim))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # sqrt(sum x^2) rather than torch.norm: exports to plain ONNX ops.
        gx = torch.sqrt((x * x).sum(dim=(2, 3), keepdim=True))  # (B, C, 1, 1)
        nx = gx / (gx.mean(dim=1, keepdim=True) + self.eps)
        return self.gamma.view(1, -1, 1, 1) * (x * nx) + self.beta.view(1, -1, 1, 1) + x


class ConvNeXtV2Block(nn.Module):
    """ConvNeXt V2 block: 7x7 depthwise -> LayerNorm -> 1x1 expand x4 -> GELU -> GRN -> 1x1 project, + input.

    Parameters are laid out as in the official block (``nn.LayerNorm``, two ``nn.Linear``), but the
    forward pass stays channels-first: LayerNorm over C by hand and the Linears as 1x1 convs. That
    drops two permutes and reduces over contiguous axes, measured 4-9 % faster for the whole
    SCEW-YOLOv8 at 320 px (torch and ONNX Runtime), same output to 1e-9.
    """

    def __init__(self, dim: int, expansion: int = 4, kernel: int = 7) -> None:
        super().__init__()
        self.dwconv = nn.Conv2d(dim, dim, kernel, padding=kernel // 2, groups=dim)
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.pwconv1 = nn.Linear(dim, expansion * dim)
        self.act = nn.GELU()
        self.grn = GRN(expansion * dim)
        self.pwconv2 = nn.Linear(expansion * dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.dwconv(x)  # (B, C, H, W)
        mu = y.mean(1, keepdim=True)
        var = (y - mu).pow(2).mean(1, keepdim=True)
        y = (y - mu) * torch.rsqrt(var + self.norm.eps) * self.norm.weight[:, None, None] + self.norm.bias[:, None, None]
        y = self.act(F.conv2d(y, self.pwconv1.weight[:, :, None, None], self.pwconv1.bias))  # C -> 4C
        y = F.conv2d(self.grn(y), self.pwconv2.weight[:, :, None, None], self.pwconv2.bias)  # 4C -> C
        return x + y

    def fuse(self) -> ConvNeXtV2Inference:
        """The inference-only equivalent of this block (see ``ConvNeXtV2Inference``)."""
        return ConvNeXtV2Inference(self)


class ConvNeXtV2Inference(nn.Module):
    """Eval-only rewrite of a trained ``ConvNeXtV2Block``: the same output, fewer passes over the 4C map.

    - The LayerNorm affine goes into the first pointwise layer: W1 diag(w), b1 + W1 b.
    - GRN's ``gamma * (y * n) + beta + y`` is ``y * (1 + gamma * n) + beta``: W2 beta joins the
      second bias, and the per-channel scale ``1 + gamma * n`` (it depends on the image) scales the
      columns of W2 for that image in eager mode, so GRN never writes the expanded map.
    - Eager: the depthwise conv runs on NHWC memory (5x faster than on NCHW at 32 channels,
      80 x 80), so LayerNorm is one kernel over contiguous channels of a permuted view, and both
      pointwise layers are batched matrix products (a 32 -> 128 1x1 conv on NCHW measured 6x
      slower). The expansion is computed as W1 @ y^T, so the 4C map comes out channels-first
      and GRN's norm reduces contiguous rows (over NHWC memory it measured 10x slower).
    - ONNX export: channels-first with 1x1 convs, which ONNX Runtime runs in its blocked layout,
      and GRN's scale as one Mul (a per-image weight would keep its convs off that layout).
    """

    def __init__(self, block: ConvNeXtV2Block) -> None:
        super().__init__()
        dw = block.dwconv
        self.dwconv = nn.Conv2d(dw.in_channels, dw.out_channels, dw.kernel_size, padding=dw.padding, groups=dw.groups)
        self.dwconv.load_state_dict(dw.state_dict())
        self.dwconv.requires_grad_(False).to(memory_format=torch.channels_last)
        self.dim, self.ln_eps, self.grn_eps = dw.in_channels, block.norm.eps, block.grn.eps
        with torch.no_grad():
            w1, b1 = block.pwconv1.weight.double(), block.pwconv1.bias.double()
            w2, b2 = block.pwconv2.weight.double(), block.pwconv2.bias.double()
            dt = block.pwconv1.weight.dtype
            self.register_buffer("w1", (w1 * block.norm.weight.double()[None]).to(dt))  # (4C, C)
            self.register_buffer("b1", (b1 + w1 @ block.norm.bias.double()).to(dt))
            self.register_buffer("w1b", torch.cat([self.w1, self.b1[:, None]], 1))  # (4C, C + 1): bias as a column
            self.register_buffer("gamma", block.grn.gamma.reshape(-1).detach().clone())  # (4C,)
            self.register_buffer("w2", w2.to(dt))  # (C, 4C)
            self.register_buffer("b2", (b2 + w2 @ block.grn.beta.double().reshape(-1)).to(dt))

    def _grn_scale(self, gx: torch.Tensor) -> torch.Tensor:
        """(B, 4C) L2 norms over H, W -> GRN's per-channel factor 1 + gamma * Nx."""
        return 1 + self.gamma * (gx / (gx.mean(1, keepdim=True) + self.grn_eps))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.onnx.is_in_onnx_export():
            return self._forward_onnx(x)
        b, c, h, w = x.shape
        y = self.dwconv(x.contiguous(memory_format=torch.channels_last))  # NHWC memory
        y = F.layer_norm(y.permute(0, 2, 3, 1), (self.dim,), None, None, self.ln_eps).reshape(b, h * w, c)
        # The bias rides in the product on a column of ones: writing it first (baddbmm) costs a pass
        # over the 4C map, the ones column one over a C map (measured 3-5 % off the block).
        y = torch.cat([y, y.new_ones(b, h * w, 1)], 2)
        # In place on the fresh product: one 4C-map allocation (and its page faults) fewer.
        y = torch.ops.aten.gelu_(torch.matmul(self.w1b, y.transpose(1, 2)))  # C -> 4C, (B, 4C, HW)
        scale = self._grn_scale(torch.linalg.vector_norm(y, dim=2))
        y = torch.baddbmm(self.b2[:, None], self.w2 * scale[:, None, :], y)  # 4C -> C, (B, C, HW)
        return x + y.view(b, c, h, w)

    def _forward_onnx(self, x: torch.Tensor) -> torch.Tensor:
        y = self.dwconv(x)
        y = y - y.mean(1, keepdim=True)
        y = y * torch.rsqrt(y.pow(2).mean(1, keepdim=True) + self.ln_eps)  # LayerNorm over C
        y = F.gelu(F.conv2d(y, self.w1[:, :, None, None], self.b1))  # C -> 4C
        scale = self._grn_scale(torch.sqrt((y * y).sum(dim=(2, 3))))
        return x + F.conv2d(y * scale[:, :, None, None], self.w2[:, :, None, None], self.b2)  # 4C -> C


class C2f(nn.Module):
    """CSP bottleneck with two convs and ``n`` inner blocks whose outputs are all concatenated.

    ``cx=True`` makes it C2f-CX: the inner blocks are ConvNeXt V2 blocks instead of Bottlenecks.
    """

    def __init__(self, c1: int, c2: int, n: int = 1, shortcut: bool = False, e: float = 0.5,
                 cx: bool = False) -> None:
        super().__init__()
        self.c = int(c2 * e)
        self.cv1 = Conv(c1, 2 * self.c, 1)
        self.cv2 = Conv((2 + n) * self.c, c2, 1)
        if cx:
            self.m = nn.ModuleList(ConvNeXtV2Block(self.c) for _ in range(n))
        else:
            self.m = nn.ModuleList(Bottleneck(self.c, self.c, shortcut, e=1.0) for _ in range(n))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = list(self.cv1(x).chunk(2, 1))
        for m in self.m:
            y.append(m(y[-1]))
        return self.cv2(torch.cat(y, 1))


class SPPF(nn.Module):
    """Spatial pyramid pooling, fast: three chained k x k max-pools, all four maps concatenated."""

    def __init__(self, c1: int, c2: int, k: int = 5) -> None:
        super().__init__()
        c_ = c1 // 2
        self.cv1 = Conv(c1, c_, 1)
        self.cv2 = Conv(c_ * 4, c2, 1)
        self.m = nn.MaxPool2d(kernel_size=k, stride=1, padding=k // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = [self.cv1(x)]
        for _ in range(3):
            y.append(self.m(y[-1]))
        return self.cv2(torch.cat(y, 1))


def space_to_depth(x: torch.Tensor, scale: int = 2) -> torch.Tensor:
    """Stack the ``scale**2`` strided sub-maps of ``x`` on channels: (B, C, H, W) -> (B, C*s*s, H/s, W/s).

    Order for s=2 is x[0::2, 0::2], x[1::2, 0::2], x[0::2, 1::2], x[1::2, 1::2] (row offset varies
    fastest), the order of the SPD-Conv reference code and of YOLOv5's Focus layer.
    """
    h, w = x.shape[-2:]
    if not torch.jit.is_tracing() and (h % scale or w % scale):  # shapes are fixed when exporting
        raise ValueError(f"space_to_depth: spatial size {h}x{w} is not divisible by {scale}")
    return torch.cat([x[..., i::scale, j::scale] for j in range(scale) for i in range(scale)], 1)


class SPDConv(nn.Module):
    """SPD-Conv: space-to-depth by ``scale`` then a non-strided Conv, replacing a strided Conv."""

    def __init__(self, c1: int, c2: int, k: int = 3, scale: int = 2) -> None:
        super().__init__()
        self.scale = scale
        self.conv = Conv(c1 * scale * scale, c2, k, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(space_to_depth(x, self.scale))  # C -> 4C, /2, then 4C -> c2


class EMA(nn.Module):
    """Efficient Multi-scale Attention (Ouyang et al., ICASSP 2023).

    Channels are split into ``groups`` sub-features. Per group: a 1x1 branch encodes average pools
    along H and along W (shared 1x1 conv, sigmoid gates, GroupNorm), a 3x3 branch captures local
    context; each branch's globally pooled, softmaxed channel descriptor is multiplied with the
    other branch's spatial map (cross-spatial learning); the summed maps gate the input through a
    sigmoid. Output shape equals input shape.
    """

    def __init__(self, channels: int, groups: int = 8) -> None:
        super().__init__()
        if channels % groups:
            raise ValueError(f"EMA: {channels} channels are not divisible into {groups} groups")
        self.groups = groups
        cg = channels // groups
        self.conv1x1 = nn.Conv2d(cg, cg, 1)
        self.conv3x3 = nn.Conv2d(cg, cg, 3, padding=1)
        self.gn = nn.GroupNorm(cg, cg)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        g = x.reshape(b * self.groups, c // self.groups, h, w)  # (B*G, Cg, H, W)
        x_h = g.mean(dim=3, keepdim=True)  # (B*G, Cg, H, 1)
        x_w = g.mean(dim=2, keepdim=True).transpose(2, 3)  # (B*G, Cg, W, 1)
        hw = self.conv1x1(torch.cat([x_h, x_w], dim=2))
        a_h, a_w = torch.split(hw, [h, w], dim=2)
        x1 = self.gn(g * a_h.sigmoid() * a_w.transpose(2, 3).sigmoid())  # 1x1 branch
        x2 = self.conv3x3(g)  # 3x3 branch
        n = b * self.groups
        # Channel descriptors (B*G, 1, Cg) against spatial maps (B*G, Cg, HW).
        d1 = torch.softmax(x1.mean(dim=(2, 3)).reshape(n, 1, -1), dim=-1)
        d2 = torch.softmax(x2.mean(dim=(2, 3)).reshape(n, 1, -1), dim=-1)
        weights = d1 @ x2.reshape(n, c // self.groups, -1) + d2 @ x1.reshape(n, c // self.groups, -1)
        return (g * weights.reshape(n, 1, h, w).sigmoid()).reshape(b, c, h, w)

    def fuse(self) -> EMAInference:
        """The inference-only equivalent of this module (see ``EMAInference``)."""
        return EMAInference(self)


class EMAInference(nn.Module):
    """Eval-only rewrite of a trained ``EMA``: the same output with fewer passes and small ops.

    - The GroupNorm has one channel per group, so each channel of the normalised 1x1 branch has
      mean exactly its GroupNorm bias over H, W: that branch's softmaxed descriptor is the constant
      ``softmax(gn.bias)``, not a mean and a softmax per image.
    - Groups are never split off into the batch: the per-group 1x1 and 3x3 convs are grouped convs
      on the whole map, the GroupNorm one over all C channels (weights tiled G times).
    - Eager, on NHWC memory (a view (B, HW, C)): the cross-spatial products are matrix products
      with (C, G) block-diagonal matrices, the GroupNorm is folded into the second descriptor's
      weights on the gated map (the normalised map is never written, only its mean and variance
      taken), and means over HW are GEMVs: torch's reductions over HW of NHWC memory measured
      5-10x slower. The ONNX export keeps NCHW, whose reductions ONNX Runtime runs well.
    """

    def __init__(self, ema: EMA) -> None:
        super().__init__()
        g, cg = ema.groups, ema.conv1x1.in_channels
        self.groups, self.gn_eps = g, ema.gn.eps
        dt = ema.conv3x3.weight.dtype
        with torch.no_grad():
            eye = torch.eye(g, dtype=dt)
            self.register_buffer("w1", ema.conv1x1.weight.repeat(g, 1, 1, 1))  # (C, Cg, 1, 1), grouped
            self.register_buffer("w1t", torch.kron(eye, ema.conv1x1.weight[:, :, 0, 0]).T.contiguous())  # (C, C)
            self.register_buffer("b1", ema.conv1x1.bias.repeat(g))
            self.conv3x3 = nn.Conv2d(g * cg, g * cg, 3, padding=1, groups=g)
            self.conv3x3.weight.copy_(ema.conv3x3.weight.repeat(g, 1, 1, 1))
            self.conv3x3.bias.copy_(ema.conv3x3.bias.repeat(g))
            self.conv3x3.requires_grad_(False).to(memory_format=torch.channels_last)
            self.register_buffer("gn_w", ema.gn.weight.repeat(g))
            self.register_buffer("gn_b", ema.gn.bias.repeat(g))
            d1 = torch.softmax(ema.gn.bias.double(), 0).to(dt)  # the 1x1 branch's descriptor, (Cg,)
            self.register_buffer("d1", d1)
            self.register_buffer("mask", torch.kron(eye, torch.ones(cg, 1, dtype=dt)))  # (C, G): channel -> group
            self.register_buffer("d1_bd", self.mask * d1.repeat(g)[:, None])  # (C, G)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.onnx.is_in_onnx_export():
            return self._forward_onnx(x)
        b, c, h, w = x.shape
        g = self.groups
        x = x.contiguous(memory_format=torch.channels_last)
        xl = x.permute(0, 2, 3, 1)  # (B, H, W, C), a view
        pooled = torch.cat([xl.mean(2), xl.mean(1)], 1).view(-1, c)  # (B * (H + W), C): pooled along W, along H
        a_h, a_w = torch.split(torch.addmm(self.b1, pooled, self.w1t).view(b, h + w, c).sigmoid(), [h, w], 1)
        # In-place steps below work on fresh tensors only; they save a map-sized allocation each.
        z = (xl * a_h[:, :, None]).mul_(a_w[:, None]).view(b, h * w, c)  # gated 1x1 branch before its GroupNorm
        avg = torch.full((b, 1, h * w), 1.0 / (h * w), dtype=x.dtype, device=x.device)
        mu = torch.bmm(avg, z)  # (B, 1, C)
        dev = z - mu
        var = torch.bmm(avg, dev.mul_(dev))  # centred: no cancellation on channels with a large mean
        x2 = self.conv3x3(x).permute(0, 2, 3, 1).reshape(b, h * w, c)  # 3x3 branch, (B, HW, C)
        d2 = torch.softmax(torch.bmm(avg, x2).view(b, g, -1), -1).view(b, 1, c)  # (B, 1, C)
        k = d2 * self.gn_w * torch.rsqrt(var + self.gn_eps)  # GroupNorm folded into d2's weights
        shift = (d2 * self.gn_b - k * mu) @ self.mask  # (B, 1, G)
        weights = torch.baddbmm(torch.matmul(x2, self.d1_bd) + shift, z, k.transpose(1, 2) * self.mask)  # (B, HW, G)
        # Each group's gate spread over its channels, written into ``dev``'s memory (dead by now).
        out = torch.matmul(weights.sigmoid(), self.mask.T, out=dev).mul_(xl.reshape(b, h * w, c))
        return out.view(b, h, w, c).permute(0, 3, 1, 2)  # NCHW view of NHWC memory

    def _forward_onnx(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        g, cg = self.groups, c // self.groups
        pooled = torch.cat([x.mean(dim=3, keepdim=True), x.mean(dim=2, keepdim=True).transpose(2, 3)], dim=2)
        a_h, a_w = torch.split(F.conv2d(pooled, self.w1, self.b1, groups=g).sigmoid(), [h, w], dim=2)
        x1 = F.group_norm(x * a_h * a_w.transpose(2, 3), self.conv3x3.out_channels, self.gn_w, self.gn_b, self.gn_eps)
        x2 = self.conv3x3(x).reshape(b, g, cg, h * w)
        d2 = torch.softmax(x2.mean(dim=3), dim=-1)[:, :, None]  # (B, G, 1, Cg)
        weights = self.d1.view(1, 1, 1, -1) @ x2 + d2 @ x1.reshape(b, g, cg, h * w)  # (B, G, 1, HW)
        return (x.reshape(b, g, cg, h * w) * weights.sigmoid()).reshape(b, c, h, w)


class DFL(nn.Module):
    """Distribution Focal Loss integral: expected value of a softmax over ``reg_max`` bins.

    Kept as a frozen 1x1 conv with weights 0..reg_max-1 so the state dict matches Ultralytics.
    """

    def __init__(self, reg_max: int = 16) -> None:
        super().__init__()
        self.conv = nn.Conv2d(reg_max, 1, 1, bias=False).requires_grad_(False)
        self.conv.weight.data[:] = torch.arange(reg_max, dtype=torch.float32).view(1, reg_max, 1, 1)
        self.reg_max = reg_max

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, a = x.shape  # (B, 4*reg_max, A)
        x = x.view(b, 4, self.reg_max, a).transpose(2, 1).softmax(1)  # (B, reg_max, 4, A)
        return self.conv(x).view(b, 4, a)

    def fuse(self) -> DFLInference:
        """The inference-only equivalent of this module (see ``DFLInference``)."""
        return DFLInference(self)


class DFLInference(nn.Module):
    """Eval-only DFL: the expected bin as sum(e * w) / sum(e), e = exp(x - max), over the bin axis in place.

    Same value as softmax-then-1x1-conv, without the transpose and with no softmax over a middle
    axis: ONNX Runtime runs that softmax as transpose + softmax + transpose, 6.2 ms of a 50 ms
    YOLOv8n at 640 (measured), against 0.9 ms for this form; torch eager gains 20 %.
    """

    def __init__(self, dfl: DFL) -> None:
        super().__init__()
        self.reg_max = dfl.reg_max
        self.register_buffer("bins", dfl.conv.weight.detach().reshape(1, 1, -1, 1).clone())  # (1, 1, reg_max, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, a = x.shape  # (B, 4*reg_max, A)
        x = x.view(b, 4, self.reg_max, a)
        e = (x - x.amax(2, keepdim=True)).exp()
        return (e * self.bins).sum(2) / e.sum(2)  # (B, 4, A)
