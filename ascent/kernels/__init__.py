"""Compiled CPU kernels (``actor_critic_step.c``): an actor-critic's whole minibatch gradient
(Categorical or diagonal-Gaussian head), the collector's Categorical and Gaussian samples, one
env's observation normalising and reward scaling, CartPole-v1's step and the flat optimisers'
update, each in one call.

The C source is compiled on first use with the system's C compiler into a per-user cache
(``$ASCENT_KERNEL_CACHE``, default ``~/.cache/ascent/kernels``) and loaded with ctypes; its
matmuls call the BLAS ``sgemm_`` that torch's own CPU library exports (its loops otherwise). It is
an accelerator, never a requirement: without a compiler, with ``ASCENT_KERNELS=0``, or for any
network, head, device or dtype it does not cover, ``load()`` or ``ActorCritic.step_kernel()``
returns None and the algorithms take the tensor code (``ascent.stacked`` and the closed-form
losses), which the tests hold it equal to.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

__all__ = ["load", "ActorCriticStepKernel", "CategoricalSampleKernel", "GaussianSampleKernel", "BernoulliSampleKernel",
           "MLPForwardKernel", "ValueStepKernel", "gae",
           "cartpole_step", "obs_norm_stepper", "reward_scale_stepper", "library"]

_SOURCE = Path(__file__).with_name("actor_critic_step.c")
# no fused multiply-adds: the CartPole step must round as Gymnasium's Python floats do.
# -fno-trapping-math lets gcc if-convert the clamps and selects of fast_tanh (and the losses'
# per-sample branches), so their loops vectorise; without it the division a clamped-away lane
# would also compute might trap, and gcc keeps those loops scalar (fast_tanh was then about a
# fifth of a CartPole PPO run). It changes no value: each lane does the same IEEE operations.
_FLAGS = ["-O3", "-shared", "-fPIC", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math"]
# tuned for this CPU (AVX2/AVX-512 for the elementwise loops), so the cache is keyed by the CPU too
_NATIVE = ["-march=native"]
_P = ctypes.c_void_p


class _StepArgs(ctypes.Structure):
    # the field order and types of ``step_args`` in actor_critic_step.c
    _fields_ = [
        ("sgemm", _P),
        ("batch", ctypes.c_int32), ("obs_dim", ctypes.c_int32), ("num_layers", ctypes.c_int32),
        ("num_actions", ctypes.c_int32), ("activation", ctypes.c_int32), ("policy_loss", ctypes.c_int32),
        ("normalize_advantages", ctypes.c_int32),
        ("widths", _P), ("weights", _P), ("biases", _P), ("grad_weights", _P), ("grad_biases", _P),
        ("actor_w", _P), ("actor_b", _P), ("critic_w", _P), ("critic_b", _P),
        ("grad_actor_w", _P), ("grad_actor_b", _P), ("grad_critic_w", _P), ("grad_critic_b", _P),
        ("obs", _P), ("actions", _P), ("old_log_probs", _P), ("advantages", _P), ("returns", _P), ("old_values", _P),
        ("clip", ctypes.c_float), ("clip_vf", ctypes.c_float), ("vf_coef", ctypes.c_float), ("ent_coef", ctypes.c_float),
        ("metrics", _P),
        ("estimate", ctypes.c_int32), ("T", ctypes.c_int32), ("N", ctypes.c_int32), ("extra", ctypes.c_int32),
        ("rewards", _P), ("terminated", _P), ("dones", _P), ("gamma", ctypes.c_double), ("lam", ctypes.c_double),
        ("out_values", _P), ("out_advantages", _P), ("out_returns", _P),
        ("head", ctypes.c_int32), ("box_actions", _P), ("log_std", _P), ("grad_log_std", _P),
        ("masked", ctypes.c_int32), ("num_parts", ctypes.c_int32), ("part_sizes", _P),
    ]


class _SampleArgs(ctypes.Structure):
    # the field order and types of ``sample_args`` in actor_critic_step.c
    _fields_ = [
        ("sgemm", _P), ("batch", ctypes.c_int32), ("num_linear", ctypes.c_int32), ("activation", ctypes.c_int32),
        ("sizes", _P), ("weights", _P), ("biases", _P), ("obs", _P), ("uniforms", _P),
        ("actions", _P), ("log_probs", _P), ("log_std", _P), ("box_actions", _P), ("masked", ctypes.c_int32),
        ("num_parts", ctypes.c_int32), ("part_sizes", _P),
    ]


_loaded: tuple[ctypes.CDLL, int | None] | None = None
_failed = False


def _cache_dir() -> Path:
    return Path(os.environ.get("ASCENT_KERNEL_CACHE", Path.home() / ".cache" / "ascent" / "kernels"))


def _compile() -> Path | None:
    """The compiled library in the per-user cache, built (or rebuilt) where it is missing, foreign
    or broken. The cache key is a hash of source, flags, compiler and CPU; a file under that name is
    trusted only if its own SHA-256 matches the one recorded beside it when it was built, and the
    directory and file belong to this user and are writable by no one else."""
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if compiler is None:
        return None
    source = _SOURCE.read_bytes()
    key = " ".join([compiler, *_FLAGS, *_NATIVE, sys.platform, platform.machine(), _cpu_flags()])
    cache = _cache_dir()
    target = cache / f"actor_critic_step-{hashlib.sha256(source + key.encode()).hexdigest()[:16]}.so"
    digest_file = target.with_suffix(".sha256")
    try:
        cache.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError:
        return None
    unsafe = _unsafe(cache)
    if unsafe:
        _warn(f"not using the kernel cache {cache}: {unsafe}; the compiled kernels are off (set "
              "ASCENT_KERNEL_CACHE to a private directory)")
        return None
    if target.exists() or digest_file.exists():
        problem = _unsafe(target) or _digest_mismatch(target, digest_file)
        if not problem:
            return target
        _warn(f"rebuilding the compiled kernels: the cached {target.name} {problem}")
    # compile into a fresh file beside the target and rename: no process loads a half-written
    # library, and a file planted under the temporary name is never used
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=cache)
    os.close(fd)
    try:
        for flags in ([*_FLAGS, *_NATIVE], _FLAGS):  # a compiler without -march=native gets the plain build
            done = subprocess.run([compiler, *flags, "-o", tmp, str(_SOURCE), "-lm"], capture_output=True, timeout=120)
            if done.returncode == 0:
                os.chmod(tmp, 0o700)
                digest = hashlib.sha256(Path(tmp).read_bytes()).hexdigest()
                fd2, tmp_digest = tempfile.mkstemp(suffix=".sha256", dir=cache)
                with os.fdopen(fd2, "w") as f:
                    f.write(digest)
                os.replace(tmp_digest, digest_file)
                os.replace(tmp, target)
                return target
        return None
    except (OSError, subprocess.SubprocessError):
        return None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _unsafe(path: Path) -> str:
    """Why ``path`` cannot be trusted (another user's, or writable by others), or ""."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return "is missing"
    except OSError as e:
        return f"cannot be read ({e.strerror})"
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        return f"belongs to another user (uid {st.st_uid})"
    if st.st_mode & 0o022:
        return "is writable by other users"
    return ""


def _digest_mismatch(target: Path, digest_file: Path) -> str:
    try:
        want = digest_file.read_text().strip()
        got = hashlib.sha256(target.read_bytes()).hexdigest()
    except OSError:
        return "has no recorded hash"
    return "" if want == got else "does not match the hash recorded when it was built"


def _warn(line: str) -> None:
    print(f"warning: {line}", file=sys.stderr)


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next((line for line in f if line.startswith(("flags", "Features"))), "")
    except OSError:
        return platform.processor()


def _torch_sgemm() -> int | None:
    """The address of ``sgemm_`` in torch's CPU library (MKL on x86 Linux wheels), if exported."""
    lib_dir = Path(torch.__file__).parent / "lib"
    for name in ("libtorch_cpu.so", "libtorch_cpu.dylib"):
        if (lib_dir / name).exists():
            try:
                return ctypes.cast(ctypes.CDLL(str(lib_dir / name)).sgemm_, _P).value
            except (OSError, AttributeError):
                return None
    return None


def load() -> tuple[ctypes.CDLL, int | None] | None:
    """(the compiled library, sgemm's address or None), or None where no kernel can be had."""
    global _loaded, _failed
    if os.environ.get("ASCENT_KERNELS", "1") == "0":
        return None
    if _loaded is None and not _failed:
        try:
            path = _compile()
            lib = None if path is None else ctypes.CDLL(str(path))
            if lib is not None and not hasattr(lib, "ascent_actor_critic_step"):
                raise OSError("not ascent's library")
        except OSError:
            lib = None
        if lib is None:
            _failed = True
            return None
        lib.ascent_actor_critic_step.argtypes = [ctypes.POINTER(_StepArgs)]
        lib.ascent_actor_critic_step.restype = ctypes.c_int
        lib.ascent_categorical_sample.argtypes = [ctypes.POINTER(_SampleArgs)]
        lib.ascent_categorical_sample.restype = ctypes.c_int
        lib.ascent_gaussian_sample.argtypes = [ctypes.POINTER(_SampleArgs)]
        lib.ascent_gaussian_sample.restype = ctypes.c_int
        lib.ascent_bernoulli_sample.argtypes = [ctypes.POINTER(_SampleArgs)]
        lib.ascent_bernoulli_sample.restype = ctypes.c_int
        lib.ascent_mlp_forward.argtypes = [ctypes.POINTER(_SampleArgs), _P]
        lib.ascent_mlp_forward.restype = ctypes.c_int
        lib.ascent_value_step.argtypes = [ctypes.POINTER(_SampleArgs), _P, _P, _P, _P]
        lib.ascent_value_step.restype = ctypes.c_int
        lib.ascent_gae.argtypes = [ctypes.c_int, ctypes.c_int, _P, _P, _P, _P, _P, ctypes.c_double, ctypes.c_double, _P]
        lib.ascent_gae.restype = None
        lib.ascent_cartpole_step.argtypes = [ctypes.c_int, _P, _P, _P, ctypes.c_int64, _P, _P, _P]
        lib.ascent_cartpole_step.restype = ctypes.c_int
        lib.ascent_clip_grad_norm.argtypes = [ctypes.c_int64, _P, ctypes.c_float]
        lib.ascent_clip_grad_norm.restype = ctypes.c_float
        d = ctypes.c_double
        lib.ascent_adam.argtypes = [ctypes.c_int64, _P, _P, _P, _P, d, d, d, d, d]
        lib.ascent_adam.restype = None
        f = ctypes.c_float
        lib.ascent_rmsprop.argtypes = [ctypes.c_int64, _P, _P, _P, f, f, f, f]
        lib.ascent_rmsprop.restype = None
        lib.ascent_obs_norm_step.argtypes = [ctypes.c_int, ctypes.c_int, _P, _P, _P, _P, _P, ctypes.c_float, _P, _P]
        lib.ascent_obs_norm_step.restype = None
        lib.ascent_reward_scale_step.argtypes = [_P, _P, _P, _P, ctypes.c_double, ctypes.c_float, _P, _P, _P, _P]
        lib.ascent_reward_scale_step.restype = None
        lib.ascent_obs_norm_rows.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int, _P, _P, _P, _P, _P, ctypes.c_float,
                                             _P, _P]
        lib.ascent_obs_norm_rows.restype = None
        lib.ascent_reward_scale_rows.argtypes = [ctypes.c_int, _P, _P, _P, _P, ctypes.c_double, ctypes.c_float, _P, _P,
                                                 _P, _P]
        lib.ascent_reward_scale_rows.restype = None
        _loaded = (lib, _torch_sgemm())
    return _loaded


