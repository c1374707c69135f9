"""Blind exploration policies: one interface for scripted, random and MPO agents.

A policy never sees vision: :meth:`Policy.__call__` strips the camera from
the observation before :meth:`Policy.act` sees it (the paper's agent is blind
so that proprioception carries no visual bias). Every policy is seeded per
episode (:meth:`Policy.reset`), so an episode stays a pure function of its
index.
"""

from __future__ import annotations

import abc
import importlib
from collections.abc import Callable

import dm_env
import numpy as np

from cmtouch.data.schema import CONTACTS, JOINTS_POS, JOINTS_VEL, SPATIAL_TOUCH
from cmtouch.sim.hand import NUM_ACTUATORS

#: Observation keys a blind policy may read.
BLIND_KEYS = (JOINTS_POS, JOINTS_VEL, SPATIAL_TOUCH, CONTACTS)

# Actuator indices (order of the hand's actuators, see cmtouch.sim.hand):
# WRJ1 WRJ0 | FFJ3 FFJ2 FFJ1 | MFJ3 MFJ2 MFJ1 | RFJ3 RFJ2 RFJ1 | LFJ4 LFJ3 LFJ2 LFJ1 | THJ4..THJ0
FLEXORS = np.array([3, 4, 6, 7, 9, 10, 13, 14])  # J2 and J1 of the four fingers
SPREAD = np.array([2, 5, 8, 12])  # J3: abduction
THUMB = np.array([15, 16, 17, 18, 19])
WRIST = np.array([0, 1])


def blind_observation(observation: dict) -> dict:
    """The part of an observation a blind policy may use (no camera)."""
    return {k: observation[k] for k in BLIND_KEYS if k in observation}


class Policy(abc.ABC):
    """A blind, per-episode-seeded controller producing joint velocities."""

    name: str = "policy"

    def __init__(self, max_velocity: float = 2.0):
        self.max_velocity = max_velocity
        self.rng = np.random.default_rng(0)
        self.t = 0

    def reset(self, seed: int) -> None:
        """Starts an episode: reseeds the policy's own randomness."""
        self.rng = np.random.default_rng(seed)
        self.t = 0
        self._reset()

    def __call__(self, timestep: dm_env.TimeStep) -> np.ndarray:
        action = self.act(blind_observation(timestep.observation))
        self.t += 1
        return np.clip(np.asarray(action, dtype=np.float64), -self.max_velocity, self.max_velocity)

    def _reset(self) -> None:  # noqa: B027 - optional hook
        """Per-episode state (called by :meth:`reset`)."""

    @abc.abstractmethod
    def act(self, observation: dict) -> np.ndarray:
        """Returns a [20] velocity command from a blind observation."""


class RandomPolicy(Policy):
    """Uniform random joint velocities in ±``scale`` (a baseline)."""

    name = "random"

    def __init__(self, scale: float = 1.0, max_velocity: float = 2.0):
        super().__init__(max_velocity)
        self.scale = scale

    def act(self, observation: dict) -> np.ndarray:
        return self.rng.uniform(-self.scale, self.scale, size=NUM_ACTUATORS)


