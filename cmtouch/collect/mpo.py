"""Maximum a-posteriori Policy Optimisation (MPO) in PyTorch, and the "mpo" policy.

Abdolmaleki et al. 2018 ("Maximum a Posteriori Policy Optimisation", ICLR;
and "Relative Entropy Regularized Policy Iteration", 2018, for the decoupled
mean/covariance constraints). No maintained PyTorch MPO exists on PyPI
(acme's is JAX/TF), so this module implements the algorithm:

* Policy: diagonal Gaussian ``N(μ(s), diag σ(s)²)``; ``μ = A·tanh(·)`` keeps
  the mean inside the action bound ``A``; samples are clipped to ±A by the
  environment (and here, before the critic sees them).
* Critic: two Q networks (the target uses their minimum, as in TD3/SAC —
  a stabiliser on this small budget, where the paper's MPO used Retrace),
  n-step TD targets with the expectation over the *target* policy
  estimated from ``num_samples`` actions.
* E-step: for each state, ``num_samples`` actions from the target policy are
  weighted by ``softmax(Q/η)``; the temperature η minimises the dual
  ``g(η) = η ε + η · mean_s log mean_a exp(Q(s,a)/η)`` so that the
  non-parametric improved policy stays within KL ε of the target policy.
* M-step: weighted maximum likelihood, decoupled: the mean is fitted with the
  target covariance and the covariance with the target mean, each under its
  own KL trust region (ε_μ, ε_Σ) enforced by a Lagrange multiplier.
* Target networks (policy and critic) are copied every
  ``target_update_period`` learner steps; a replay buffer stores n-step
  transitions.

The agent is blind: its observation is :func:`encode_observation` of joint
angles, joint velocities, fingertip touch and contact flags — never the
camera. At collection time the "mpo" policy *samples* from its Gaussian with
a per-episode seeded generator, so episodes stay a pure function of their
seed while the exploration noise keeps episodes of one object different.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from cmtouch.collect.policies import Policy
from cmtouch.data.schema import CONTACTS, JOINTS_POS, JOINTS_VEL, SPATIAL_TOUCH
from cmtouch.sim.hand import NUM_ACTUATORS

#: Blind observation size: 24 joint angles + 24 velocities + 15 touch + 5 contacts.
OBS_DIM = 24 + 24 + 15 + 5
#: The committed weights of the trained agent (see policies/README.md).
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[2] / "policies" / "mpo_props.pt"
_MIN_STD = 1e-3


def encode_observation(observation: Mapping[str, np.ndarray]) -> np.ndarray:
    """The agent's input: a fixed, hand-scaled vector of blind observations.

    Velocities are scaled by 0.1 and forces squashed by ``log1p`` so every
    component is O(1) without running statistics (which would make the
    policy's input depend on its own history).

    Args:
      observation: a (blind) observation dict of :class:`cmtouch.sim.env.TouchEnv`.

    Returns:
      float32 [:data:`OBS_DIM`].

    Raises:
      ValueError: if a required key is missing.
    """
    for key in (JOINTS_POS, JOINTS_VEL, SPATIAL_TOUCH):
        if key not in observation:
            raise ValueError(f"MPO observation lacks {key!r} (has {sorted(observation)})")
    contacts = observation.get(CONTACTS)
    if contacts is None:
        # Contact flags are derivable from touch: any force on the fingertip.
        contacts = np.asarray(observation[SPATIAL_TOUCH]).reshape(5, 3).sum(1) > 0
    return np.concatenate([
        np.asarray(observation[JOINTS_POS], np.float32),
        0.1 * np.asarray(observation[JOINTS_VEL], np.float32),
        np.log1p(np.abs(np.asarray(observation[SPATIAL_TOUCH], np.float32))),
        np.asarray(contacts, np.float32),
    ]).astype(np.float32)


# ---------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------

def _mlp(sizes: list[int], out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.LayerNorm(b) if not layers else nn.Identity(), nn.ReLU()]
    layers.append(nn.Linear(sizes[-1], out))
    return nn.Sequential(*layers)


class GaussianActor(nn.Module):
    """Diagonal Gaussian policy head.

    Args:
      obs_dim: observation size.
      act_dim: action size.
      hidden: hidden widths.
      action_scale: bound A of the mean (``μ = A tanh``).
      init_std: standard deviation at initialisation.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...] = (256, 256),
                 action_scale: float = 2.0, init_std: float = 0.7):
        super().__init__()
        self.act_dim = act_dim
        self.action_scale = float(action_scale)
        self.net = _mlp([obs_dim, *hidden], 2 * act_dim)
        # softplus(b) + min = init_std at a zero pre-activation.
        self._std_bias = math.log(math.expm1(max(init_std - _MIN_STD, 1e-6)))
        with torch.no_grad():
            self.net[-1].weight.mul_(0.1)
            self.net[-1].bias.zero_()

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (mean, std), each [..., act_dim]."""
        h = self.net(obs)
        mean, pre_std = h[..., : self.act_dim], h[..., self.act_dim:]
        return self.action_scale * torch.tanh(mean), F.softplus(pre_std + self._std_bias) + _MIN_STD


class TwinCritic(nn.Module):
    """Two independent Q(s, a) networks."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...] = (256, 256)):
        super().__init__()
        self.q1 = _mlp([obs_dim + act_dim, *hidden], 1)
        self.q2 = _mlp([obs_dim + act_dim, *hidden], 1)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (q1, q2), each [...] (last dim squeezed)."""
        x = torch.cat([obs, act], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


# ---------------------------------------------------------------------------
# The losses (pure functions of tensors; tested on tiny inputs)
# ---------------------------------------------------------------------------

def e_step_weights(q: torch.Tensor, temperature: torch.Tensor) -> torch.Tensor:
    """Non-parametric E-step weights ``softmax(Q/η)`` over the sampled actions.

    Args:
      q: [N, B] Q values of N sampled actions for each of B states.
      temperature: η > 0 (scalar tensor).

    Returns:
      [N, B] weights; each column sums to 1. No gradient flows.
    """
    return torch.softmax(q.detach() / temperature.detach(), dim=0)


def temperature_dual(q: torch.Tensor, temperature: torch.Tensor, epsilon: float) -> torch.Tensor:
    """The dual of the E-step: ``η ε + η mean_B log mean_N exp(Q/η)``.

    Minimising it over η gives the temperature at which the reweighted
    policy's KL to the sampling policy is ε.

    Args:
      q: [N, B] Q values (treated as constants).
      temperature: η > 0, differentiable scalar tensor.
      epsilon: the E-step KL bound ε.

    Returns:
      Scalar loss, differentiable in η.
    """
    n = q.shape[0]
    lse = torch.logsumexp(q.detach() / temperature, dim=0) - math.log(n)
    return temperature * epsilon + temperature * lse.mean()


def gaussian_kl(mean_p: torch.Tensor, std_p: torch.Tensor, mean_q: torch.Tensor, std_q: torch.Tensor) -> torch.Tensor:
    """Per-dimension KL(N(mean_p, std_p²) ‖ N(mean_q, std_q²)) for diagonal Gaussians.

    Returns:
      Tensor of the inputs' broadcast shape (sum over the last dim for the full KL).
    """
    var_p, var_q = std_p.pow(2), std_q.pow(2)
    return torch.log(std_q / std_p) + (var_p + (mean_p - mean_q).pow(2)) / (2 * var_q) - 0.5


def decoupled_mstep_loss(
    actions: torch.Tensor,
    weights: torch.Tensor,
    mean: torch.Tensor,
    std: torch.Tensor,
    target_mean: torch.Tensor,
    target_std: torch.Tensor,
    alpha_mean: torch.Tensor,
    alpha_std: torch.Tensor,
    epsilon_mean: float,
    epsilon_std: float,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Decoupled weighted-ML M-step with KL trust regions on mean and covariance.

    The mean part uses ``N(mean, target_std)``, the covariance part
    ``N(target_mean, std)``; each fits the E-step's weighted samples and is
    kept within its KL bound of the target policy by a Lagrange multiplier
    (the multiplier's own loss ``α (ε − KL)`` is minimised: it grows while
    the constraint is violated).

    Args:
      actions: [N, B, D] sampled actions.
      weights: [N, B] E-step weights (columns sum to 1).
      mean, std: [B, D] online policy.
      target_mean, target_std: [B, D] target policy (constants).
      alpha_mean, alpha_std: positive multipliers (differentiable scalars).
      epsilon_mean, epsilon_std: KL bounds.

    Returns:
      (loss, stats) — the loss sums the policy and multiplier losses.
    """
    tm, ts = target_mean.detach(), target_std.detach()
    logp_mean = torch.distributions.Normal(mean, ts).log_prob(actions).sum(-1)  # [N, B]
    logp_std = torch.distributions.Normal(tm, std).log_prob(actions).sum(-1)
    w = weights.detach()
    nll = -(w * logp_mean).sum(0).mean() - (w * logp_std).sum(0).mean()
    kl_mean = gaussian_kl(tm, ts, mean, ts).sum(-1).mean()
    kl_std = gaussian_kl(tm, ts, tm, std).sum(-1).mean()
    policy_loss = nll + alpha_mean.detach() * kl_mean + alpha_std.detach() * kl_std
    alpha_loss = alpha_mean * (epsilon_mean - kl_mean.detach()) + alpha_std * (epsilon_std - kl_std.detach())
    stats = {"kl_mean": kl_mean.detach(), "kl_std": kl_std.detach(), "nll": nll.detach()}
    return policy_loss + alpha_loss, stats