def cartpole_step() -> Any | None:
    """``fn(n, state, actions, steps, max_steps, next_obs, terminated, truncated) -> number done``,
    CartPole-v1's step over raw buffers (see actor_critic_step.c), or None without the library."""
    loaded = load()
    return None if loaded is None else loaded[0].ascent_cartpole_step


def _float64_views(*arrays: np.ndarray) -> bool:
    return all(a.dtype == np.float64 and a.flags.c_contiguous for a in arrays)


def obs_norm_stepper(moments: tuple[np.ndarray, np.ndarray, np.ndarray], clip: float, raw_obs: np.ndarray,
                     raw_next: np.ndarray, obs: np.ndarray, next_obs: np.ndarray, passthrough: int = 0
                     ) -> Callable[[int], None] | None:
    """``step(t)``: for the n envs' rows, ``RunningNorm.update`` with ``raw_obs``, then ``obs[t + 1]``
    and ``next_obs[t]`` set to ``raw_obs`` and ``raw_next[t]`` normalised, in one compiled call, equal
    to the bit to RunningNorm's own code. ``moments`` are NumPy views of its (mean, var, count)
    buffers, updated in place; its last ``passthrough`` columns (an action mask's) keep mean 0 and
    variance 1. None where this does not apply (other dtypes or layouts) or no library can be had."""
    loaded = load()
    mean, var, count = moments
    d, n = mean.size, raw_obs.shape[0] if raw_obs.ndim == 2 else 0
    floats = (raw_obs, raw_next, obs, next_obs)
    if (loaded is None or n < 1 or not _float64_views(mean, var, count) or count.size != 1 or var.size != d
            or any(a.dtype != np.float32 or not a.flags.c_contiguous for a in floats)
            or raw_obs.shape != (n, d) or raw_next.shape[1:] != (n, d) or obs.shape[1:] != (n, d)
            or next_obs.shape[1:] != (n, d) or not 0 <= passthrough <= d):
        return None
    rows = 4 * n * d
    m, v, c = mean.ctypes.data, var.ctypes.data, count.ctypes.data
    src, nxt, out, out_next = (a.ctypes.data for a in floats)
    # one row has its own entry, as NumPy's one-row path: its batch variance is exactly zero
    fn = loaded[0].ascent_obs_norm_step if n == 1 else functools.partial(loaded[0].ascent_obs_norm_rows, n)

    def step(t: int) -> None:
        fn(d, passthrough, src, nxt + t * rows, m, v, c, clip, out + (t + 1) * rows, out_next + t * rows)

    return step