class ScriptedGraspPolicy(Policy):
    """A contact-driven probing policy: close until touch, press, release, re-aim.

    Each cycle aims the hand anew (finger spread, wrist, thumb opposition,
    little-finger cupping), then flexes every digit at the episode's closing
    speed *until its fingertip touches the object* (the ``contacts`` flags,
    or any fingertip force when they are absent); from then on the digit
    holds a flexion just past its first-contact angle (the episode's press
    depth) for the hold time; then the fingers open to the episode's release
    level and the next cycle starts. The angles at which the fingertips stop
    are set by the object's geometry (size, shape, pose) and the force of
    the press by its stiffness, so the policy is *purposeful*; the
    per-episode draws (speed, press depth, timing, aims) and OU noise keep
    episodes of one object different (*stochastic*).

    Args:
      noise: Ornstein–Uhlenbeck noise scale (rad/s) added to every command.
      max_velocity: the action bound.
      randomize: scale (0..1) of the per-episode/per-cycle parameter ranges
        around their centres (0: every episode alike but for the OU noise and
        the placement). Default 0.3: measured in docs/informativeness.md, the
        full ranges (1.0) cost contacts and half the classifier accuracy.
    """

    name = "scripted"

    def __init__(self, noise: float = 0.2, max_velocity: float = 2.0, randomize: float = 0.3):
        super().__init__(max_velocity)
        if noise < 0 or not 0 <= randomize <= 1:
            raise ValueError(f"need noise ≥ 0 and randomize in [0, 1], got {noise}, {randomize}")
        self.noise = noise
        self.randomize = randomize

    def _u(self, lo: float, hi: float, size=None):
        mid, half = (lo + hi) / 2, (hi - lo) / 2 * self.randomize
        return self.rng.uniform(mid - half, mid + half, size=size)

    def _reset(self) -> None:
        self.speed = self._u(0.8, 1.6)          # rad/s of the J2 flexors while closing
        self.j1_ratio = self._u(0.7, 1.2)       # J1 speed relative to J2
        self.press = self._u(0.03, 0.2)         # press depth past first contact (rad)
        self.hold = int(round(self._u(12, 36)))  # steps pressing
        self.release_steps = int(round(self._u(4, 10)))
        self.open_level = self._u(0.1, 0.45)    # flexion the fingers open back to (rad)
        self.ou = np.zeros(NUM_ACTUATORS)
        self._new_cycle()

    def _new_cycle(self) -> None:
        aim = np.zeros(NUM_ACTUATORS)
        aim[SPREAD] = self._u(-0.25, 0.25) + self._u(-0.1, 0.1, size=4)  # common + individual abduction
        aim[0] = self._u(-0.2, 0.1)             # WRJ1
        aim[1] = self._u(-0.25, 0.25)           # WRJ0
        aim[11] = self._u(0.0, 0.6)             # LFJ4 (cupping)
        aim[15] = self._u(0.3, 0.7)             # THJ4 (rotation)
        aim[18] = 1.5 * (aim[15] - 0.5) + self._u(-0.1, 0.1)  # THJ1 follows the rotation
        aim[17] = self._u(-0.15, 0.15)          # THJ2
        aim[19] = self._u(-0.8, -0.3)           # THJ0
        self.aim = aim
        self.phase, self.phase_t = "close", 0
        self.max_close = int(round(self._u(25, 45)))
        # Per digit (ff, mf, rf, lf, th): flexion targets once it has touched.
        self.grip: list[np.ndarray | None] = [None] * 5

    def act(self, observation: dict) -> np.ndarray:
        q = np.asarray(observation[JOINTS_POS])[_ACTUATED_JOINTS]
        if CONTACTS in observation:
            touching = np.asarray(observation[CONTACTS], bool)
        else:  # any force on the fingertip (also finger-on-finger)
            touching = np.asarray(observation[SPATIAL_TOUCH]).reshape(5, 3)[:, 0] > 0.05
        v = 4.0 * (self.aim - q)                # aim the non-flexing joints
        self.phase_t += 1
        if self.phase in ("close", "hold"):
            for f, joints in enumerate(_DIGIT_FLEXORS):
                joints = list(joints)
                if self.grip[f] is None and touching[f]:
                    # First touch: press a little past where the surface was met, then hold there.
                    ratio = np.array([1.0, self.j1_ratio][: len(joints)])
                    self.grip[f] = q[joints] + self.press * ratio
                if self.grip[f] is None:
                    v[joints] = self.speed * np.array([1.0, self.j1_ratio][: len(joints)])
                else:
                    v[joints] = 5.0 * (self.grip[f] - q[joints])
            done = all(self.grip[f] is not None or q[j[0]] > 1.4 for f, j in enumerate(_DIGIT_FLEXORS))
            if self.phase == "close" and (done or self.phase_t >= self.max_close):
                self.phase, self.phase_t = "hold", 0
            elif self.phase == "hold" and self.phase_t >= self.hold:
                self.phase, self.phase_t = "release", 0
        else:
            for joints in _DIGIT_FLEXORS:
                joints = list(joints)
                v[joints] = 6.0 * (self.open_level - q[joints])
            if self.phase_t >= self.release_steps:
                self._new_cycle()
        self.ou += -0.15 * self.ou + self.noise * self.rng.normal(size=NUM_ACTUATORS)
        return v + self.ou