# ---------------------------------------------------------------------------
# Replay
# ---------------------------------------------------------------------------

class ReplayBuffer:
    """A ring buffer of n-step transitions ``(s, a, R_n, γ^k, s_{t+k})``.

    Args:
      capacity: transitions kept.
      obs_dim: observation size.
      act_dim: action size.
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        if capacity < 1:
            raise ValueError(f"replay capacity must be ≥ 1, got {capacity}")
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.act = np.zeros((capacity, act_dim), np.float32)
        self.ret = np.zeros(capacity, np.float32)
        self.disc = np.zeros(capacity, np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.size = 0
        self.pos = 0

    def add(self, obs: np.ndarray, act: np.ndarray, ret: float, disc: float, next_obs: np.ndarray) -> None:
        """Stores one n-step transition (``disc`` = γ^k, 0 at a true termination)."""
        i = self.pos
        self.obs[i], self.act[i], self.ret[i], self.disc[i], self.next_obs[i] = obs, act, ret, disc, next_obs
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """A uniform minibatch as tensors."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = rng.integers(0, self.size, size=batch)
        return {k: torch.from_numpy(getattr(self, k)[idx]) for k in ("obs", "act", "ret", "disc", "next_obs")}

    def state_dict(self) -> dict[str, np.ndarray | int]:
        """The filled part, for checkpoints."""
        n = self.size
        return {"obs": self.obs[:n].copy(), "act": self.act[:n].copy(), "ret": self.ret[:n].copy(),
                "disc": self.disc[:n].copy(), "next_obs": self.next_obs[:n].copy(), "pos": self.pos}

    def load_state_dict(self, state: Mapping) -> None:
        """Restores :meth:`state_dict` output."""
        n = len(state["ret"])
        if n > self.capacity:
            raise ValueError(f"replay state holds {n} transitions, capacity is {self.capacity}")
        for k in ("obs", "act", "ret", "disc", "next_obs"):
            getattr(self, k)[:n] = np.asarray(state[k])
        self.size, self.pos = n, int(state["pos"])