def reward_scale_stepper(ret: np.ndarray, moments: tuple[np.ndarray, np.ndarray, np.ndarray], gamma: float,
                         clip: float, raw_rewards: np.ndarray, terminated: np.ndarray, truncated: np.ndarray,
                         rewards: np.ndarray) -> Callable[[int], None] | None:
    """``step(t)``: for n envs, ``RewardScaler`` on ``raw_rewards[t]`` (the episode ended where
    ``terminated[t]`` or ``truncated[t]``) into ``rewards[t]``, in one compiled call, equal to the
    bit to its own code; ``ret`` and ``moments`` are NumPy views of its returns and its running
    norm's buffers. None where this does not apply (8 or more envs, where NumPy sums the returns
    pairwise, in another order; other dtypes) or no library can be had."""
    loaded = load()
    n = ret.size
    if (loaded is None or not 1 <= n < 8 or not _float64_views(ret, *moments) or any(m.size != 1 for m in moments)
            or raw_rewards.dtype != np.float32 or rewards.dtype != np.float32 or raw_rewards.shape[1:] != (n,)
            or rewards.shape[1:] != (n,) or terminated.dtype != np.bool_ or truncated.dtype != np.bool_
            or not all(a.flags.c_contiguous for a in (raw_rewards, terminated, truncated, rewards))):
        return None
    r, (m, v, c) = ret.ctypes.data, (a.ctypes.data for a in moments)
    src, term, trunc, out = (a.ctypes.data for a in (raw_rewards, terminated, truncated, rewards))
    fn = loaded[0].ascent_reward_scale_step if n == 1 else functools.partial(loaded[0].ascent_reward_scale_rows, n)

    def step(t: int) -> None:
        fn(r, m, v, c, gamma, clip, src + 4 * n * t, term + n * t, trunc + n * t, out + 4 * n * t)

    return step


def library() -> ctypes.CDLL | None:
    """The compiled library itself (its flat-optimiser functions are called from ascent.optim)."""
    loaded = load()
    return None if loaded is None else loaded[0]


