"""Export a trained policy for deployment: ONNX or TorchScript, observation normalisation included.

The exported graph maps raw observations ``[B, obs_dim]`` (float32) to the deterministic action
(argmax of the logits, per component for MultiDiscrete, plus the space's ``start``; the bits
whose logit is positive for MultiBinary; or the Gaussian mean, unclipped: exactly what
``Agent.act(obs, deterministic=True)`` returns), or with ``distribution=True`` to the
distribution's parameters (logits, or mean and log-std). Image policies take the flat pixel vector, as the rollout stores it.
A policy trained with action masks takes the observation with the mask appended, as its training
env gave it, and its logits are the masked ones (``masked_logits``).
"""

from __future__ import annotations

import io
import tempfile
from pathlib import Path

import torch
from torch import nn

from ascent.agent import load
from ascent.checkpoint import atomic_write
from ascent.distributions import masked_logits
from ascent.errors import AscentError
from ascent.policy import ActorCritic
from ascent.rundir import is_run_file

__all__ = ["DeployedPolicy", "export"]


class DeployedPolicy(nn.Module):
    mean: torch.Tensor
    std: torch.Tensor
    log_std: torch.Tensor
    offset: torch.Tensor

    def __init__(self, policy: ActorCritic, distribution: bool = False) -> None:
        super().__init__()
        norm = policy.obs_norm
        self.normalize = norm.enabled
        self.clip = float(norm.clip)
        self.register_buffer("mean", norm.mean.float().clone())
        self.register_buffer("std", torch.sqrt(norm.var + 1e-8).float().clone())
        self.encoder = policy.encoder  # None, or the CNN actor and critic share
        self.actor = policy.actor
        self.kind = policy.action.kind
        self.nvec = list(policy.action.nvec)
        self.discrete = self.kind != "box"
        self.distribution = distribution
        self.mask_width = policy.mask_width
        self.image = policy.image is not None
        self.shifted = bool(policy.action.start)  # the env's first action value is not 0
        if self.shifted:
            self.register_buffer("offset", torch.tensor(policy.action.offset, dtype=torch.long))
        if not self.discrete:
            self.register_buffer("log_std", policy.head.log_std.detach().clone())

    def forward(self, obs: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        x = obs
        if self.normalize:
            x = ((x - self.mean) / self.std).clamp(-self.clip, self.clip)
        if self.image and self.mask_width:  # the CNN reads the pixels before the mask
            x = x[..., :-self.mask_width]
        out = self.actor(x if self.encoder is None else self.encoder(x))
        if self.mask_width:
            out = masked_logits(out, obs[..., -self.mask_width:])
        if self.discrete and self.distribution:
            return out
        if self.kind in ("discrete", "multi_discrete"):
            choices = (torch.argmax(out, -1) if self.kind == "discrete"
                       else torch.stack([torch.argmax(x, -1) for x in torch.split(out, self.nvec, -1)], -1))
            return choices + self.offset if self.shifted else choices
        if self.kind == "multi_binary":
            return (out > 0).to(out.dtype)
        if self.distribution:
            return out, self.log_std.expand_as(out)
        return out


def export(run_dir: str | Path, out: str | Path, fmt: str = "onnx", distribution: bool = False) -> Path:
    """Write the run's policy to ``out`` (atomically); never over a file of the run itself."""
    if fmt not in ("onnx", "torchscript"):
        raise AscentError(f"unknown export format {fmt!r}; use onnx or torchscript")
    out = Path(out)
    home = Path(run_dir) if Path(run_dir).is_dir() else Path(run_dir).parent  # RUN, or RUN/best_model's RUN
    if out.resolve().parent == home.resolve() and is_run_file(out.name):
        raise AscentError(f"{out} is one of the run's own files; export to another name, e.g. {out.with_suffix('.' + fmt)}")
    if out.is_dir():
        raise AscentError(f"{out} is a directory; give a file name, e.g. {out / ('policy.' + fmt)}")
    agent = load(run_dir)
    model = DeployedPolicy(agent.policy, distribution).eval()
    example = torch.zeros(2, agent.policy.obs_dim)
    buffer = io.BytesIO()
    if fmt == "torchscript":
        torch.jit.save(torch.jit.trace(model, example), buffer)
    else:
        try:
            import onnx  # noqa: F401
        except ImportError:
            raise AscentError("ONNX export needs onnx: pip install 'ascent[export]'") from None
        names = ["logits"] if model.discrete and distribution else (["mean", "log_std"] if distribution else ["action"])
        with tempfile.TemporaryDirectory() as tmp:  # the exporter writes a path; its bytes go through atomic_write
            path = Path(tmp) / "policy.onnx"
            torch.onnx.export(model, (example,), str(path), dynamo=False, input_names=["obs"], output_names=names,
                              dynamic_axes={"obs": {0: "batch"}, **{n: {0: "batch"} for n in names}})
            buffer.write(path.read_bytes())
    atomic_write(out, buffer.getvalue())
    return out