class NStepAccumulator:
    """Turns a stream of one-step transitions into n-step ones (per episode)."""

    def __init__(self, n: int, gamma: float):
        if n < 1:
            raise ValueError(f"n_step must be ≥ 1, got {n}")
        self.n, self.gamma = n, gamma
        self._buf: list[tuple[np.ndarray, np.ndarray, float]] = []

    def push(self, obs, act, reward: float, next_obs, terminal: bool, last: bool, out: ReplayBuffer) -> None:
        """Adds one step; emits ready n-step transitions into ``out``.

        Args:
          terminal: the episode ended with no bootstrap (a true termination).
          last: the episode ended (termination or time limit): flush.
        """
        self._buf.append((obs, act, float(reward)))
        if len(self._buf) >= self.n:
            self._emit(next_obs, terminal, out)
        if last:
            while self._buf:
                self._emit(next_obs, terminal, out)

    def _emit(self, next_obs, terminal: bool, out: ReplayBuffer) -> None:
        ret = sum(r * self.gamma**k for k, (_, _, r) in enumerate(self._buf))
        disc = 0.0 if terminal else self.gamma ** len(self._buf)
        obs, act, _ = self._buf.pop(0)
        out.add(obs, act, ret, disc, next_obs)


# ---------------------------------------------------------------------------
# The learner
# ---------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class MPOConfig:
    """MPO hyper-parameters (acme's defaults where they exist).

    Attributes:
      hidden: widths of the actor MLP.
      critic_hidden: widths of each Q network (smaller: the E-step evaluates
        them on batch × num_samples actions, the update's main cost on CPU).
      gamma: discount.
      n_step: n of the n-step TD target.
      batch_size: transitions per update.
      num_samples: actions sampled per state in the E-step / TD target.
      epsilon: E-step KL bound ε.
      epsilon_mean: M-step KL bound on the mean.
      epsilon_std: M-step KL bound on the covariance.
      actor_lr, critic_lr, dual_lr: Adam learning rates.
      target_update_period: learner steps between target-network copies.
      action_scale: action bound A (rad/s).
      init_std: initial policy std.
      grad_clip: gradient-norm clip of actor and critic.
    """

    hidden: tuple[int, ...] = (256, 256)
    critic_hidden: tuple[int, ...] = (128, 128)
    gamma: float = 0.95
    n_step: int = 3
    batch_size: int = 64
    num_samples: int = 10
    epsilon: float = 0.1
    epsilon_mean: float = 2.5e-3
    epsilon_std: float = 1e-5
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    dual_lr: float = 1e-2
    target_update_period: int = 100
    action_scale: float = 2.0
    init_std: float = 0.7
    grad_clip: float = 40.0

    def __post_init__(self) -> None:
        if not 0 < self.gamma < 1:
            raise ValueError(f"gamma must be in (0, 1), got {self.gamma}")
        for name in ("epsilon", "epsilon_mean", "epsilon_std", "actor_lr", "critic_lr", "dual_lr", "action_scale"):
            if getattr(self, name) <= 0:
                raise ValueError(f"MPOConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.num_samples < 2 or self.batch_size < 1 or self.target_update_period < 1:
            raise ValueError("num_samples must be ≥ 2, batch_size and target_update_period ≥ 1")


def _softplus_param(x: torch.Tensor) -> torch.Tensor:
    return F.softplus(x) + 1e-8


class MPOLearner:
    """Networks, targets, duals and optimisers; :meth:`update` is one MPO step.

    Args:
      obs_dim: observation size.
      act_dim: action size.
      config: hyper-parameters.
      seed: seed of the network initialisation and of the learner's sampling.
    """

    def __init__(self, obs_dim: int, act_dim: int, config: MPOConfig = MPOConfig(), seed: int = 0):
        self.config = config
        self.obs_dim, self.act_dim = obs_dim, act_dim
        gen_state = torch.random.get_rng_state()
        torch.manual_seed(seed)
        self.actor = GaussianActor(obs_dim, act_dim, config.hidden, config.action_scale, config.init_std)
        self.critic = TwinCritic(obs_dim, act_dim, config.critic_hidden)
        torch.random.set_rng_state(gen_state)
        self.target_actor = copy.deepcopy(self.actor).requires_grad_(False)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        # Dual variables in softplus space; initial η = 1, α_μ = α_Σ = 1.
        inv1 = math.log(math.expm1(1.0))
        self.log_temperature = torch.tensor(inv1, requires_grad=True)
        self.log_alpha_mean = torch.tensor(inv1, requires_grad=True)
        self.log_alpha_std = torch.tensor(inv1, requires_grad=True)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr)
        self.dual_opt = torch.optim.Adam([self.log_temperature, self.log_alpha_mean, self.log_alpha_std], lr=config.dual_lr)
        self.generator = torch.Generator().manual_seed(seed + 1)
        self.steps = 0

    def _sample(self, mean: torch.Tensor, std: torch.Tensor, n: int) -> torch.Tensor:
        eps = torch.randn((n, *mean.shape), generator=self.generator)
        a = mean.unsqueeze(0) + std.unsqueeze(0) * eps
        return a.clamp(-self.config.action_scale, self.config.action_scale)

    def update(self, batch: Mapping[str, torch.Tensor]) -> dict[str, float]:
        """One learner step on a minibatch (critic, then policy and duals).

        Args:
          batch: ``obs`` [B, O], ``act`` [B, A], ``ret`` [B] (n-step reward sum),
            ``disc`` [B] (γ^k or 0), ``next_obs`` [B, O].

        Returns:
          Scalar diagnostics.
        """
        c = self.config
        obs, act, ret, disc, next_obs = (batch[k] for k in ("obs", "act", "ret", "disc", "next_obs"))
        b, n = obs.shape[0], c.num_samples
        # -- critic: n-step target with E_{a'~π_target} min(Q1', Q2').
        with torch.no_grad():
            tm_next, ts_next = self.target_actor(next_obs)
            a_next = self._sample(tm_next, ts_next, n)  # [N, B, A]
            q1n, q2n = self.target_critic(next_obs.unsqueeze(0).expand(n, b, -1), a_next)
            v_next = torch.minimum(q1n, q2n).mean(0)
            y = ret + disc * v_next
        q1, q2 = self.critic(obs, act)
        critic_loss = 0.5 * (F.mse_loss(q1, y) + F.mse_loss(q2, y))
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        nn.utils.clip_grad_norm_(self.critic.parameters(), c.grad_clip)
        self.critic_opt.step()
        # -- E-step on the current states with the target networks.
        with torch.no_grad():
            tm, ts = self.target_actor(obs)
            actions = self._sample(tm, ts, n)  # [N, B, A]
            qa, qb = self.target_critic(obs.unsqueeze(0).expand(n, b, -1), actions)
            q = torch.minimum(qa, qb)  # [N, B]
        temperature = _softplus_param(self.log_temperature)
        dual_loss = temperature_dual(q, temperature, c.epsilon)
        weights = e_step_weights(q, temperature)
        # -- M-step.
        mean, std = self.actor(obs)
        alpha_mean, alpha_std = _softplus_param(self.log_alpha_mean), _softplus_param(self.log_alpha_std)
        mloss, stats = decoupled_mstep_loss(
            actions, weights, mean, std, tm, ts, alpha_mean, alpha_std, c.epsilon_mean, c.epsilon_std)
        self.actor_opt.zero_grad(set_to_none=True)
        self.dual_opt.zero_grad(set_to_none=True)
        (mloss + dual_loss).backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), c.grad_clip)
        self.actor_opt.step()
        self.dual_opt.step()
        self.steps += 1
        if self.steps % c.target_update_period == 0:
            self.target_actor.load_state_dict(self.actor.state_dict())
            self.target_critic.load_state_dict(self.critic.state_dict())
        return {
            "critic_loss": float(critic_loss.detach()), "q": float(q.mean()), "temperature": float(temperature.detach()),
            "alpha_mean": float(alpha_mean.detach()), "alpha_std": float(alpha_std.detach()), "kl_mean": float(stats["kl_mean"]),
            "kl_std": float(stats["kl_std"]), "policy_std": float(std.detach().mean()),
        }

    @torch.no_grad()
    def act(self, obs: np.ndarray, rng: np.random.Generator, stochastic: bool = True) -> np.ndarray:
        """An action for one observation (numpy noise: seeded per caller)."""
        mean, std = self.actor(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0))
        mean, std = mean[0].numpy().astype(np.float64), std[0].numpy().astype(np.float64)
        a = mean + std * rng.normal(size=mean.shape) if stochastic else mean
        return np.clip(a, -self.config.action_scale, self.config.action_scale)

    def state_dict(self) -> dict:
        """Everything needed to resume learning (tensors and plain types only)."""
        return {
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
            "target_actor": self.target_actor.state_dict(), "target_critic": self.target_critic.state_dict(),
            "duals": torch.stack([self.log_temperature.detach(), self.log_alpha_mean.detach(), self.log_alpha_std.detach()]),
            "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "dual_opt": self.dual_opt.state_dict(), "generator": self.generator.get_state(), "steps": self.steps,
        }

    def load_state_dict(self, state: Mapping) -> None:
        """Restores :meth:`state_dict` output."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.target_actor.load_state_dict(state["target_actor"])
        self.target_critic.load_state_dict(state["target_critic"])
        with torch.no_grad():
            self.log_temperature.copy_(state["duals"][0])
            self.log_alpha_mean.copy_(state["duals"][1])
            self.log_alpha_std.copy_(state["duals"][2])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.dual_opt.load_state_dict(state["dual_opt"])
        self.generator.set_state(state["generator"])
        self.steps = int(state["steps"])


# ---------------------------------------------------------------------------
# Weights file and the collection policy
# ---------------------------------------------------------------------------

def save_actor(learner: MPOLearner, path: str | Path, meta: Mapping[str, float | int | str]) -> Path:
    """Writes the actor's weights (the only part collection needs), atomically.

    Args:
      learner: the trained learner.
      path: destination ``.pt``.
      meta: provenance stored beside the weights (numbers and strings only).

    Returns:
      The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "actor": {k: v.detach().clone() for k, v in learner.actor.state_dict().items()},
        "obs_dim": learner.obs_dim, "act_dim": learner.act_dim,
        "hidden": list(learner.config.hidden), "action_scale": learner.config.action_scale,
        # Plain types only, so that weights_only loading accepts the file.
        "meta": {str(k): (v if isinstance(v, (int, float, bool)) else str(v)) for k, v in meta.items()},
    }
    from cmtouch.files import atomic_writer

    with atomic_writer(path) as fh:
        torch.save(payload, fh)
    return path