def _as(t: torch.Tensor, dtype: torch.dtype, numel: int) -> torch.Tensor:
    """``t`` as a contiguous CPU tensor of ``dtype`` whose memory the kernel may read."""
    if t.numel() != numel:
        raise ValueError(f"a tensor of shape {tuple(t.shape)} where the kernel expects {numel} elements")
    if t.dtype is not dtype or not t.is_cpu or not t.is_contiguous():
        t = t.to("cpu", dtype).contiguous()
    return t


def _part_sizes(parts: tuple[int, ...], outputs: int) -> ctypes.Array:
    """A Categorical's (or a MultiDiscrete's) part sizes as the C side reads them (``part_sizes``)."""
    if sum(parts) != outputs or min(parts) < 1:
        raise ValueError(f"parts {parts} must be positive and sum to the actor's {outputs} outputs")
    return (ctypes.c_int32 * len(parts))(*parts)


def _addresses(tensors: list[torch.Tensor]) -> ctypes.Array:
    return (_P * len(tensors))(*[t.data_ptr() for t in tensors])


class ActorCriticStepKernel:
    """``__call__`` accumulates into a stacked actor-critic's gradients the gradient of
    pg + vf_coef * value loss - ent_coef * mean entropy for a Categorical policy (or, given
    ``log_std`` = (the head's log-std, its gradient), a diagonal Gaussian whose mean is the actor's
    output), and returns [policy loss, value loss, mean entropy, approx KL, clip fraction] (a
    float32 tensor). ``bernoulli``: one Bernoulli per output (MultiBinary), whose actions are the
    bits as float 0 / 1. ``parts`` (a MultiDiscrete's nvec): the actor's outputs are that many
    Categoricals' logits side by side, and each action one index per part. ``masked``: the logits
    are ``masked_logits`` of the actor's output, the mask the observations' last ``num_actions``
    columns.

    ``weights``/``biases``/``grad_*`` are ``ascent.accel.layout.stacked_views``: float32, CPU, each
    layer's two networks contiguous; the output layers are the actor's and the critic's Linear.
    """

    def __init__(self, weights: list[torch.Tensor], biases: list[torch.Tensor], grad_weights: list[torch.Tensor],
                 grad_biases: list[torch.Tensor], actor_out: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
                 critic_out: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
                 activation: type[nn.Module], log_std: tuple[torch.Tensor, torch.Tensor] | None = None,
                 masked: bool = False, parts: tuple[int, ...] | None = None, bernoulli: bool = False) -> None:
        loaded = load()
        if loaded is None:
            raise RuntimeError("the compiled kernel is not available (see ascent.kernels.load)")
        self._fn = loaded[0].ascent_actor_critic_step
        tensors = [*weights, *biases, *grad_weights, *grad_biases, *actor_out, *critic_out, *(log_std or ())]
        if any(t.dtype != torch.float32 or t.device.type != "cpu" for t in tensors):
            raise ValueError("the kernel takes float32 CPU tensors")
        self._keep = tensors  # the struct holds their addresses
        self.widths = (ctypes.c_int32 * len(weights))(*[w.shape[1] for w in weights])
        self._arrays = [_addresses(x) for x in (weights, biases, grad_weights, grad_biases)]
        args = _StepArgs()
        args.sgemm = loaded[1]
        args.obs_dim = weights[0].shape[2]
        args.num_layers = len(weights)
        args.num_actions = actor_out[0].shape[0]
        args.activation = 0 if activation is nn.Tanh else 1
        args.widths = ctypes.cast(self.widths, _P)
        args.weights, args.biases, args.grad_weights, args.grad_biases = (ctypes.cast(a, _P) for a in self._arrays)
        (args.actor_w, args.actor_b, args.grad_actor_w, args.grad_actor_b) = (t.data_ptr() for t in actor_out)
        (args.critic_w, args.critic_b, args.grad_critic_w, args.grad_critic_b) = (t.data_ptr() for t in critic_out)
        self.gaussian = log_std is not None
        if bernoulli and (self.gaussian or parts is not None or masked):
            raise ValueError("a Bernoulli head is its own: no log_std, parts or action mask")
        self.bits = bernoulli  # the actions are float rows, as a Gaussian's
        args.head = 2 if bernoulli else 0
        if masked and (self.gaussian or args.num_actions > args.obs_dim):
            raise ValueError("an action mask is a Categorical's, in the observations' last num_actions columns")
        args.masked = masked
        self.parts = tuple(parts) if parts is not None else (args.num_actions,)
        if log_std is not None and parts is not None:
            raise ValueError("parts are a MultiDiscrete policy's Categoricals; a Gaussian has none")
        self._part_sizes = _part_sizes(self.parts, args.num_actions)
        args.num_parts, args.part_sizes = len(self.parts), ctypes.cast(self._part_sizes, _P)
        if log_std is not None:
            if log_std[0].shape != (args.num_actions,) or not all(t.is_contiguous() for t in log_std):
                raise ValueError(f"log_std of shape {tuple(log_std[0].shape)} for {args.num_actions} action dimensions")
            args.head, args.log_std, args.grad_log_std = 1, log_std[0].data_ptr(), log_std[1].data_ptr()
        self._args = args
        self._ref = ctypes.byref(args)

    def __call__(self, obs: torch.Tensor, actions: torch.Tensor, old_log_probs: torch.Tensor,
                 advantages: torch.Tensor, returns: torch.Tensor, old_values: torch.Tensor, *,
                 ppo_clip: float | None, clip_vf: float = 0.0, vf_coef: float = 0.5, ent_coef: float = 0.0,
                 normalize_advantages: bool = False) -> torch.Tensor:
        """``ppo_clip``: PPO's clipped surrogate with that epsilon; None: -mean(log pi(a|s) A)."""
        batch = obs.shape[0]
        if obs.shape[1:] != (self._args.obs_dim,) or batch == 0:
            raise ValueError(f"obs of shape {tuple(obs.shape)} for a network over {self._args.obs_dim} features")
        # the minibatch's tensors as the kernel reads them (copied only when they are not already)
        data = (_as(obs, torch.float32, obs.numel()), self._actions(actions, batch),
                _as(old_log_probs, torch.float32, batch), _as(advantages, torch.float32, batch),
                _as(returns, torch.float32, batch), _as(old_values, torch.float32, batch))
        metrics = torch.empty(5)
        a = self._args
        a.batch = batch
        a.policy_loss = 0 if ppo_clip is None else 1
        a.normalize_advantages = normalize_advantages
        a.clip = 0.0 if ppo_clip is None else ppo_clip
        a.clip_vf, a.vf_coef, a.ent_coef = clip_vf, vf_coef, ent_coef
        a.obs, a.actions, a.old_log_probs, a.advantages, a.returns, a.old_values = [t.data_ptr() for t in data]
        a.box_actions = a.actions
        a.metrics = metrics.data_ptr()
        a.estimate = 0
        self._run()
        return metrics

    def estimate_and_step(self, obs: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor,
                          terminated: torch.Tensor, dones: torch.Tensor, *, gamma: float, lam: float,
                          vf_coef: float = 0.5, ent_coef: float = 0.0, normalize_advantages: bool = False
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """A2C's whole update from a ``[T, N]`` rollout: V(s) from this call's own forward pass,
        GAE(lambda) advantages (``ascent.returns.gae``'s arithmetic), returns = advantages + V(s),
        and the gradient of -mean(log pi(a|s) A) + vf_coef * value loss - ent_coef * entropy.

        ``obs`` holds the T N observations acted on (time-major), then the N that followed the
        last step, then the final observation of each episode that ended, in (t, i) order, which
        is the order ``next_obs[dones]`` gives. Returns (metrics [pg, vf, entropy, 0, 0,
        explained variance], values, advantages, returns), the last three flat ``[T N]``.
        """
        T, N = rewards.shape
        batch = T * N
        if obs.dim() != 2 or obs.shape[1] != self._args.obs_dim or batch == 0:
            raise ValueError(f"obs of shape {tuple(obs.shape)} for a network over {self._args.obs_dim} features")
        data = (_as(obs, torch.float32, obs.numel()), self._actions(actions, batch),
                _as(rewards, torch.float32, batch), _as(terminated, torch.bool, batch), _as(dones, torch.bool, batch))
        out = torch.empty(4, batch)  # values, advantages, returns, and scratch for the unused inputs
        metrics = torch.zeros(6)
        a = self._args
        a.batch, a.estimate, a.T, a.N, a.extra = batch, 1, T, N, obs.shape[0] - batch
        a.policy_loss, a.normalize_advantages, a.clip, a.clip_vf = 0, normalize_advantages, 0.0, 0.0
        a.vf_coef, a.ent_coef, a.gamma, a.lam = vf_coef, ent_coef, gamma, lam
        a.obs, a.actions, a.rewards, a.terminated, a.dones = [t.data_ptr() for t in data]
        a.box_actions = a.actions
        base, row = out.data_ptr(), batch * out.element_size()
        a.out_values, a.out_advantages, a.out_returns = base, base + row, base + 2 * row
        a.old_log_probs = a.advantages = a.returns = a.old_values = base + 3 * row  # not read
        a.metrics = metrics.data_ptr()
        self._run()
        return metrics, out[0], out[1], out[2]

    def _actions(self, actions: torch.Tensor, batch: int) -> torch.Tensor:
        """The actions as the kernel reads them: int64 indices ([B, parts]), or float32 [B, A] for a
        Gaussian (or MultiBinary's bits)."""
        if self.gaussian or self.bits:
            return _as(actions, torch.float32, batch * self._args.num_actions)
        return _as(actions, torch.int64, batch * len(self.parts))

    def _run(self) -> None:
        status = self._fn(self._ref)
        if status == 2:
            if len(self.parts) == 1:
                raise ValueError(f"an action outside [0, {self.parts[0]}) for a Categorical policy over {self.parts[0]} "
                                 "actions")
            raise ValueError(f"an action component outside [0, n) for a MultiDiscrete policy over nvec {list(self.parts)}")
        if status == 3:
            raise ValueError("obs needs the T*N rollout rows, then N bootstrap rows, then one row per episode end")
        if status != 0:
            raise MemoryError("the actor-critic kernel could not allocate its scratch memory")


class _MLPKernel:
    """An ``mlp()``'s Linear layers as the C side reads them (``sample_args``)."""

    def __init__(self, linears: list[nn.Linear], activation: type[nn.Module], entry: str) -> None:
        loaded = load()
        if loaded is None:
            raise RuntimeError("the compiled kernel is not available (see ascent.kernels.load)")
        self._fn = getattr(loaded[0], entry)
        self._linears = linears
        if any(p is None or p.dtype != torch.float32 or p.device.type != "cpu" for p in self.params):
            raise ValueError("the kernel takes float32 CPU tensors")
        self.out_features = linears[-1].out_features
        self.obs_dim = linears[0].in_features
        self._sizes = (ctypes.c_int32 * (len(linears) + 1))(linears[0].in_features, *[x.out_features for x in linears])
        self._pointers = (_P * (2 * len(linears)))()  # every layer's weight, then every layer's bias
        args = _SampleArgs()
        args.sgemm = loaded[1]
        args.num_linear = len(linears)
        args.activation = 0 if activation is nn.Tanh else 1
        args.sizes = ctypes.cast(self._sizes, _P)
        args.weights = ctypes.cast(self._pointers, _P)
        args.biases = ctypes.addressof(self._pointers) + len(linears) * ctypes.sizeof(_P)
        self._args = args
        self._ref = ctypes.byref(args)

    @property
    def params(self) -> list[nn.Parameter | None]:
        """The layers' current weights, then their biases (looked up each time: a parameter may
        have been replaced since the kernel was built; read from ``_parameters``, which is where
        nn.Module's attribute lookup finds them, without its ~1 µs per attribute)."""
        tables = [lin._parameters for lin in self._linears]
        return [t["weight"] for t in tables] + [t["bias"] for t in tables]

    def bind(self) -> bool:
        """Point the kernel at the parameters' current storage (an optimiser may have moved them
        since the last call), if they are still what it reads them as through raw pointers:
        float32, on the CPU and contiguous. False: something converted or moved them."""
        ptrs = self._pointers
        for i, p in enumerate(self.params):
            if p is None or p.dtype is not torch.float32 or p.is_cuda or not p.is_contiguous():
                return False
            ptrs[i] = p.data_ptr()
        return True

    def _rows(self, obs: np.ndarray, actions: np.ndarray, log_probs: np.ndarray, action_dtype: np.dtype,
              action_shape: tuple[int, ...]) -> Callable[[int], tuple[int, int, int]] | None:
        """For a sampler's ``over_rows``: check time-major NumPy buffers (float32 obs [T or T+1, N,
        obs_dim], actions [T, N, *action_shape] of ``action_dtype``, float32 log_probs [T, N], all
        C-contiguous), bind the parameters, and give ``t -> the addresses of row t of each``; None
        where ``bind()`` fails or the buffers are empty."""
        steps, batch = log_probs.shape
        if (obs.dtype != np.float32 or actions.dtype != action_dtype or log_probs.dtype != np.float32
                or obs.shape[1:] != (batch, self.obs_dim) or obs.shape[0] < steps
                or actions.shape != (steps, batch, *action_shape)
                or not all(x.flags.c_contiguous for x in (obs, actions, log_probs))):
            want = ", ".join(["T", "N", *map(str, action_shape)])
            raise ValueError(f"over_rows takes float32 obs [T, N, {self.obs_dim}], {action_dtype} actions [{want}] and "
                             f"float32 log_probs [T, N], C-contiguous; got {obs.shape} {obs.dtype}, {actions.shape} "
                             f"{actions.dtype}, {log_probs.shape} {log_probs.dtype}")
        if not self.bind() or steps == 0 or batch == 0:
            return None
        obs_at, actions_at, log_probs_at = obs.ctypes.data, actions.ctypes.data, log_probs.ctypes.data
        obs_row, actions_row, log_probs_row = obs[0].nbytes, actions[0].nbytes, log_probs[0].nbytes

        def at(t: int) -> tuple[int, int, int]:
            if not 0 <= t < steps:
                raise IndexError(f"row {t} of a {steps}-step buffer")
            return obs_at + t * obs_row, actions_at + t * actions_row, log_probs_at + t * log_probs_row

        return at

    def _input(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.dim() != 2 or obs.shape[1] != self.obs_dim or obs.shape[0] == 0:
            raise ValueError(f"obs of shape {tuple(obs.shape)} for an MLP over {self.obs_dim} features")
        if obs.dtype is not torch.float32 or obs.is_cuda or not obs.is_contiguous():
            obs = obs.detach().to("cpu", torch.float32).contiguous()
        self._args.batch = obs.shape[0]
        self._args.obs = obs.data_ptr()
        return obs


class CategoricalSampleKernel(_MLPKernel):
    """``__call__(obs)`` -> (action, log pi(action|s)) of an MLP actor with a Categorical head, one
    call instead of a dozen tensor ops, or None when ``bind()`` finds the parameters moved off
    float32 CPU storage; the uniforms come from ``torch.rand``, so torch's generator draws the
    randomness exactly as ``ascent.distributions.sample_categorical`` does. ``masked``: the logits
    are ``masked_logits`` of the MLP's output, the mask the observations' last columns. ``parts``
    (a MultiDiscrete's nvec): the outputs are that many Categoricals' logits side by side, each
    action one index per part ([B, parts]), drawn as ``sample_multi_categorical`` draws them."""

    def __init__(self, linears: list[nn.Linear], activation: type[nn.Module], masked: bool = False,
                 parts: tuple[int, ...] | None = None) -> None:
        super().__init__(linears, activation, "ascent_categorical_sample")
        self.num_actions = self.out_features
        if masked and self.num_actions > self.obs_dim:
            raise ValueError(f"an action mask of {self.num_actions} columns in {self.obs_dim}-wide observations")
        self._args.masked = masked
        self.parts = tuple(parts) if parts is not None else None
        sizes = self.parts or (self.num_actions,)
        self._part_sizes = _part_sizes(sizes, self.num_actions)
        self._args.num_parts, self._args.part_sizes = len(sizes), ctypes.cast(self._part_sizes, _P)
        # an action's shape after the batch: a MultiDiscrete's one index per part
        self._action_shape: tuple[int, ...] = () if self.parts is None else (len(self.parts),)

    def __call__(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        if not self.bind():
            return None
        obs = self._input(obs)  # kept alive until the call returns
        batch = obs.shape[0]
        # one block of [batch, n] per part, in the order one torch.rand per part draws them
        uniforms = torch.rand(batch * self.num_actions)
        actions = torch.empty(batch, *self._action_shape, dtype=torch.int64)
        log_probs = torch.empty(batch)
        self._draw(batch, obs.data_ptr(), uniforms.data_ptr(), actions.data_ptr(), log_probs.data_ptr())
        return actions, log_probs

    def _draw(self, batch: int, obs: int, uniforms: int, actions: int, log_probs: int) -> None:
        """One call of the compiled sampler on ``batch`` rows at these addresses (parameters bound)."""
        a = self._args
        a.batch, a.obs, a.uniforms, a.actions, a.log_probs = batch, obs, uniforms, actions, log_probs
        if self._fn(self._ref) != 0:
            raise MemoryError("the sampling kernel could not allocate its scratch memory")

    def over_rows(self, obs: np.ndarray, actions: np.ndarray, log_probs: np.ndarray) -> Callable[[int], None] | None:
        """``sample(t)``: ``__call__(obs[t])`` written into ``actions[t]`` and ``log_probs[t]`` of
        time-major NumPy buffers (``obs`` [T or T+1, N, obs_dim] float32, ``actions`` [T, N] int64,
        ``log_probs`` [T, N] float32, C-contiguous), for a collector that fills ``obs[t]`` between
        calls; None where ``bind()`` fails. The parameters are bound once, so the caller must not
        step an optimiser between the calls. The T steps' uniforms are drawn here in one
        ``torch.rand`` call, which takes the generator's numbers in the order T calls of
        ``__call__`` would (torch's CPU uniforms are drawn serially)."""
        rows = self._rows(obs, actions, log_probs, np.dtype(np.int64), self._action_shape)
        if rows is None:
            return None
        steps, batch = log_probs.shape
        uniforms = torch.rand(steps, batch, self.num_actions)
        draw, uniforms_at, uniforms_row = self._draw, uniforms.data_ptr(), batch * self.num_actions * 4

        def sample(t: int, _keep_alive: torch.Tensor = uniforms) -> None:  # the kernel reads its memory
            obs_at, actions_at, log_probs_at = rows(t)
            draw(batch, obs_at, uniforms_at + t * uniforms_row, actions_at, log_probs_at)

        return sample


class _FloatActionSampleKernel(_MLPKernel):
    """A compiled sampler whose actions are float rows ``[B, A]``: a Gaussian's, or MultiBinary's
    bits. ``_random`` is what the tensor sampler draws for them (``torch.randn`` or ``torch.rand``),
    drawn here the same way, so torch's generator decides every action as it does there."""

    _random: Callable[..., torch.Tensor]

    def __init__(self, linears: list[nn.Linear], activation: type[nn.Module], entry: str) -> None:
        super().__init__(linears, activation, entry)
        self.action_dim = self.out_features

    def __call__(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        if not self.bind():
            return None
        obs = self._input(obs)
        batch = obs.shape[0]
        drawn = self._random(batch, self.action_dim)
        actions = torch.empty(batch, self.action_dim)
        log_probs = torch.empty(batch)
        self._draw(batch, obs.data_ptr(), drawn.data_ptr(), actions.data_ptr(), log_probs.data_ptr())
        return actions, log_probs

    def _draw(self, batch: int, obs: int, drawn: int, actions: int, log_probs: int) -> None:
        a = self._args
        a.batch, a.obs, a.uniforms, a.box_actions, a.log_probs = batch, obs, drawn, actions, log_probs
        if self._fn(self._ref) != 0:
            raise MemoryError("the sampling kernel could not allocate its scratch memory")


class GaussianSampleKernel(_FloatActionSampleKernel):
    """``__call__(obs)`` -> (action, log pi(action|s)) of an MLP actor whose output is the mean of a
    diagonal Gaussian with the state-independent ``log_std``, in one call; the noise comes from
    ``torch.randn``, drawn as ``ascent.distributions.sample_gaussian`` draws it."""

    _random = staticmethod(torch.randn)

    def __init__(self, linears: list[nn.Linear], activation: type[nn.Module], log_std: nn.Parameter) -> None:
        super().__init__(linears, activation, "ascent_gaussian_sample")
        self._log_std = log_std
        if log_std.shape != (self.action_dim,):
            raise ValueError(f"log_std of shape {tuple(log_std.shape)} for a {self.action_dim}-dimensional mean")

    def bind(self) -> bool:
        ls = self._log_std
        if ls.dtype is not torch.float32 or ls.is_cuda or not ls.is_contiguous() or not super().bind():
            return False
        self._args.log_std = ls.data_ptr()
        return True

    def over_rows(self, obs: np.ndarray, actions: np.ndarray, log_probs: np.ndarray) -> Callable[[int], None] | None:
        """``sample(t)``: ``__call__(obs[t])`` written into ``actions[t]`` ([T, N, A] float32) and
        ``log_probs[t]`` of time-major NumPy buffers, as ``CategoricalSampleKernel.over_rows``. The
        noise is drawn at each call, as the per-step ``sample`` draws it (torch's normal sampler
        takes its numbers in a different order for one large draw)."""
        rows = self._rows(obs, actions, log_probs, np.dtype(np.float32), (self.action_dim,))
        if rows is None:
            return None
        batch, dim, draw, randn = log_probs.shape[1], self.action_dim, self._draw, torch.randn

        def sample(t: int) -> None:
            obs_at, actions_at, log_probs_at = rows(t)
            noise = randn(batch, dim)
            draw(batch, obs_at, noise.data_ptr(), actions_at, log_probs_at)

        return sample


class BernoulliSampleKernel(_FloatActionSampleKernel):
    """``__call__(obs)`` -> (bits as float 0 / 1 [B, A], log pi(bits|s)) of an MLP actor whose outputs
    are one Bernoulli's logit per bit, in one call; the uniforms come from ``torch.rand``, drawn as
    ``ascent.distributions.sample_bernoulli`` draws them."""

    _random = staticmethod(torch.rand)

    def __init__(self, linears: list[nn.Linear], activation: type[nn.Module]) -> None:
        super().__init__(linears, activation, "ascent_bernoulli_sample")

    def over_rows(self, obs: np.ndarray, actions: np.ndarray, log_probs: np.ndarray) -> Callable[[int], None] | None:
        """``sample(t)``: ``__call__(obs[t])`` written into ``actions[t]`` ([T, N, A] float32) and
        ``log_probs[t]``, as ``CategoricalSampleKernel.over_rows``, the T steps' uniforms in one
        ``torch.rand`` (drawn serially, as T calls would draw them)."""
        rows = self._rows(obs, actions, log_probs, np.dtype(np.float32), (self.action_dim,))
        if rows is None:
            return None
        steps, batch = log_probs.shape
        uniforms = torch.rand(steps, batch, self.action_dim)
        draw, uniforms_at, uniforms_row = self._draw, uniforms.data_ptr(), batch * self.action_dim * 4

        def sample(t: int, _keep_alive: torch.Tensor = uniforms) -> None:
            obs_at, actions_at, log_probs_at = rows(t)
            draw(batch, obs_at, uniforms_at + t * uniforms_row, actions_at, log_probs_at)

        return sample


class MLPForwardKernel(_MLPKernel):
    """``__call__(obs)`` -> the MLP's output ``[B, out]`` in one call (the critic's V(s) for the
    collector), or None when ``bind()`` finds the parameters moved off float32 CPU storage."""

    def __init__(self, linears: list[nn.Linear], activation: type[nn.Module]) -> None:
        super().__init__(linears, activation, "ascent_mlp_forward")

    def __call__(self, obs: torch.Tensor) -> torch.Tensor | None:
        if not self.bind():
            return None
        obs = self._input(obs)
        out = torch.empty(obs.shape[0], self.out_features)
        if self._fn(self._ref, out.data_ptr()) != 0:
            raise MemoryError("the MLP kernel could not allocate its scratch memory")
        return out


class ValueStepKernel(_MLPKernel):
    """``__call__(obs, targets)`` adds into a critic MLP's ``.grad`` the gradient of
    mean((V(s) - target)^2) (``ascent.losses.value_loss`` without clipping) and returns that loss,
    or None when ``bind()`` finds the parameters or their gradients off float32 CPU storage."""

    def __init__(self, linears: list[nn.Linear], activation: type[nn.Module]) -> None:
        super().__init__(linears, activation, "ascent_value_step")
        if self.out_features != 1:
            raise ValueError(f"a critic has one output, not {self.out_features}")
        n = len(linears)
        self._grads = (_P * (2 * n))()
        self._grad_weights, self._grad_biases = ctypes.addressof(self._grads), ctypes.addressof(self._grads) + n * ctypes.sizeof(_P)

    def __call__(self, obs: torch.Tensor, targets: torch.Tensor) -> float | None:
        if not self.bind():
            return None
        params = self.params
        for i, p in enumerate(params):
            g = p.grad  # type: ignore[union-attr]
            if g is None or g.dtype is not torch.float32 or g.is_cuda or not g.is_contiguous():
                return None
            self._grads[i] = g.data_ptr()
        obs = self._input(obs)
        targets = _as(targets.detach(), torch.float32, obs.shape[0])
        loss = ctypes.c_float()
        if self._fn(self._ref, targets.data_ptr(), self._grad_weights, self._grad_biases, ctypes.byref(loss)) != 0:
            raise MemoryError("the value kernel could not allocate its scratch memory")
        return loss.value


def gae(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor, terminated: torch.Tensor,
        dones: torch.Tensor, gamma: float, lam: float) -> torch.Tensor | None:
    """``ascent.returns.gae`` in one compiled pass, equal to the bit, for float32 CPU tensors of one
    shape (bool flags); None where it does not apply or no library can be had."""
    loaded = load()
    if loaded is None or rewards.dim() == 0:
        return None
    tensors = (rewards, values, next_values)
    if any(t.dtype is not torch.float32 or t.is_cuda or not t.is_contiguous() for t in tensors) or any(
            f.dtype is not torch.bool or f.is_cuda or not f.is_contiguous() for f in (terminated, dones)):
        return None
    T = rewards.shape[0]
    N = rewards.numel() // T if T else 0
    out = torch.empty_like(rewards)
    if T and N:
        loaded[0].ascent_gae(T, N, *(t.data_ptr() for t in (*tensors, terminated, dones)), gamma, lam, out.data_ptr())
    return out