class FlexExtendCyclePolicy(Policy):
    """Flexes every digit for ``half_period`` steps, extends it for as long, and so on; plus noise.

    The flexing actuators are those of :data:`_DIGIT_FLEXORS` (J2 and J1 of
    the four fingers, THJ3 of the thumb), commanded at +1 rad/s while
    flexing and −1 rad/s while extending; every actuator gets Gaussian noise
    of ``noise`` rad/s. Blind to contact: a picture of the hand opening and
    closing round the object (notebook 00), not an exploration agent.

    Args:
      half_period: control steps of each flexing or extending phase.
      noise: standard deviation (rad/s) of the noise on every command.
      max_velocity: the action bound.
    """

    name = "flex-extend"

    def __init__(self, half_period: int = 45, noise: float = 0.3, max_velocity: float = 2.0):
        super().__init__(max_velocity)
        if half_period < 1 or noise < 0:
            raise ValueError(f"need half_period ≥ 1 and noise ≥ 0, got {half_period}, {noise}")
        self.half_period = half_period
        self.noise = noise
        self.flexors = np.zeros(NUM_ACTUATORS)
        self.flexors[[j for joints in _DIGIT_FLEXORS for j in joints]] = 1.0

    def act(self, observation: dict) -> np.ndarray:
        direction = 1.0 if (self.t // self.half_period) % 2 == 0 else -1.0
        return direction * self.flexors + self.rng.normal(0, self.noise, NUM_ACTUATORS)


#: Flexing actuators of each digit, in fingertip order: (J2, J1) of ff, mf,
#: rf, lf, and THJ3 (opposition flexion) of the thumb.
_DIGIT_FLEXORS = ((3, 4), (6, 7), (9, 10), (13, 14), (16,))


#: (J2, J1) actuator indices of the four fingers, in fingertip order (ff, mf, rf, lf).


# Joint index (0..23, hand order) driven by each of the 20 actuators.
_ACTUATED_JOINTS = np.array([0, 1, 2, 3, 4, 6, 7, 8, 10, 11, 12, 14, 15, 16, 17, 19, 20, 21, 22, 23])

#: The collector's default (cmtouch.collect.config.default_policy reads it): the
#: best policy measured by the exploration study (docs/informativeness.md).
DEFAULT_POLICY = "mpo"

#: Policy constructors by name. The MPO agent is named by where it lives
#: ("module:class") and imported only when built: it needs torch, and it
#: imports this module (for :class:`Policy`), so naming it here keeps the
#: import graph a tree.
_REGISTRY: dict[str, Callable[..., Policy] | str] = {
    "random": RandomPolicy,
    "scripted": ScriptedGraspPolicy,
    "mpo": "cmtouch.collect.mpo:MPOPolicy",
}


def register_policy(name: str, factory: Callable[..., Policy]) -> None:
    """Adds a policy constructor to the registry (tests, experiments)."""
    _REGISTRY[name] = factory


def policy_names() -> list[str]:
    """Names accepted by :func:`make_policy`."""
    return sorted(_REGISTRY)


def make_policy(name: str, **kwargs) -> Policy:
    """Builds a policy by name.

    Raises:
      ValueError: for an unknown name (the message lists the valid ones).
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown policy {name!r}; valid: {', '.join(sorted(_REGISTRY))}")
    factory = _REGISTRY[name]
    if isinstance(factory, str):
        module, _, attribute = factory.partition(":")
        factory = getattr(importlib.import_module(module), attribute)
    return factory(**kwargs)
