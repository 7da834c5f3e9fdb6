"""What a run is built from: its device, its policy for a config, and the versions it records.
Below the loop, so the loop, the batched seeds and the Ray workers share it."""

from __future__ import annotations

import platform
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import ascent
from ascent.config import Config
from ascent.errors import AscentError
from ascent.policy import ActorCritic

__all__ = ["resolve_device", "check_observations", "build_policy", "versions"]


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise AscentError(f"device {name!r} requested but CUDA is not available here; use --device cpu")
    return torch.device(name)


def check_observations(cfg: Config, image: dict | None) -> None:
    if image is not None and cfg.normalize_obs:
        raise AscentError(f"{cfg.env_id} has image observations, which are scaled by 1/255; "
                          "set normalize_obs=false")
    if cfg.image_encoder != "cnn" and image is None:
        raise AscentError(f"image_encoder={cfg.image_encoder!r} is for image observations, and {cfg.env_id}'s are "
                          "vectors; leave image_encoder at 'cnn'")
    if cfg.share_encoder and image is None:
        raise AscentError(f"share_encoder=true is for image observations, and {cfg.env_id}'s are vectors; "
                          "set share_encoder=false")
    if cfg.share_encoder and cfg.algo == "trpo":
        raise AscentError("share_encoder=true would let TRPO's critic fit move the policy outside its trust region; "
                          "set share_encoder=false")


def build_policy(cfg: Config, obs_dim: int, action: Any, image: dict | None = None) -> ActorCritic:
    critic = getattr(cfg, "baseline", "value") != "none"
    check_observations(cfg, image)
    return ActorCritic(
        obs_dim,
        action,
        hidden=cfg.hidden_sizes,
        activation=cfg.activation,
        critic=critic,
        log_std_init=cfg.log_std_init,
        normalize_obs=cfg.normalize_obs,
        image=image,
        share_encoder=cfg.share_encoder,
        weight_init=cfg.weight_init,
        image_encoder=cfg.image_encoder,
        critic_hidden=cfg.critic_hidden_sizes or None,
    )


def versions(device: torch.device) -> dict[str, str]:
    return {
        "ascent": ascent.__version__,
        "torch": torch.__version__,
        "gymnasium": gym.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "device": str(device) if device.type == "cpu" else f"{device} ({torch.cuda.get_device_name(device)})",
    }