def load_actor(path: str | Path) -> tuple[GaussianActor, dict]:
    """Loads :func:`save_actor` output (``weights_only=True``: the file stays data).

    Raises:
      FileNotFoundError: if the file is missing (the message says how to make it).
      ValueError: if the file lacks a required entry.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"MPO weights {path} not found; train them with `python -m cmtouch.collect.train_policy`")
    payload = torch.load(path, map_location="cpu", weights_only=True)
    for key in ("actor", "obs_dim", "act_dim", "hidden", "action_scale"):
        if key not in payload:
            raise ValueError(f"MPO weights {path} lack {key!r}")
    actor = GaussianActor(int(payload["obs_dim"]), int(payload["act_dim"]), tuple(payload["hidden"]),
                          float(payload["action_scale"]))
    actor.load_state_dict(payload["actor"])
    actor.eval()
    return actor, dict(payload.get("meta", {}))


#: The collector's noise scale: σ × 0.1. Measured in docs/informativeness.md
#: (48 props, raw classifier, 30 episodes a class, 8/4 mm placement jitter):
#: the trained policy's own noise (1) → 30.8 %, 0.25 → 50.8 %, 0.1 → 60.8 %;
#: with the collector's 2/1 mm placement (EnvConfig), 0.1 → 84.6 %.
COLLECTION_STD_SCALE = 0.1


class MPOPolicy(Policy):
    """The trained MPO agent as a collection policy (stochastic, blind).

    Each step samples ``μ + s·σ ⊙ ξ`` with ξ from the policy's per-episode
    generator (:meth:`Policy.reset`), so an episode is a pure function of its
    seed. ``s = std_scale``: 1 = the trained policy's own exploration noise,
    0 = its mean, default :data:`COLLECTION_STD_SCALE`.

    Args:
      weights: path of the actor weights (default: the committed ones).
      std_scale: multiplier of the policy's standard deviation.
      max_velocity: the action bound.
    """

    name = "mpo"

    def __init__(self, weights: str | Path | None = None, std_scale: float = COLLECTION_STD_SCALE,
                 max_velocity: float = 2.0):
        super().__init__(max_velocity)
        if std_scale < 0:
            raise ValueError(f"std_scale must be ≥ 0, got {std_scale}")
        self.weights = Path(weights or DEFAULT_WEIGHTS)
        self.actor, self.meta = load_actor(self.weights)
        self.std_scale = float(std_scale)

    def fingerprint(self) -> str:
        """sha256 of the weights file and the noise scale (the collector checks it on reruns)."""
        import hashlib

        return f"{hashlib.sha256(self.weights.read_bytes()).hexdigest()}:std_scale={self.std_scale}"

    def act(self, observation: dict) -> np.ndarray:
        with torch.no_grad():
            mean, std = self.actor(torch.from_numpy(encode_observation(observation)).unsqueeze(0))
        mean, std = mean[0].double().numpy(), std[0].double().numpy()
        return mean + self.std_scale * std * self.rng.normal(size=NUM_ACTUATORS)

