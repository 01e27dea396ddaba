"""The paper's image encoder, shared by the reward classifier and the learned baselines.

docs/protocol.md ("Reward model"): a conv stack on s0||s stacked channel-wise
(6 channels a view), then FC 512 x 4 and FC to the latent (128). Several views
run as the groups of one grouped convolution, so each camera keeps its own
filters. One deviation: the paper gives kernel 4 / padding 1 for every conv,
which shrinks a 64x64 input to nothing at the last stride-1 layer; the stride-1
layers here pad "same" (kernel 4 kept), so 64x64 ends at 256 x 2 x 2.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

# (channels, kernel, stride) of each convolution
CONV_SPEC = ((32, 4, 2), (32, 4, 1), (64, 4, 2), (64, 4, 2), (128, 4, 2), (128, 4, 1), (256, 4, 2), (256, 4, 1))


# On the CPU a convolution whose output has at most GEMM_MAX_POSITIONS positions takes its weight gradient as
# one matrix multiply (lorel.core.nets.Conv2d), and with at most GEMM_INPUT_MAX_POSITIONS its input gradient
# too (the stack's last two layers have 2 x 2 outputs, the two before them 4 x 4).
GEMM_MAX_POSITIONS = 16
GEMM_INPUT_MAX_POSITIONS = 4


def _cast_as_autocast(ctx, x, weight, bias):
    """x, weight, bias in the dtype autocast would run a conv in (x's own outside autocast); the originals'
    dtypes kept on ``ctx`` (``ctx.dtypes``) for the gradients."""
    dev = x.device.type
    dt = torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev) else x.dtype
    ctx.dtypes = (x.dtype, weight.dtype, None if bias is None else bias.dtype)
    return x.to(dt), weight.to(dt), None if bias is None else bias.to(dt)


class TinyConvFunction(torch.autograd.Function):
    """``F.conv2d(x, weight, bias, stride, padding, 1, groups)`` whose backward pass is matrix multiplies over
    the few output positions, for outputs of a handful of positions on the CPU.

    oneDNN's convolution backward for a 2 x 2 output is slow here: its weight gradient of the stack's
    256 -> 256 layer ran at about 10 GFLOP/s (bf16, one thread, batch 96: 26 ms, against 4 ms as one matmul),
    and the whole layer took 47 ms forward and backward against 19 ms this way. The forward pass is the
    convolution itself. Under autocast the inputs are cast as autocast would cast a conv's; the gradients come
    back in each input's own dtype. Same values as the convolution up to rounding (tested)."""

    @staticmethod
    def forward(ctx, x, weight, bias, stride, padding, groups):
        xc, wc, bc = _cast_as_autocast(ctx, x, weight, bias)
        with torch.autocast(x.device.type, enabled=False):
            y = F.conv2d(xc, wc, bc, stride, padding, 1, groups)
        ctx.save_for_backward(xc, wc)
        ctx.conf = (tuple(stride), tuple(padding), groups, bias is not None)
        return y

    @staticmethod
    def backward(ctx, grad_out):
        x, w = ctx.saved_tensors
        stride, padding, groups, has_bias = ctx.conf
        need_x = ctx.needs_input_grad[0]
        gx, gw, gb = conv_backward_gemm(grad_out.to(x.dtype), x, w, list(stride), list(padding), groups, need_x)
        return (gx.to(ctx.dtypes[0]) if need_x else None, gw.to(ctx.dtypes[1]),
                gb.to(ctx.dtypes[2]) if has_bias else None, None, None, None)


@torch.library.custom_op("lorel::conv_backward_gemm", mutates_args=())
def conv_backward_gemm(grad_out: torch.Tensor, x: torch.Tensor, w: torch.Tensor, stride: list[int],
                       padding: list[int], groups: int, need_x: bool
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(grad_x, grad_weight, grad_bias) of a conv2d (dilation 1) with a few output positions, as matrix
    multiplies over those positions (TinyConvFunction). grad_x is empty unless ``need_x``; with more than
    GEMM_INPUT_MAX_POSITIONS positions it is oneDNN's. A custom op, so torch.compile calls it as one kernel
    instead of generating code for its slices (which took minutes to compile). All in x's dtype; grad_x and
    grad_weight channels-last."""
    (sh, sw), (ph, pw) = stride, padding
    n, c, h, wd = x.shape
    cout, cin_g, kh, kw = w.shape
    oh, ow = grad_out.shape[2], grad_out.shape[3]
    cg, npos = cout // groups, oh * ow
    corners = [(a * sh, b * sw) for a in range(oh) for b in range(ow)]  # each output's patch, top left
    xl = x.permute(0, 2, 3, 1)  # (N, H, W, C): a view of a channels-last x
    if ph or pw:
        xl = F.pad(xl, (0, 0, pw, pw, ph, ph))
    # rows (position, sample), columns (KH, KW, C): one patch a row
    cols = torch.stack([xl[:, i:i + kh, j:j + kw] for i, j in corners]).view(npos * n, kh * kw, groups, cin_g)
    g = grad_out.permute(2, 3, 0, 1).reshape(npos * n, cout)
    wl = w.permute(0, 2, 3, 1).reshape(groups, cg, kh * kw * cin_g)
    gx, grad_x = None, x.new_empty(0)
    if need_x and npos <= GEMM_INPUT_MAX_POSITIONS:
        gx = torch.zeros_like(xl, memory_format=torch.contiguous_format)
    elif need_x:  # more positions: the shifted adds cost more than oneDNN's input gradient
        grad_x = torch.ops.aten.convolution_backward(grad_out, x, w, None, [sh, sw], [ph, pw], [1, 1], False,
                                                     [0, 0], groups, [True, False, False])[0]
        grad_x = grad_x.contiguous(memory_format=torch.channels_last)
    gw = []
    for k in range(groups):
        gk = g[:, k * cg:(k + 1) * cg]
        gw.append((gk.t() @ cols[:, :, k].reshape(npos * n, kh * kw * cin_g)).view(cg, kh, kw, cin_g))
        if gx is not None:
            patches = (gk @ wl[k]).view(npos, n, kh, kw, cin_g)
            for p, (i, j) in enumerate(corners):
                gx[:, i:i + kh, j:j + kw, k * cin_g:(k + 1) * cin_g] += patches[p]
    if gx is not None:
        grad_x = gx[:, ph:ph + h, pw:pw + wd].contiguous().permute(0, 3, 1, 2)
    grad_w = torch.cat(gw).permute(0, 3, 1, 2)
    return grad_x, grad_w, g.sum(0)


@conv_backward_gemm.register_fake
def _(grad_out, x, w, stride, padding, groups, need_x):
    gx = torch.empty_like(x, memory_format=torch.channels_last) if need_x else x.new_empty(0)
    return gx, torch.empty_like(w, memory_format=torch.channels_last), w.new_empty(w.shape[0])


def fused_conv_relu_available(dtype: torch.dtype = torch.float32) -> bool:
    """oneDNN's convolution with the ReLU as a post-op (the kernel torch.compile's CPU backend calls) in
    ``dtype``, unless oneDNN was switched off (``torch.backends.mkldnn.enabled = False``). In bf16 it needs
    the CPU features oneDNN's bf16 path asks for (AVX-512 BW/VL/DQ or AVX-NE-CONVERT): on a CPU without them
    (an AMD EPYC of the Zen 3 generation, for one) the kernel raises instead of falling back, so the plain
    convolution and ReLU run there."""
    if not (torch.backends.mkldnn.is_available() and torch.backends.mkldnn.enabled
            and hasattr(torch.ops.mkldnn, "_convolution_pointwise")):
        return False
    if dtype == torch.bfloat16:
        return bool(getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: False)())
    return dtype == torch.float32


class Conv2d(nn.Conv2d):
    """``nn.Conv2d`` (the same parameters and state dict) whose backward pass, on the CPU where the output has
    at most GEMM_MAX_POSITIONS positions, takes the weight gradient (and up to GEMM_INPUT_MAX_POSITIONS the
    input gradient) as matrix multiplies (``TinyConvFunction``). Inference, larger outputs and other devices
    use the plain convolution. ``fast_backward = False`` (lorel.core.loop's
    ``fast_conv_backward`` setting) keeps the plain convolution everywhere."""

    fast_backward = True

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (self.fast_backward and x.device.type == "cpu" and torch.is_grad_enabled() and self.weight.requires_grad
                and self.padding_mode == "zeros" and isinstance(self.padding, tuple) and self.dilation == (1, 1)):
            (kh, kw), (sh, sw), (ph, pw) = self.kernel_size, self.stride, self.padding
            positions = ((x.shape[-2] + 2 * ph - kh) // sh + 1) * ((x.shape[-1] + 2 * pw - kw) // sw + 1)
            if 0 < positions <= GEMM_MAX_POSITIONS:
                return TinyConvFunction.apply(x, self.weight, self.bias, self.stride, self.padding, self.groups)
        return super().forward(x)

    def relu_inference(self, x: torch.Tensor) -> torch.Tensor:
        """``relu(self(x))`` without gradients on the CPU, the ReLU fused into oneDNN's convolution: one pass
        over the output instead of two (a bf16 ReLU alone runs at about half the fp32 ReLU's speed here). x
        must already be in the dtype the convolution runs in; the weights are cast to it at every call, as
        autocast casts them (a cache keyed on the weights' version would go stale: the fused Adam's step does
        not bump it)."""
        w = self.weight.detach().to(x.dtype)
        b = None if self.bias is None else self.bias.detach().to(x.dtype)
        return torch.ops.mkldnn._convolution_pointwise(x, w, b, list(self.padding), list(self.stride),
                                                       list(self.dilation), self.groups, "relu", [None], None)


class _BiasApartTransposedConv(torch.autograd.Function):
    """``F.conv_transpose2d`` whose backward takes the bias gradient as a plain sum over the batch and pixels.

    oneDNN's transposed-convolution backward spends most of its time on the bias gradient here: for the
    dynamics decoder's 32 -> 32 layer (bf16, channels-last, batch 192, 16 -> 32 pixels, one thread) 25 ms
    with the bias against 6 ms for the input and weight gradients without it; the sum takes about 1 ms. It sums in
    the gradient's dtype (bf16 under autocast, accumulated in fp32 by torch, the result rounded to bf16 as the
    plain path's bias gradient is): asking for an fp32 sum first converted the whole channels-last gradient, 6.0
    against 0.6 ms for that layer's (192, 32, 32, 32) gradient (one thread)."""

    @staticmethod
    def forward(ctx, x, weight, bias, stride, padding, output_padding, groups):
        xc, wc, bc = _cast_as_autocast(ctx, x, weight, bias)
        with torch.autocast(x.device.type, enabled=False):
            y = F.conv_transpose2d(xc, wc, bc, stride, padding, output_padding, groups)
        ctx.save_for_backward(xc, wc)
        ctx.conf = (list(stride), list(padding), list(output_padding), groups)
        return y

    @staticmethod
    def backward(ctx, grad_out):
        x, w = ctx.saved_tensors
        stride, padding, output_padding, groups = ctx.conf
        g = grad_out.to(x.dtype)
        gx, gw, _ = torch.ops.aten.convolution_backward(
            g, x, w, None, stride, padding, [1, 1], True, output_padding, groups,
            [ctx.needs_input_grad[0], ctx.needs_input_grad[1], False])
        gb = g.sum((0, 2, 3)).to(ctx.dtypes[2]) if ctx.needs_input_grad[2] else None
        gx = gx.to(ctx.dtypes[0]) if gx is not None else None
        gw = gw.to(ctx.dtypes[1]) if gw is not None else None
        return gx, gw, gb, None, None, None, None


class ConvTranspose2d(nn.ConvTranspose2d):
    """``nn.ConvTranspose2d`` (the same parameters and state dict) whose backward pass on the CPU takes the
    bias gradient apart from oneDNN's (``_BiasApartTransposedConv``); ``fast_backward = False`` keeps the plain one."""

    fast_backward = True

    def forward(self, x: torch.Tensor, output_size=None) -> torch.Tensor:
        if (self.fast_backward and x.device.type == "cpu" and torch.is_grad_enabled() and self.bias is not None
                and self.bias.requires_grad and output_size is None and self.padding_mode == "zeros"
                and isinstance(self.padding, tuple) and self.dilation == (1, 1)):
            return _BiasApartTransposedConv.apply(x, self.weight, self.bias, self.stride, self.padding,
                                                  self.output_padding, self.groups)
        return super().forward(x, output_size)


def set_fast_conv_backward(model: nn.Module, on: bool) -> None:
    """Switch every lorel.core.nets.Conv2d / ConvTranspose2d in ``model`` between its fast backward pass and the
    plain one."""
    for m in model.modules():
        if isinstance(m, (Conv2d, ConvTranspose2d)):
            m.fast_backward = on


def conv_out_size(size: int) -> int:
    for _, k, s in CONV_SPEC:
        size = size if s == 1 else (size + 2 - k) // s + 1
    return size


def he_init(modules) -> None:
    """He (Kaiming normal) weights, zero biases, for every conv and linear layer in ``modules``.

    With PyTorch's default init (a third of He's variance) the difference between two images shrinks ~3x per
    layer through these 12 ReLU layers: at init the encoder's output varied by 3e-7 across our frames, and
    neither the reward nor LCBC left the class prior / the text-only solution. He keeps it at ~0.02.
    """
    for m in modules:
        if isinstance(m, (nn.Conv2d, nn.Linear)):
            nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
            nn.init.zeros_(m.bias)


class ConvEncoder(nn.Module):
    """(s0, s) float (B, V, 3, H, W) in [0, 1] -> (B, latent).

    ``conv_width`` scales every conv's channels (1 = the paper's stack; tests use a narrow one).
    ``init=False`` leaves PyTorch's default init, for a caller that He-inits the whole model in one pass
    (the reward classifier does, so its weights draw from the random stream in their historic order).
    """

    def __init__(self, views: int = 1, image_size: int = 64, latent: int = 128, fc_width: int = 512,
                 fc_layers: int = 4, conv_width: float = 1.0, init: bool = True):
        super().__init__()
        if conv_width <= 0:
            raise ValueError(f"conv_width must be > 0, got {conv_width}")
        side = conv_out_size(image_size)
        if side < 1:
            raise ValueError(f"image size {image_size} is too small for the conv stack")
        layers, cin = [], 6
        for c, k, s in CONV_SPEC:
            c = max(1, int(round(c * conv_width)))
            if s == 1:  # "same" for an even kernel: one pixel before, k-2 after
                layers.append(nn.ZeroPad2d((1, k - 2, 1, k - 2)))
            layers += [Conv2d(cin * views, c * views, k, s, 0 if s == 1 else 1, groups=views),
                       nn.ReLU(inplace=True)]
            cin = c
        self.conv = nn.Sequential(*layers, nn.Flatten())
        fcs, width = [], cin * views * side * side
        for _ in range(fc_layers):
            fcs += [nn.Linear(width, fc_width), nn.ReLU(inplace=True)]
            width = fc_width
        self.fc = nn.Sequential(*fcs, nn.Linear(width, latent))
        self.views, self.image_size, self.latent = views, image_size, latent
        if init:
            he_init(self.modules())

    # without gradients on the CPU: the input written once and the ReLUs fused into the convolutions
    # (_conv_inference); False keeps the plain modules (benchmarks/plan_latency.py counts FLOPs that way, as
    # torch's FLOP counter does not see inside the fused kernel)
    fused_inference = True

    def forward(self, s0: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        b, v, _, h, w = s.shape
        dev = s.device.type
        # (torch.compile does its own fusing, from the plain ops)
        if (self.fused_inference and not torch.is_grad_enabled() and dev == "cpu"
                and not torch.compiler.is_compiling()):
            dtype = torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev) else s.dtype
            if fused_conv_relu_available(dtype):
                return self.fc(self._conv_inference(s0, s, dtype).flatten(1))
        if s0.shape[0] == 1 and b != 1:  # one start frame for every candidate, as the inference path takes it
            s0 = s0.expand(b, -1, -1, -1, -1)
        x = torch.cat([s0, s], dim=2).reshape(b, v * 6, h, w) - 0.5
        return self.fc(self.conv(x))

    def _conv_inference(self, s0: torch.Tensor, s: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """The conv stack without gradients on the CPU (planning, scoring, evaluation): the input written in the
        convolutions' dtype, then made channels-last in one pass (a concatenation, a subtraction and two
        copies of 200 x 6 x 64 x 64 floats took twice as long; writing channels-last directly, an interleaved
        write, longer still), and each ReLU fused into its convolution. Same values as ``self.conv`` (tested)."""
        b, v, _, h, w = s.shape
        x = torch.empty((b, v, 6, h, w), dtype=dtype, device=s.device)
        if s0.shape[0] == 1 or s0.stride(0) == 0:  # one start frame for every candidate: subtract once
            s0 = s0[:1]
        x[:, :, :3] = (s0 - 0.5).to(dtype)  # (a subtraction into the slice directly took half as long again)
        x[:, :, 3:] = s - 0.5
        x = x.view(b, v * 6, h, w).contiguous(memory_format=torch.channels_last)
        for m in self.conv:
            if isinstance(m, Conv2d):
                x = m.relu_inference(x)  # with the ReLU that follows every conv of the stack (__init__)
            elif not isinstance(m, (nn.ReLU, nn.Flatten)):
                x = m(x)  # the stride-1 layers' "same" padding
        return x


def mlp(width_in: int, width: int, layers: int, dropout: float = 0.0) -> tuple[nn.Sequential, int]:
    """``layers`` x (Linear, ReLU[, Dropout]); returns the stack and its output width."""
    mods: list[nn.Module] = []
    for _ in range(layers):
        mods += [nn.Linear(width_in, width), nn.ReLU(inplace=True)]
        if dropout > 0:
            mods.append(nn.Dropout(dropout))
        width_in = width
    return nn.Sequential(*mods), width_in
