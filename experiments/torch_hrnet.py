"""PyTorch twin of jaxpose's HRNet and train steps, for ``bench_train --against-torch`` only.

Same topology as ``jaxpose.models.hrnet.HRNet`` (the benchmark checks the parameter count),
PyTorch's own layers and NCHW layout; the same losses as ``jaxpose.train.tasks`` (Gaussian
targets built in the step, eq. (2)'s weighted MSE or the spatial-softmax KL; the detector's
centre MSE + size L1), the same colour jitter and Adam. The package never imports this.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

BN_MOMENTUM = 0.1  # PyTorch's convention for flax's 0.9
BN_EPSILON = 1e-5
EXPANSION = 4


class ConvBN(nn.Sequential):
    def __init__(self, cin: int, cout: int, kernel: int = 3, stride: int = 1, relu: bool = True):
        layers = [
            nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=False),
            nn.BatchNorm2d(cout, eps=BN_EPSILON, momentum=BN_MOMENTUM),
        ]
        super().__init__(*(layers + [nn.ReLU()] if relu else layers))


class BasicBlock(nn.Module):
    def __init__(self, cin: int, c: int):
        super().__init__()
        self.body = nn.Sequential(ConvBN(cin, c), ConvBN(c, c, relu=False))
        self.skip = ConvBN(cin, c, 1, relu=False) if cin != c else nn.Identity()

    def forward(self, x):
        return F.relu(self.skip(x) + self.body(x))


class Bottleneck(nn.Module):
    def __init__(self, cin: int, planes: int):
        super().__init__()
        out = planes * EXPANSION
        self.body = nn.Sequential(ConvBN(cin, planes, 1), ConvBN(planes, planes), ConvBN(planes, out, 1, relu=False))
        self.skip = ConvBN(cin, out, 1, relu=False) if cin != out else nn.Identity()

    def forward(self, x):
        return F.relu(self.skip(x) + self.body(x))


class Fused(nn.Module):
    """Branch j brought to branch i (HRModule._fused)."""

    def __init__(self, channels: list[int], i: int, j: int):
        super().__init__()
        self.factor = 2 ** (j - i) if j > i else 1
        if j > i:
            self.path = ConvBN(channels[j], channels[i], 1, relu=False)
        elif j == i:
            self.path = nn.Identity()
        else:
            steps = []
            for k in range(i - j):
                last = k == i - j - 1
                steps.append(ConvBN(channels[j], channels[i] if last else channels[j], stride=2, relu=not last))
            self.path = nn.Sequential(*steps)

    def forward(self, x):
        x = self.path(x)
        return F.interpolate(x, scale_factor=self.factor, mode="nearest") if self.factor > 1 else x


class HRModule(nn.Module):
    def __init__(self, channels: list[int], blocks: int, multi_scale_output: bool):
        super().__init__()
        self.branches = nn.ModuleList(nn.Sequential(*[BasicBlock(c, c) for _ in range(blocks)]) for c in channels)
        n, n_out = len(channels), (len(channels) if multi_scale_output else 1)
        self.fuse = nn.ModuleList(
            nn.ModuleList(Fused(channels, i, j) for j in range(n)) for i in range(n_out if n > 1 else 0)
        )

    def forward(self, xs):
        xs = [b(x) for b, x in zip(self.branches, xs)]
        if len(xs) == 1:
            return xs
        return [F.relu(sum(f(x) for f, x in zip(row, xs))) for row in self.fuse]


def _up2(cin: int, cout: int) -> nn.ConvTranspose2d:
    return nn.ConvTranspose2d(cin, cout, 4, 2, 1)


class HRNet(nn.Module):
    """``jaxpose.models.hrnet.HRNet`` with the same fields (NCHW input)."""

    def __init__(self, m, n_out: int):
        super().__init__()
        self.head = m.head
        self.stem = nn.Sequential(ConvBN(1, m.stem_channels, stride=2), ConvBN(m.stem_channels, m.stem_channels, stride=2))
        cin, layers = m.stem_channels, []
        for _ in range(m.stage1_blocks):
            layers.append(Bottleneck(cin, m.stage1_planes))
            cin = m.stage1_planes * EXPANSION
        self.stage1 = nn.Sequential(*layers)
        prev, self.transitions, self.stages = [cin], nn.ModuleList(), nn.ModuleList()
        n_stages = len(m.stage_modules)
        for s, (modules, blocks) in enumerate(zip(m.stage_modules, m.stage_blocks)):
            channels = [m.width * 2**i for i in range(s + 2)]
            self.transitions.append(
                nn.ModuleList(
                    (nn.Identity() if prev[i] == c else ConvBN(prev[i], c)) if i < len(prev) else ConvBN(prev[-1], c, stride=2)
                    for i, c in enumerate(channels)
                )
            )
            mods = []
            for k in range(modules):
                last = s == n_stages - 1 and k == modules - 1 and m.head != "concat"
                mods.append(HRModule(channels, blocks, multi_scale_output=not last))
            self.stages.append(nn.ModuleList(mods))
            prev = channels
        c = m.width
        tail: list[nn.Module] = []
        if m.head == "concat":
            tail.append(ConvBN(sum(prev), m.head_channels, 1))
            c = m.head_channels
        if m.head == "full":
            tail += [nn.Conv2d(c, m.head_channels, 1), nn.ReLU(), _up2(m.head_channels, m.head_channels), nn.ReLU()]
            tail.append(_up2(m.head_channels, n_out))
        elif m.upsample:
            for _ in range(m.upsample - 1):
                tail += [_up2(c, m.head_channels), nn.ReLU()]
                c = m.head_channels
            tail.append(_up2(c, n_out))
        else:
            tail.append(nn.Conv2d(c, n_out, 1))
        self.tail = nn.Sequential(*tail)

    def forward(self, x):
        xs = [self.stage1(self.stem(x))]
        for transition, modules in zip(self.transitions, self.stages):
            xs = [t(xs[i] if i < len(xs) else xs[-1]) for i, t in enumerate(transition)]
            for module in modules:
                xs = module(xs)
        y = xs[0]
        if self.head == "concat":
            y = torch.cat([y] + [F.interpolate(x, scale_factor=2**i, mode="nearest") for i, x in enumerate(xs) if i], 1)
        return self.tail(y).float()


def n_params(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


def colour_jitter(images: torch.Tensor, brightness: float, contrast: float) -> torch.Tensor:
    n = images.shape[0]
    c = torch.empty(n, 1, 1, 1).uniform_(1 - contrast, 1 + contrast)
    b = torch.empty(n, 1, 1, 1).uniform_(-brightness, brightness)
    mean = images.mean(dim=(1, 2, 3), keepdim=True)
    return ((images - mean) * c + mean + b).clamp(0.0, 1.0)


def gaussian_heatmaps(centres: torch.Tensor, h: int, w: int, sigma: float) -> torch.Tensor:
    """(b, k, h, w) from centres (b, k, 2) in heatmap pixels (jaxpose.heatmaps.gaussian_heatmaps)."""
    gx = torch.exp(-((torch.arange(w)[None, None] - centres[..., 0:1]) ** 2) / (2 * sigma**2))
    gy = torch.exp(-((torch.arange(h)[None, None] - centres[..., 1:2]) ** 2) / (2 * sigma**2))
    return gy[..., :, None] * gx[..., None, :]


def _heatmap_loss(out: torch.Tensor, target: torch.Tensor, weight: torch.Tensor, loss: str) -> torch.Tensor:
    """jaxpose.heatmaps.heatmap_loss: eq. (2)'s weighted per-pixel MSE, or the spatial-softmax KL."""
    if loss == "mse":
        return (weight * ((out - target) ** 2).mean(dim=(2, 3))).mean()
    t = target / target.sum(dim=(2, 3), keepdim=True).clamp_min(1e-30)
    log_p = F.log_softmax(out.flatten(2), dim=2).view_as(out)
    kl = (torch.xlogy(t, t) - t * log_p).sum(dim=(2, 3))
    return (weight * kl).sum() / weight.sum().clamp_min(1.0)


