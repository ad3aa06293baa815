"""Small 3D building blocks shared by the detection backbones (Table 3.8, Table 4.9).

The 3D-SIS layers have no normalisation (Table 3.8 lists only convolutions; the public code has no
BatchNorm in its 3D nets). Its detector trains for some 200k steps; ours gets about a thousand, and
from-scratch 3D nets without normalisation learn box regression too slowly for that (``docs/3d-sis.md``),
so the blocks take ``norm``: ``"batch"`` puts a BatchNorm after every convolution. RevealNet's layers
(Tables 4.9-4.11) use InstanceNorm (``"instance"``: statistics per scan and channel, learnable scale and
shift), which does not depend on the batch.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["NORMS", "norm3d", "stack_channels_last", "Conv3d", "BatchNorm3d", "conv3d", "PaddedConv3d", "conv_relu",
           "Bottleneck3d", "receptive_radius"]

#: Normalisations of the blocks: none, BatchNorm3d, InstanceNorm3d (affine).
NORMS = (None, "batch", "instance")


def norm3d(norm: str | None, channels: int) -> list[nn.Module]:
    """The normalisation layer of ``norm`` (one of :data:`NORMS`) for ``channels``, as a 0- or 1-item list."""
    if norm not in NORMS:
        raise ValueError(f"norm={norm!r} is not a normalisation; expected one of {NORMS}")
    if norm == "batch":
        return [BatchNorm3d(channels)]
    if norm == "instance":
        return [nn.InstanceNorm3d(channels, affine=True)]
    return []


def stack_channels_last(volumes) -> torch.Tensor:
    """Volumes (C, X, Y, Z), one shape, as a batch (B, C, X, Y, Z) stored channels-last
    (``torch.channels_last_3d``: the channels innermost in memory), in one copy.

    Why: on the CPU, oneDNN convolves a channels-last volume faster than the default layout and keeps the
    layout in its output (BatchNorm, ReLU, max pooling and ``torch.cat`` keep it too); measured for a
    3D-SIS training step in ``docs/3d-sis.md`` section 4. ``torch.stack`` itself returns the default layout
    whatever its inputs' (and gathers across channels to make it from channels-last volumes).
    """
    return torch.stack([v.movedim(0, -1) for v in volumes]).movedim(-1, 1)


#: torch's CPU dispatch (``ConvParams::use_mkldnn``, tuned for 2D) convolves one float32 sample in its native
#: loop, 10-15x slower than oneDNN for 3D volumes, when the kernel's last two sizes are at most 3 and
#: channels x X x Y is at most this: the 3D-SIS mask windows, RevealNet's crops and whole-scan first layers.
NATIVE_SLAB = 20480

#: Below this many input values (C x X x Y x Z) the native loop is as fast as oneDNN on zero-extended input.
MIN_WIDENED = 8192


class Conv3d(nn.Conv3d):
    """``nn.Conv3d`` that keeps two CPU cases off torch's slow paths; any other input or kernel is
    ``nn.Conv3d``'s own. Same parameters, state dict and values (to float rounding).

    - A 1 x 1 x 1 convolution of a channels-last input (:func:`stack_channels_last`) is one matrix product
      over the channels, keeping the layout. For a pointwise kernel on one thread torch otherwise takes its
      own unfused path (not oneDNN), which converts a channels-last input to the default layout and back;
      read channels-last, the volume already is the (voxels, channels) matrix of that product.
    - A small single sample (:data:`NATIVE_SLAB`) of a stride-1 kernel is convolved zero-extended, so that
      oneDNN takes it (:meth:`_widened`): a 16-channel 34 x 30 x 20 mask window, 3 x 3 x 3 kernel, forward
      and backward in 26-31 ms instead of 162-169 ms (one thread).
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.pointwise = (self.kernel_size == (1, 1, 1) and self.stride == (1, 1, 1) and self.groups == 1
                          and self.padding == (0, 0, 0) and self.dilation == (1, 1, 1))

    def forward(self, x):
        if self.pointwise and x.dim() == 5 and x.stride(1) == 1:
            y = F.linear(x.permute(0, 2, 3, 4, 1), self.weight.flatten(1), self.bias)
            return y.permute(0, 4, 1, 2, 3)
        if self._native_dispatch(x):
            return self._widened(x)
        return super().forward(x)

    def _native_dispatch(self, x) -> bool:
        """Whether torch would convolve ``x`` in its native CPU loop rather than with oneDNN (:data:`NATIVE_SLAB`)
        although the kernel overlaps itself (stride 1), where that loop is slow; for stride-2 downsampling
        kernels it is as fast as oneDNN on small inputs, so those are left to torch, as are inputs below
        :data:`MIN_WIDENED` values."""
        kernel = self.kernel_size
        return (x.device.type == "cpu" and x.dtype == torch.float32 and x.dim() == 5 and x.shape[0] == 1
                and self.groups == 1 and self.stride == (1, 1, 1) and kernel != (1, 1, 1)
                and not (kernel[1] > 3 and kernel[2] > 3)
                and x.shape[1] * x.shape[2] * x.shape[3] <= NATIVE_SLAB and x[0].numel() >= MIN_WIDENED)

    def _widened(self, x):
        """The convolution of one sample (1, C, X, Y, Z) run on zero-extended input, which torch hands to oneDNN:
        X grown by zero slices at its end until C * X' * Y exceeds :data:`NATIVE_SLAB`, or a zero second sample
        when that is cheaper (X' >= 2X); the output is cut back to the sample's own. Zeros appended after
        the last slice are what the convolution's own zero padding reads there, so every kept output value
        is a sum of the same terms."""
        _, channels, size_x, size_y = x.shape[:4]
        grown = NATIVE_SLAB // (channels * size_y) + 1
        out_x = size_x + 2 * self.padding[0] - self.dilation[0] * (self.kernel_size[0] - 1)
        layout = torch.channels_last_3d if x.stride(1) == 1 else torch.contiguous_format
        if grown < 2 * size_x:
            filler = x.new_zeros((1, channels, grown - size_x) + tuple(x.shape[3:]))
            return super().forward(torch.cat([x, filler.contiguous(memory_format=layout)], dim=2))[:, :, :out_x]
        filler = torch.zeros_like(x, memory_format=layout)
        return super().forward(torch.cat([x, filler]))[:1]


