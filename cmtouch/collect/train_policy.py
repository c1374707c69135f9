"""Trains the blind MPO exploration agent on the contact reward.

``python -m cmtouch.collect.train_policy [--steps N] [--out policies] [--run-dir runs/mpo] [--seed S]``

One process, one environment: per environment step the agent samples an
action from its Gaussian, the transition enters an n-step replay buffer, and
every ``--update-every`` steps the learner does one MPO update. Each episode
draws a prop at random (the paper: "at the beginning of each episode, an
object is chosen randomly"). The run checkpoints (learner, replay, random
states, learning curve) to ``--run-dir`` every ``--checkpoint-every``
episodes; rerunning the same command resumes from there. At the end it writes

* ``<out>/mpo_<dataset>.pt`` — the actor's weights (loaded by the "mpo" policy);
* ``<out>/mpo_<dataset>.json`` — how they were produced (command, seed,
  steps, wall time, final return);
* ``<out>/mpo_<dataset>_curve.csv`` and ``.png`` — episode return vs env steps.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from cmtouch.collect.mpo import (
    OBS_DIM,
    MPOConfig,
    MPOLearner,
    NStepAccumulator,
    ReplayBuffer,
    encode_observation,
    save_actor,
)
from cmtouch.collect.policies import blind_observation
from cmtouch.files import atomic_write_bytes
from cmtouch.seeding import derive_rng
from cmtouch.sim.env import EnvConfig, TouchEnv
from cmtouch.sim.hand import NUM_ACTUATORS

#: The object placement the agent trains under: wider than the collector's
#: default (EnvConfig), so the policy has seen more than it collects on, and
#: pinned here so that retraining reproduces the committed weights bit for bit
#: whatever the collection default becomes.
TRAINING_PLACEMENT = {"position_jitter": 0.008, "height_jitter": 0.004}

CURVE_FIELDS = ("episode", "env_steps", "return", "mean_contacts", "object_id", "wall_s", "q", "temperature", "policy_std")



def write_curve(rows: list[dict], csv_path: Path, png_path: Path | None = None) -> None:
    """Writes the learning curve as CSV (and a PNG of return vs env steps)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CURVE_FIELDS)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_bytes(csv_path, buf.getvalue().encode())
    if png_path is None or not rows:
        return
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    steps = np.array([r["env_steps"] for r in rows], float)
    ret = np.array([r["return"] for r in rows], float)
    k = max(1, min(20, len(ret) // 5))
    smooth = np.convolve(ret, np.ones(k) / k, mode="valid")
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(steps, ret, ".", ms=2, alpha=0.35, label="episode")
    ax.plot(steps[k - 1:], smooth, lw=1.8, label=f"mean of {k}")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode return (fingertip-contact steps)")
    ax.set_title("MPO, blind agent, props", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    atomic_write_bytes(png_path, buf.getvalue())


def _rng_state_tensor(rng: np.random.Generator) -> dict:
    state = rng.bit_generator.state
    return {"state": str(state["state"]["state"]), "inc": str(state["state"]["inc"]),
            "has_uint32": int(state["has_uint32"]), "uinteger": int(state["uinteger"])}


def _restore_rng(rng: np.random.Generator, saved: dict) -> None:
    state = rng.bit_generator.state
    state["state"] = {"state": int(saved["state"]), "inc": int(saved["inc"])}
    state["has_uint32"], state["uinteger"] = int(saved["has_uint32"]), int(saved["uinteger"])
    rng.bit_generator.state = state


def save_checkpoint(path: Path, learner: MPOLearner, replay: ReplayBuffer, rng: np.random.Generator,
                    episode: int, env_steps: int, wall: float, rows: list[dict],
                    batch_rng: np.random.Generator | None = None) -> None:
    """Atomically writes everything a resumed run needs."""
    rs = replay.state_dict()
    payload = {
        "learner": learner.state_dict(),
        "replay": {k: (torch.from_numpy(v) if isinstance(v, np.ndarray) else v) for k, v in rs.items()},
        "rng": _rng_state_tensor(rng),
        "batch_rng": _rng_state_tensor(batch_rng) if batch_rng is not None else None, "episode": episode, "env_steps": env_steps, "wall": wall,
        "curve": json.dumps(rows),
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(path, buf.getvalue())


@dataclass
class _Run:
    """What a training run checkpoints: the learner, its replay and random streams, and its progress.

    Attributes:
      learner: the MPO learner.
      replay: the n-step replay buffer.
      rng: the action noise.
      batch_rng: the replay sampling.
      episode: episodes done.
      env_steps: environment steps done.
      wall_before: wall time of the sessions before this one (seconds).
      rows: the learning curve, one ``CURVE_FIELDS`` row per episode.
    """

    learner: MPOLearner
    replay: ReplayBuffer
    rng: np.random.Generator
    batch_rng: np.random.Generator
    episode: int = 0
    env_steps: int = 0
    wall_before: float = 0.0
    rows: list[dict] = field(default_factory=list)

    def save(self, path: Path, wall: float) -> None:
        """Checkpoints the run (``save_checkpoint``); ``wall`` is the run's total wall time so far."""
        save_checkpoint(path, self.learner, self.replay, self.rng, self.episode, self.env_steps, wall, self.rows,
                        self.batch_rng)


def _restore(run: _Run, ckpt: Path, seed: int, log) -> None:
    """Loads the checkpoint ``ckpt`` (written by ``save_checkpoint``) into ``run``."""
    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    run.learner.load_state_dict(state["learner"])
    run.replay.load_state_dict({k: (v.numpy() if isinstance(v, torch.Tensor) else v) for k, v in state["replay"].items()})
    _restore_rng(run.rng, state["rng"])
    run.episode, run.env_steps, run.wall_before = int(state["episode"]), int(state["env_steps"]), float(state["wall"])
    run.rows = json.loads(state["curve"])
    if state.get("batch_rng") is not None:
        _restore_rng(run.batch_rng, state["batch_rng"])
    else:  # checkpoints of older runs: a fresh stream per resume point
        run.batch_rng = derive_rng(seed + 7, run.episode, form="flat")
    log(f"resumed from {ckpt}: episode {run.episode}, {run.env_steps} env steps")


def _run_episode(env: TouchEnv, run: _Run, config: MPOConfig, episode_seed: int, update_every: int, warmup: int,
                 stats: dict[str, float]) -> tuple[float, dict[str, float]]:
    """Plays one episode with the stochastic policy, filling the replay and updating the learner on the way.

    Returns:
      (the episode's return, the learner's statistics of its last update, or ``stats`` if none ran).
    """
    ts = env.reset_to(episode_seed)
    nstep = NStepAccumulator(config.n_step, config.gamma)
    obs = encode_observation(blind_observation(ts.observation))
    ret = 0.0  # reward = fingertips in contact, so the return is the contact count
    while not ts.last():
        act = run.learner.act(obs, run.rng, stochastic=True)
        ts = env.step(act)
        next_obs = encode_observation(blind_observation(ts.observation))
        unstable = bool(ts.observation["unstable"])
        # A diverged simulation ends with no bootstrap and no reward credit.
        reward = 0.0 if unstable else float(ts.reward)
        nstep.push(obs, act.astype(np.float32), reward, next_obs, terminal=unstable, last=ts.last(), out=run.replay)
        obs = next_obs
        ret += reward
        run.env_steps += 1
        if run.env_steps >= warmup and run.env_steps % update_every == 0:
            stats = run.learner.update(run.replay.sample(config.batch_size, run.batch_rng))
    return ret, stats


def train(steps: int, seed: int, dataset: str, run_dir: Path, out_dir: Path, *, update_every: int = 2,
          warmup: int = 2000, replay_size: int = 100_000, checkpoint_every: int = 25,
          config: MPOConfig = MPOConfig(), episode_steps: int = 200, command: str = "",
          log=print) -> dict:
    """Trains (or resumes) the agent and writes its weights, curve and provenance.

    Args:
      steps: environment steps in total.
      seed: seed of the networks, the environment's episodes and the action noise.
      dataset: ``"props"`` or ``"ycb"``.
      run_dir: checkpoint folder (resumed from if it holds one).
      out_dir: where the final weights, JSON and curve go.
      update_every: environment steps per learner update.
      warmup: environment steps before the first update.
      replay_size: replay capacity (transitions).
      checkpoint_every: episodes between checkpoints.
      config: MPO hyper-parameters.
      episode_steps: steps per episode.
      command: the command line, recorded in the JSON.
      log: progress printer.

    Returns:
      The provenance dict written to JSON.
    """
    torch.set_num_threads(1)
    env = TouchEnv(EnvConfig(dataset=dataset, episode_steps=episode_steps, render=False, on_instability="flag",
                             **TRAINING_PLACEMENT), seed)
    run = _Run(MPOLearner(OBS_DIM, NUM_ACTUATORS, config, seed=seed), ReplayBuffer(replay_size, OBS_DIM, NUM_ACTUATORS),
               np.random.default_rng(seed), np.random.default_rng(seed + 7))
    ckpt = run_dir / "checkpoint.pt"
    if ckpt.is_file():
        _restore(run, ckpt, seed, log)
    start, cpu_start = time.perf_counter(), time.process_time()
    stats: dict[str, float] = {"q": float("nan"), "temperature": float("nan"), "policy_std": float("nan")}
    while run.env_steps < steps:
        ret, stats = _run_episode(env, run, config, seed * 1_000_003 + run.episode, update_every, warmup, stats)
        run.episode += 1
        wall = run.wall_before + time.perf_counter() - start
        run.rows.append({"episode": run.episode, "env_steps": run.env_steps, "return": ret,
                         "mean_contacts": round(ret / max(1, env.step_count), 4),
                         "object_id": env.episode.object_id if env.episode else -1,
                         "wall_s": round(wall, 1), "q": round(stats["q"], 3),
                         "temperature": round(stats["temperature"], 4), "policy_std": round(stats["policy_std"], 4)})
        if run.episode % 10 == 0:
            recent = np.mean([r["return"] for r in run.rows[-10:]])
            log(f"episode {run.episode} steps {run.env_steps} return(10) {recent:.1f} q {stats['q']:.2f} "
                f"eta {stats['temperature']:.3f} std {stats['policy_std']:.3f} wall {wall:.0f}s")
        if run.episode % checkpoint_every == 0:
            run.save(ckpt, wall)
    wall = run.wall_before + time.perf_counter() - start
    cpu_this_session = time.process_time() - cpu_start
    run.save(ckpt, wall)
    meta = _provenance(run, command=command, seed=seed, dataset=dataset, wall=wall, cpu_this_session=cpu_this_session,
                       episode_steps=episode_steps, update_every=update_every, warmup=warmup,
                       replay_size=replay_size, config=config)
    _write_outputs(run, out_dir, f"mpo_{dataset}", meta)
    return meta


def _provenance(run: _Run, *, command: str, seed: int, dataset: str, wall: float, cpu_this_session: float,
                episode_steps: int, update_every: int, warmup: int, replay_size: int, config: MPOConfig) -> dict:
    """How the weights were produced: the JSON beside them (and the ``meta`` inside the actor file)."""
    last = [r["return"] for r in run.rows[-20:]]
    first = [r["return"] for r in run.rows[:20]]
    return {
        "command": command, "seed": seed, "dataset": dataset, "env_steps": run.env_steps, "episodes": run.episode,
        "learner_updates": run.learner.steps, "wall_time_s": round(wall, 1),
        "cpu_time_s_last_session": round(cpu_this_session, 1), "resumed": bool(run.wall_before > 0),
        "final_return_mean20": round(float(np.mean(last)), 2) if last else float("nan"),
        "initial_return_mean20": round(float(np.mean(first)), 2) if first else float("nan"),
        "episode_steps": episode_steps, "update_every": update_every, "warmup": warmup,
        "replay_size": replay_size, "config": json.dumps({k: (list(v) if isinstance(v, tuple) else v) for k, v in
                                                          vars(config).items()}),
        "torch": str(torch.__version__), "python": platform.python_version(),
    }


def _write_outputs(run: _Run, out_dir: Path, stem: str, meta: dict) -> None:
    """Writes ``<stem>.pt`` (the actor), ``<stem>_curve.csv`` / ``.png`` and ``<stem>.json`` to ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    save_actor(run.learner, out_dir / f"{stem}.pt", meta)
    write_curve(run.rows, out_dir / f"{stem}_curve.csv", out_dir / f"{stem}_curve.png")
    atomic_write_bytes(out_dir / f"{stem}.json", (json.dumps(meta, indent=2) + "\n").encode())


def main(argv: list[str] | None = None) -> int:
    """CLI entry point (see the module docstring)."""
    p = argparse.ArgumentParser(description="Train the blind MPO exploration agent (contact reward).")
    p.add_argument("--steps", type=int, default=50_000, help="environment steps (default 50000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dataset", choices=("props", "ycb"), default="props")
    p.add_argument("--out", type=Path, default=Path("policies"), help="final weights/curve folder")
    p.add_argument("--run-dir", type=Path, default=Path("runs/mpo"), help="checkpoint folder (resumes)")
    p.add_argument("--update-every", type=int, default=2)
    p.add_argument("--warmup", type=int, default=2000)
    p.add_argument("--replay-size", type=int, default=100_000)
    p.add_argument("--checkpoint-every", type=int, default=25, help="episodes between checkpoints")
    p.add_argument("--episode-steps", type=int, default=200)
    args = p.parse_args(argv)
    if args.steps < 1 or args.update_every < 1 or args.warmup < 0:
        p.error("--steps and --update-every must be ≥ 1, --warmup ≥ 0")
    command = "python -m cmtouch.collect.train_policy " + " ".join(sys.argv[1:] if argv is None else argv)
    meta = train(args.steps, args.seed, args.dataset, args.run_dir, args.out, update_every=args.update_every,
                 warmup=args.warmup, replay_size=args.replay_size, checkpoint_every=args.checkpoint_every,
                 episode_steps=args.episode_steps, command=command.strip())
    print(json.dumps(meta, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