def landmark_loss(out: torch.Tensor, batch: dict, input_size: int, loss: str, sigma: float) -> torch.Tensor:
    h, w = out.shape[2:]
    stride = input_size / w
    target = gaussian_heatmaps((batch["uv"] + 0.5) / stride - 0.5, h, w, sigma)
    return _heatmap_loss(out, target, batch["weight"] * batch["valid"][:, None], loss)


def _bilinear(maps: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """(b, c) values of (b, c, h, w) at (b, 2) heatmap pixels, edges clamped (mode nearest)."""
    h, w = maps.shape[2:]
    x = xy[:, 0].clamp(0, w - 1)
    y = xy[:, 1].clamp(0, h - 1)
    x0, y0 = x.floor().long().clamp(max=w - 2), y.floor().long().clamp(max=h - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    rows = torch.arange(maps.shape[0])

    def at(yy, xx):
        return maps[rows, :, yy, xx]

    top = at(y0, x0) * (1 - fx) + at(y0, x0 + 1) * fx
    bottom = at(y0 + 1, x0) * (1 - fx) + at(y0 + 1, x0 + 1) * fx
    return top * (1 - fy) + bottom * fy


def detector_loss(
    out: torch.Tensor, batch: dict, window: tuple[int, int], sigma: float, size_weight: float, margin: float,
    loss: str = "mse",
):
    """jaxpose.train.tasks.DetectorLoss: boxes of the landmarks (grown by ``margin``, clipped to
    the (width, height) window), centre heatmap loss + size_weight x L1 of the log size read at
    the true centre (relative to the window's width)."""
    uv = batch["uv"]
    lo, hi = uv.amin(1), uv.amax(1)
    grow = margin * (hi - lo)
    limit = torch.tensor(window, dtype=uv.dtype) - 0.5
    lo = torch.minimum((lo - grow).clamp_min(-0.5), limit)
    hi = torch.minimum((hi + grow).clamp_min(-0.5), limit)
    centre, size = 0.5 * (lo + hi), hi - lo
    h, w = out.shape[2:]
    stride = window[0] / w
    centre_hm = (centre + 0.5) / stride - 0.5
    target = gaussian_heatmaps(centre_hm[:, None], h, w, sigma)
    weight = batch["valid"]
    centre_loss = _heatmap_loss(out[:, :1], target, weight[:, None], loss)
    log_size = torch.log(size.clamp_min(1.0) / window[0])
    size_err = (_bilinear(out[:, 1:], centre_hm) - log_size).abs().mean(-1)
    return centre_loss + size_weight * (weight * size_err).mean()


def make_train_step(net: nn.Module, loss_fn, lr: float, brightness: float, contrast: float, bf16: bool):
    """step(batch) -> loss: jitter, forward (BN in train mode), loss, backward, Adam."""
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    net.train()

    def step(batch: dict) -> float:
        images = colour_jitter(batch["image"].float()[:, None] / 255.0, brightness, contrast)
        opt.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = net(images)
        loss = loss_fn(out.float(), batch)
        loss.backward()
        opt.step()
        value = loss.detach().item()
        if not math.isfinite(value):
            raise RuntimeError(f"torch twin: loss {value}")
        return value

    return step