class _ChannelsLastBatchNorm(torch.autograd.Function):
    """Training-mode batch normalisation of a channels-last (B, C, X, Y, Z) input with two-pass batch
    statistics (the mean, then the mean squared deviation from it, over the (voxels, C) rows that the layout
    stores), applied as an eval-mode ``F.batch_norm`` with them, and torch's own backward kernel given those
    statistics. Returns (y, mean, biased variance)."""

    @staticmethod
    def forward(ctx, x, weight, bias, eps):
        rows = x.permute(0, 2, 3, 4, 1).reshape(-1, x.shape[1])  # a view: x is channels-last
        mean = rows.mean(0)
        var = (rows - mean).square_().mean(0)
        invstd = torch.rsqrt(var + eps)
        ctx.eps = eps
        ctx.save_for_backward(x, weight, mean, invstd)
        ctx.mark_non_differentiable(mean, var)
        return F.batch_norm(x, mean, var, weight, bias, False, 0.0, eps), mean, var

    @staticmethod
    def backward(ctx, grad, _mean_grad, _var_grad):
        x, weight, mean, invstd = ctx.saved_tensors
        wanted = [ctx.needs_input_grad[0], weight is not None and ctx.needs_input_grad[1],
                  ctx.needs_input_grad[2]]
        grad_x, grad_w, grad_b = torch.ops.aten.native_batch_norm_backward(
            grad.contiguous(memory_format=torch.channels_last_3d), x, weight, None, None, mean, invstd, True,
            ctx.eps, wanted)
        return grad_x, grad_w, grad_b, None


