"""Multi-layer perceptrons and their initialisation."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import cast

import numpy as np
import torch
from torch import nn

__all__ = ["mlp", "ACTIVATIONS", "WEIGHT_INITS", "RunningNorm", "ImageEncoder", "image_layout", "clip_in_place", "moments_added"]

ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}


def mlp(
    in_dim: int,
    hidden: Sequence[int],
    out_dim: int,
    activation: str = "tanh",
    out_gain: float = 1.0,
    weight_init: str = "orthogonal",
) -> nn.Sequential:
    """Linear layers with ``activation`` between them, initialised by ``weight_init``.

    ``"orthogonal"``: hidden layers with gain sqrt(2) and zero bias (the PPO implementation
    details), the last layer with ``out_gain`` so a policy head can start near uniform (0.01) and a
    value head at 1. ``"torch"``: PyTorch's default (SB3's ``ortho_init=False``, which the zoo's tuned
    MuJoCo settings use). ``"lecun"``: flax's default for ``nn.Dense``, LeCun-normal weights (a
    normal of variance 1/fan_in truncated at two deviations) and zero biases on every layer, the
    heads included, as the JAX baselines (gymnax-blines, PureJaxRL's flax networks) start.
    """
    act = ACTIVATIONS[activation]
    if weight_init not in _INITIALISERS:
        raise ValueError(f"weight_init {weight_init!r}: use one of {', '.join(WEIGHT_INITS)}")
    init = _INITIALISERS[weight_init]
    layers: list[nn.Module] = []
    dims = [in_dim, *hidden]
    for a, b in zip(dims[:-1], dims[1:]):
        layers += [init(nn.Linear(a, b), math.sqrt(2)), act()]
    layers.append(init(nn.Linear(dims[-1], out_dim), out_gain))
    return nn.Sequential(*layers)


def image_layout(shape: Sequence[int]) -> str:
    """``"HWC"`` or ``"CHW"`` for an image observation's shape (2-D images are H x W x 1)."""
    if len(shape) == 2:
        return "HWC"
    if len(shape) != 3:
        raise ValueError(f"an image has 2 or 3 dimensions, got shape {tuple(shape)}")
    if shape[-1] not in (1, 3, 4) and shape[0] in (1, 3, 4):
        return "CHW"
    return "HWC"


class ImageEncoder(nn.Module):
    """Pixels in [0, 255] (or binary planes, ``scale=1``), flattened as the rollout stores them, to
    ``features`` ReLU units.

    Images of at least 36 px a side get the Nature-DQN stack (8x8/4, 4x4/2, 3x3/1, 512 units),
    as in SB3 and CleanRL; smaller ones, which that stack would shrink to nothing, get two 3x3
    convolutions and 128 units. ``kind="flatten"`` has no parameters: the scaled frame itself,
    flattened, is the feature vector (for frames as small as MinAtar's 10 x 10).

    A Dict observation's row (``ascent.envs.multi_input``): ``more`` describes the images after
    this one (``{"shape", "layout", "scale"}`` each), every one read by an encoder of its own, and
    ``extra`` columns after the pixels (the Dict's vectors) join the features as they are, after
    the images', as SB3's ``CombinedExtractor`` concatenates them.
    """

    def __init__(self, shape: Sequence[int], layout: str = "HWC", scale: float = 255.0, kind: str = "cnn",
                 extra: int = 0, more: Sequence[dict] = ()) -> None:
        super().__init__()
        self.scale = float(scale)  # 255 for pixels, 1 for binary planes
        shape = tuple(int(d) for d in shape)
        if len(shape) == 2:
            shape = (*shape, 1)
        self.layout = layout
        self.shape = shape
        self.kind = kind
        self.pixels, self.extra = int(math.prod(shape)), int(extra)
        if kind == "flatten":
            self.features = self.pixels + self.extra
            self._more(more)
            return
        if kind != "cnn":
            raise ValueError(f"image encoder {kind!r}: use 'cnn' or 'flatten'")
        c = shape[-1] if layout == "HWC" else shape[0]
        h, w = (shape[0], shape[1]) if layout == "HWC" else (shape[1], shape[2])
        relu = nn.ReLU
        if min(h, w) >= 36:
            convs = [nn.Conv2d(c, 32, 8, 4), relu(), nn.Conv2d(32, 64, 4, 2), relu(), nn.Conv2d(64, 64, 3, 1), relu()]
            self.features = 512
        else:
            convs = [nn.Conv2d(c, 16, 3, 1, 1), relu(), nn.Conv2d(16, 32, 3, 2, 1), relu()]
            self.features = 128
        for m in convs:
            if isinstance(m, nn.Conv2d) and m.bias is not None:
                nn.init.orthogonal_(m.weight, math.sqrt(2))
                nn.init.zeros_(m.bias)
        self.convs = nn.Sequential(*convs, nn.Flatten())
        with torch.no_grad():
            flat = self.convs(torch.zeros(1, c, h, w)).shape[1]
        self.project = nn.Sequential(_init(nn.Linear(flat, self.features), math.sqrt(2)), relu())
        self.features += self.extra
        self._more(more)

    def _more(self, more: Sequence[dict]) -> None:
        """The other images' encoders, and where each image's pixels end in the row."""
        encoders = [ImageEncoder(m["shape"], m.get("layout", "HWC"), m.get("scale", 255.0), self.kind) for m in more]
        self.others = nn.ModuleList(encoders)
        self.features += sum(e.features for e in encoders)
        self.ends = [self.pixels]
        for e in encoders:
            self.ends.append(self.ends[-1] + e.pixels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.extra or len(self.others):
            x = x.reshape(x.shape[0], -1)
            parts = [self._image(x[:, :self.pixels])]
            parts += [e(x[:, a:b]) for e, a, b in zip(self.others, self.ends, self.ends[1:])]
            return torch.cat([*parts, x[:, self.ends[-1]:]], -1)
        return self._image(x)

    def _image(self, x: torch.Tensor) -> torch.Tensor:
        if self.kind == "flatten":
            return x.reshape(x.shape[0], -1) / self.scale
        x = x.reshape(x.shape[0], *self.shape)
        if self.layout == "HWC":
            x = x.permute(0, 3, 1, 2)  # NCHW in shape, NHWC in memory: channels-last already
        # oneDNN's CPU convolutions run ~1.4x faster forward and backward on channels-last input
        # (Nature CNN, 256 frames of 4 x 84 x 84, one thread); the same convolution, in another
        # memory order, and the weights (and the flat optimiser's buffer) stay as they are
        x = x.contiguous(memory_format=torch.channels_last)
        return self.project(self.convs(x / self.scale))


def _init(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


# the standard deviation of a unit normal truncated to [-2, 2] (flax's variance_scaling divides by
# it so the truncated weights keep the variance asked for)
_TRUNCATED_STD = 0.87962566103423978


def _lecun(layer: nn.Linear, gain: float) -> nn.Linear:
    del gain  # flax's default has no per-layer gain: the heads start like every other layer
    std = 1.0 / math.sqrt(layer.in_features) / _TRUNCATED_STD
    nn.init.trunc_normal_(layer.weight, std=std, a=-2 * std, b=2 * std)
    nn.init.zeros_(layer.bias)
    return layer


def _torch_default(layer: nn.Linear, gain: float) -> nn.Linear:
    return layer  # nn.Linear initialised itself when it was made


_INITIALISERS = {"orthogonal": _init, "torch": _torch_default, "lecun": _lecun}
WEIGHT_INITS = tuple(_INITIALISERS)


def _merged_moments(mean, var, count, batch_mean, batch_var, n):  # type: ignore[no-untyped-def]
    """(mean, variance, count) of the data so far merged with a batch of ``n`` rows (Chan et al.'s
    parallel update), for NumPy arrays or tensors alike."""
    delta = batch_mean - mean
    total = count + n
    return mean + delta * n / total, (var * count + batch_var * n + delta**2 * count * n / total) / total, total


def moments_added(before: tuple[np.ndarray, np.ndarray, np.ndarray], after: tuple[np.ndarray, np.ndarray, np.ndarray]
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, variance, count) of the rows that took running moments from ``before`` to ``after``:
    ``_merged_moments`` solved for its batch. A Ray worker starts each collection from the
    learner's moments and sends back only what its own steps added, so that the learner can merge
    every worker's share of the batch into the moments it broadcast. The difference loses digits
    to cancellation when ``before``'s count dwarfs the batch, but merging weighs the batch by its
    share of the count, so the merged moments keep one machine's (tests/test_envs.py)."""
    mean0, var0, count0 = (np.asarray(a, dtype=np.float64) for a in before)
    mean1, var1, count1 = (np.asarray(a, dtype=np.float64) for a in after)
    n = count1 - count0
    if n <= 0:
        return mean0.copy(), np.zeros_like(var0), np.zeros_like(count0)
    mean = (mean1 * count1 - mean0 * count0) / n
    sum_sq = var1 * count1 - var0 * count0 - (mean - mean0) ** 2 * count0 * n / count1
    return mean, np.maximum(sum_sq / n, 0.0), n


def clip_in_place(a: np.ndarray, bound: float) -> np.ndarray:
    """``np.clip(a, -bound, bound)`` written into ``a``: as maximum then minimum, since np.clip's
    argument handling costs several times its arithmetic on the rows of one env step."""
    np.maximum(a, -bound, out=a)
    np.minimum(a, bound, out=a)
    return a


class RunningNorm(nn.Module):
    """Running mean and variance (parallel Welford update), saved with the model as buffers.

    ``normalize`` is part of the policy's forward path so that an exported or reloaded model
    applies exactly the statistics it was trained with. The last ``passthrough`` columns (an
    action mask's) keep mean 0 and variance 1, so normalising leaves them as they are.
    """

    mean: torch.Tensor
    var: torch.Tensor
    count: torch.Tensor

    def __init__(self, shape: Sequence[int], clip: float = 10.0, enabled: bool = True, passthrough: int = 0) -> None:
        super().__init__()
        self.enabled = enabled
        self.clip = clip
        self.passthrough = passthrough
        self.register_buffer("mean", torch.zeros(tuple(shape), dtype=torch.float64))
        self.register_buffer("var", torch.ones(tuple(shape), dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    def update(self, x: torch.Tensor) -> None:
        # checked before entering no_grad, whose context costs more than a disabled update
        if self.enabled:
            with torch.no_grad():
                self._update(x)

    def _update(self, x: torch.Tensor) -> None:
        buffers = cast("dict[str, torch.Tensor]", self._buffers)  # direct: nn.Module's attribute lookup
        # costs more than the arithmetic here
        mean, var, count = buffers["mean"], buffers["var"], buffers["count"]
        if x.device.type == "cpu" and mean.device.type == "cpu":
            # on NumPy views of the same memory: the collector calls this every env step, where a
            # dozen tiny tensor ops cost more than the step of a MuJoCo env
            rows = x.detach().reshape(-1, *mean.shape).numpy()
            arrays = (mean.numpy(), var.numpy(), count.numpy())
            if rows.shape[0] == 1:  # one env: the row is the batch mean, its variance zero (exactly)
                merged = _merged_moments(*arrays, rows[0].astype(np.float64), 0.0, 1)
            else:
                rows64 = rows.astype(np.float64)
                merged = _merged_moments(*arrays, rows64.mean(0), rows64.var(0), rows.shape[0])
            for array, value in zip(arrays, merged):
                array[...] = value
            self._pass_through()
            return
        x = x.reshape(-1, *self.mean.shape).to(torch.float64)
        self._merge_tensors(x.mean(0), x.var(0, unbiased=False), x.shape[0])

    def _merge_tensors(self, batch_mean: torch.Tensor, batch_var: torch.Tensor, n: int | torch.Tensor) -> None:
        tensors = (self.mean, self.var, self.count)
        for tensor, value in zip(tensors, _merged_moments(*tensors, batch_mean, batch_var, n)):
            tensor[...] = value
        self._pass_through()

    def _pass_through(self) -> None:
        if self.passthrough:
            self.mean[..., -self.passthrough:] = 0.0
            self.var[..., -self.passthrough:] = 1.0

    def moments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A copy of (mean, var, count), as float64 NumPy arrays."""
        return (self.mean.detach().cpu().numpy().copy(), self.var.detach().cpu().numpy().copy(),
                self.count.detach().cpu().numpy().copy())

    def set_moments(self, mean: np.ndarray, var: np.ndarray, count: np.ndarray) -> None:
        """Replace (mean, var, count), in place (NumPy views of the buffers stay valid)."""
        with torch.no_grad():
            for tensor, value in zip((self.mean, self.var, self.count), (mean, var, count)):
                tensor.copy_(torch.tensor(value, dtype=torch.float64))  # a copy: Ray hands over read-only arrays

    def merge(self, mean: np.ndarray, var: np.ndarray, count: np.ndarray) -> None:
        """Merge the moments of ``count`` more rows (as ``moments_added`` gives them)."""
        if float(count) <= 0:
            return
        # copied: Ray hands back read-only arrays
        batch_mean, batch_var, n = (torch.tensor(a, dtype=torch.float64, device=self.mean.device)
                                    for a in (mean, var, count))
        with torch.no_grad():
            self._merge_tensors(batch_mean, batch_var, n)

    def numpy_moments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """NumPy views of the (mean, var, count) buffers, writing through to them (for a compiled
        update, ``ascent.kernels``), or None where they are not on the CPU."""
        if self.mean.device.type != "cpu":
            return None
        return self.mean.numpy(), self.var.numpy(), self.count.numpy()

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        if not self.enabled:
            return x
        buffers = cast("dict[str, torch.Tensor]", self._buffers)
        if x.device.type == "cpu" and buffers["mean"].device.type == "cpu" and not x.requires_grad:
            # the same float32 operations, each correctly rounded in NumPy as in torch
            xs = x.numpy()
            mean_x = buffers["mean"].numpy().astype(xs.dtype)
            std_x = np.sqrt(buffers["var"].numpy().astype(xs.dtype) + 1e-8)
            return torch.from_numpy(clip_in_place((xs - mean_x) / std_x, self.clip).astype(xs.dtype, copy=False))
        mean = self.mean.to(x.dtype)
        std = torch.sqrt(self.var.to(x.dtype) + 1e-8)
        return ((x - mean) / std).clamp(-self.clip, self.clip)