class BatchNorm3d(nn.BatchNorm3d):
    """``nn.BatchNorm3d`` that, in training on the CPU, normalises a float32 channels-last input
    (:func:`stack_channels_last`) with numerically stable batch statistics; any other input (another dtype,
    such as bfloat16 under autocast, whose statistics torch keeps in float32 itself) is ``nn.BatchNorm3d``'s
    own. Same parameters, buffers and state dict.

    Why: torch's channels-last BatchNorm kernel on the CPU computes the variance in one pass, which loses
    digits when a channel's mean is large against its spread (relative error 3e-5 of the output at mean /
    std = 20, against 5e-7 in the default layout, float32). Through 3D-SIS's BatchNorm layers that put the
    gradient of a training step 1.5e-3 (relative norm) away from a float64 pass, against 1e-6 in the
    default layout; with these statistics it is 1.1e-6 (``tests/unit/test_sis.py``).
    """

    def forward(self, x):
        if not (self.training and x.device.type == "cpu" and x.dtype == torch.float32 and x.dim() == 5
                and not x.is_contiguous()
                and x.is_contiguous(memory_format=torch.channels_last_3d)
                and self.track_running_stats and self.running_mean is not None):
            return super().forward(x)
        y, mean, var = _ChannelsLastBatchNorm.apply(x, self.weight, self.bias, self.eps)
        with torch.no_grad():  # the running statistics as nn.BatchNorm3d keeps them (unbiased variance)
            n = x.numel() // x.shape[1]
            self.num_batches_tracked.add_(1)
            m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
            self.running_mean.lerp_(mean, m)
            self.running_var.lerp_(var * n / max(n - 1, 1), m)
        return y


#: Largest 'same' padding left to the convolution itself; wider kernels pad their input first (PaddedConv3d).
MAX_IMPLICIT_PADDING = 3


class _SameConv3d(torch.autograd.Function):
    """``F.conv3d(x, weight, bias, padding=padding)`` for odd kernels, stride 1, computed as unpadded
    convolutions in both directions: the input zero-padded first, and its gradient as the output gradient
    zero-padded by ``padding`` convolved with the flipped, transposed kernel (torch's own backward pads that
    convolution implicitly, which for a padding above 3 runs oneDNN's reference loop).

    x: (B, C, X, Y, Z), weight: (O, C, k, k, k), bias: (O,) or None, padding: (3,) ints (k // 2)
    -> (B, O, X, Y, Z).
    """

    @staticmethod
    def forward(ctx, x, weight, bias, padding):
        ctx.pad = [p for p in reversed(padding) for _ in (0, 1)]  # F.pad order: last dimension first
        ctx.has_bias = bias is not None
        ctx.save_for_backward(x, weight)
        return F.conv3d(F.pad(x, ctx.pad), weight, bias)

    @staticmethod
    def backward(ctx, grad):
        saved_x, saved_weight = ctx.saved_tensors
        # Under autocast the forward convolved in grad's (lower) precision: so does the backward, and the
        # gradients return in the inputs' own dtypes.
        x, weight = saved_x.to(grad.dtype), saved_weight.to(grad.dtype)
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_x = F.conv3d(F.pad(grad, ctx.pad), weight.flip(2, 3, 4).transpose(0, 1)).to(saved_x.dtype)
        want_w, want_b = ctx.needs_input_grad[1], ctx.has_bias and ctx.needs_input_grad[2]
        if want_w or want_b:
            _, grad_w, grad_b = torch.ops.aten.convolution_backward(
                grad, F.pad(x, ctx.pad), weight, [weight.shape[0]] if ctx.has_bias else None, [1] * 3, [0] * 3,
                [1] * 3, False, [0] * 3, 1, [False, want_w, want_b])
            grad_w = None if grad_w is None else grad_w.to(saved_weight.dtype)
            grad_b = None if grad_b is None else grad_b.to(saved_weight.dtype)
        return grad_x, grad_w, grad_b, None


class PaddedConv3d(nn.Conv3d):
    """A 3D convolution with 'same' ``padding`` (as ``nn.Conv3d``'s attribute) that zero-pads its input itself
    and then convolves without padding: the values and gradients of ``nn.Conv3d(..., padding=padding)`` (to
    float rounding). Odd kernels and stride 1 only (the wide kernels that need it keep the resolution).

    Why: on the CPU, oneDNN has no fast kernel for a 3D convolution padded by more than 3. The 9 x 9 x 9
    layer of RevealNet's completion head fell back to its reference loop: 1.0 s for a 16-channel 24^3 crop,
    against 0.07 s with the input padded first (one thread, forward pass). The backward pass is computed
    without implicit padding too (:class:`_SameConv3d`): forward and backward of a 16-channel 12 x 17 x 10
    crop take 30 ms against nn.Conv3d's 113 ms.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if self.stride != (1, 1, 1) or self.dilation != (1, 1, 1) or self.groups != 1:
            raise ValueError(f"PaddedConv3d supports stride 1, dilation 1 and groups 1, got stride={self.stride}, "
                             f"dilation={self.dilation}, groups={self.groups}")

    def forward(self, x):
        return _SameConv3d.apply(x, self.weight, self.bias, self.padding)


def conv3d(in_channels: int, out_channels: int, kernel: int = 3, stride: int = 1) -> Conv3d:
    """A 3D convolution (:class:`Conv3d`) with 'same' padding for odd kernels (none for even kernels, which
    downsample); a :class:`PaddedConv3d` when that padding exceeds :data:`MAX_IMPLICIT_PADDING`."""
    padding = kernel // 2 if kernel % 2 == 1 else 0
    if padding > MAX_IMPLICIT_PADDING:
        return PaddedConv3d(in_channels, out_channels, kernel, stride=stride, padding=padding)
    return Conv3d(in_channels, out_channels, kernel, stride=stride, padding=padding)


def _normed(conv: nn.Module, norm: str | None) -> list[nn.Module]:
    return [conv, *norm3d(norm, conv.out_channels)]


def conv_relu(in_channels: int, out_channels: int, kernel: int = 3, stride: int = 1,
              norm: str | None = None) -> nn.Sequential:
    """:func:`conv3d`, an optional normalisation (:data:`NORMS`), and ReLU."""
    return nn.Sequential(*_normed(conv3d(in_channels, out_channels, kernel, stride), norm), nn.ReLU(inplace=True))


class Bottleneck3d(nn.Module):
    """Residual bottleneck: 1x1x1 to C/2 -> 3x3x3 -> 1x1x1 back to C, plus the identity (Table 3.8 geo_2-geo_4;
    with ``norm="instance"`` RevealNet's ResBlock of Table 4.9).

    forward: (B, C, X, Y, Z) -> (B, C, X, Y, Z); ``relu(x + f(x))``. With a ``norm`` every convolution is
    followed by it (the last one before the sum). Table 4.9 lists the three convolutions, each normalised
    and rectified, without writing the sum; we add the identity before the last ReLU, which is what makes it
    residual.
    """

    def __init__(self, channels: int, mid_channels: int | None = None, norm: str | None = None):
        super().__init__()
        mid = mid_channels or max(channels // 2, 1)
        self.body = nn.Sequential(
            conv_relu(channels, mid, 1, norm=norm),
            conv_relu(mid, mid, 3, norm=norm),
            *_normed(conv3d(mid, channels, 1), norm),
        )
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x):
        return self.relu(x + self.body(x))


def receptive_radius(module: nn.Module) -> int:
    """How many voxels beyond a region a fully convolutional stride-1 ``module`` reads to compute it.

    The sum of ``(kernel - 1) // 2 * dilation`` over its 3D convolutions and max-pools; raises if a layer
    has stride > 1 (the rule would no longer hold).
    """
    radius = 0
    for layer in module.modules():
        if isinstance(layer, (nn.Conv3d, nn.MaxPool3d)):
            k = layer.kernel_size if isinstance(layer.kernel_size, tuple) else (layer.kernel_size,) * 3
            s = layer.stride if isinstance(layer.stride, tuple) else (layer.stride,) * 3
            d = layer.dilation if isinstance(layer.dilation, tuple) else (layer.dilation,) * 3
            if max(s) != 1:
                raise ValueError(f"receptive_radius needs stride-1 layers; {layer} has stride {s}")
            radius += max((kk - 1) // 2 * dd for kk, dd in zip(k, d))
    return radius
