"""Many frozen-feature MLP fits trained at once: stacked weights, ``baddbmm``, one Adam.

Many small fits (feature sets × shots × seeds) leave a CPU mostly idle on
per-step overhead; stacking alike fits into one ``bmm`` under one Adam does
the same arithmetic per model in fewer, larger calls. Adam is elementwise and
the summed loss gives each model its own gradient, so a member's update
depends on nothing but its own data; each member keeps its own init,
minibatch stream, validation checks and early stopping, so it ends with the
weights :func:`cmtouch.evaluate.fit_loop.fit` gives it alone, within float tolerance (tested).
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import torch
from torch import nn

from cmtouch.evaluate.fit_loop import FitJob, FitRecipe, Standardize, batches, fit, predict_logits


def fit_many(jobs: list[FitJob], recipe: FitRecipe, group: int) -> None:
    """Runs every job (``job.used`` and the job's model set as ``fit`` would), ``group`` alike at a time.

    Jobs are alike when their models have the same layer shapes and their
    minibatches the same size; a group of one is ``fit`` itself. Every model is
    a ``Standardize`` followed by an ``nn.Sequential`` of linears with ReLU between.
    """
    by_shape: dict[tuple, list[FitJob]] = {}
    for job in jobs:
        n = int(job.x.shape[0])
        eff = n if recipe.batch_size is None or recipe.batch_size >= n else recipe.batch_size
        shapes = tuple(tuple(p.shape) for p in job.model.parameters())
        by_shape.setdefault((eff, shapes), []).append(job)
    for alike in by_shape.values():
        alike.sort(key=lambda j: j.steps)  # members that stop together leave the group together
        n_groups = -(-len(alike) // group)
        for chunk in np.array_split(np.arange(len(alike)), n_groups):
            members = [alike[i] for i in chunk]
            if len(members) == 1:
                fit(members[0], recipe)
            else:
                fit_group(members, recipe)


def fit_group(jobs: list[FitJob], recipe: FitRecipe) -> None:
    """``fit`` of each job, all trained at once.

    Each member draws its minibatches from its own generator exactly as
    ``fit``; its validation losses are computed on its own module, as ``fit``
    does; when it reaches its step count or its patience, its weights (or its
    best state) are written back to its module and it leaves the stack, its
    Adam state carried over for the others.
    """
    stack = _Stack(jobs, recipe)
    step = 0
    while stack.active:
        step += 1
        stack.train_step()
        stack.drop(stack.finished(step))


@dataclasses.dataclass
class _Track:
    """A group member's early-stopping record, as ``fit`` keeps it."""

    best_step: int
    best_loss: float = float("inf")
    best_state: dict[str, torch.Tensor] | None = None
    bad: int = 0


def _mlp_layers(model: nn.Module) -> tuple[Standardize, list[nn.Linear]]:
    """The standardisation and the linear layers of a frozen-feature model (ReLU between the linears)."""
    assert isinstance(model, nn.Sequential)
    norm, mlp = model[0], model[1]
    assert isinstance(norm, Standardize) and isinstance(mlp, nn.Sequential)
    return norm, [m for m in mlp if isinstance(m, nn.Linear)]


class _Stack:
    """The members still training: their padded standardised data, stacked weights, Adam and records."""

    def __init__(self, jobs: list[FitJob], recipe: FitRecipe) -> None:
        self.jobs, self.recipe = jobs, recipe
        self.loss_fn = nn.CrossEntropyLoss()
        self.dev = jobs[0].x.device
        self.layers = [_mlp_layers(j.model) for j in jobs]
        n_max = max(int(j.x.shape[0]) for j in jobs)
        self.xpad = torch.zeros(len(jobs), n_max, jobs[0].x.shape[1], device=self.dev)
        self.ypad = torch.zeros(len(jobs), n_max, dtype=torch.long, device=self.dev)
        with torch.no_grad():
            for m, (j, (norm, _)) in enumerate(zip(jobs, self.layers)):
                self.xpad[m, : j.x.shape[0]] = norm(j.x)  # elementwise: equal to standardising each gathered minibatch
                self.ypad[m, : j.y.shape[0]] = j.y
        self.params: list[torch.Tensor] = []
        for li in range(len(self.layers[0][1])):
            self.params.append(nn.Parameter(torch.stack([lin[li].weight.detach() for _, lin in self.layers])))
            self.params.append(nn.Parameter(torch.stack([lin[li].bias.detach() for _, lin in self.layers]).unsqueeze(1)))
        self.opt = torch.optim.Adam(self.params, lr=recipe.lr)
        self.batches = [batches(int(j.x.shape[0]), recipe.batch_size, j.steps, j.gen) for j in jobs]
        self.full = [torch.arange(int(j.x.shape[0]), device=self.dev) for j in jobs]
        self.track = [_Track(best_step=j.steps) for j in jobs]
        self.active = list(range(len(jobs)))

    def train_step(self) -> None:
        """One Adam step of every active member on its own next minibatch."""
        jobs, active = self.jobs, self.active
        idx = [next(self.batches[m]) for m in active]
        if all(i is None for i in idx) and len({int(jobs[m].x.shape[0]) for m in active}) == 1:
            xb, yb = self.xpad[:, : jobs[active[0]].x.shape[0]], self.ypad[:, : jobs[active[0]].x.shape[0]]
        else:
            rows = torch.stack([self.full[m] if i is None else i for m, i in zip(active, idx)])
            pick = torch.arange(len(active), device=self.dev).unsqueeze(1)
            xb, yb = self.xpad[pick, rows], self.ypad[pick, rows]
        self.opt.zero_grad(set_to_none=True)
        h = xb
        params = self.params
        for li in range(0, len(params), 2):
            h = torch.baddbmm(params[li + 1], h, params[li].transpose(1, 2))
            if li + 2 < len(params):
                h = torch.relu(h)
        per_model = nn.functional.cross_entropy(h.flatten(0, 1), yb.flatten(), reduction="none").view(yb.shape)
        per_model.mean(dim=1).sum().backward()
        self.opt.step()

    def finished(self, step: int) -> list[int]:
        """Validation checks after ``step``; the stack positions of the members that stop (their models written)."""
        done = []
        for pos, m in enumerate(self.active):
            job, t = self.jobs[m], self.track[m]
            stop = step == job.steps
            if job.val is not None and (step % self.recipe.eval_every == 0 or step == job.steps):
                _write_back(self.layers[m][1], self.params, pos)
                vloss = float(self.loss_fn(predict_logits(job.model, job.val[0], self.recipe.eval_batch), job.val[1]))
                if vloss < t.best_loss - 1e-6:
                    t.best_loss, t.best_step, t.bad = vloss, step, 0
                    t.best_state = copy.deepcopy(job.model.state_dict())
                else:
                    t.bad += 1
                    stop = stop or t.bad >= self.recipe.patience
            if stop:
                done.append(pos)
                if job.val is not None and t.best_state is not None:
                    job.model.load_state_dict(t.best_state)
                    job.used = t.best_step
                else:
                    _write_back(self.layers[m][1], self.params, pos)
                    job.used = job.steps
        return done

    def drop(self, done: list[int]) -> None:
        """Removes the stopped positions from the stack, carrying the others' Adam state."""
        if not done:
            return
        keep = [pos for pos in range(len(self.active)) if pos not in done]
        self.active = [self.active[pos] for pos in keep]
        if self.active:
            sel = torch.as_tensor(keep, device=self.dev)
            self.params, self.opt = _select(self.params, self.opt, sel, self.recipe.lr)
            self.xpad, self.ypad = self.xpad[sel], self.ypad[sel]


@torch.no_grad()
def _write_back(linears: list[nn.Linear], params: list[torch.Tensor], pos: int) -> None:
    """Copies stack member ``pos``'s weights into its own module's linear layers."""
    for li, lin in enumerate(linears):
        lin.weight.copy_(params[2 * li][pos])
        lin.bias.copy_(params[2 * li + 1][pos, 0])


def _select(params: list[torch.Tensor], opt: torch.optim.Adam, sel: torch.Tensor,
            lr: float) -> tuple[list[torch.Tensor], torch.optim.Adam]:
    """The stack's members ``sel`` as new parameters under a new Adam that carries their moments and step."""
    kept: list[torch.Tensor] = [nn.Parameter(p.detach()[sel].clone()) for p in params]
    new = torch.optim.Adam(kept, lr=lr)
    for old_p, p in zip(params, kept):
        new.state[p] = {k: (v[sel].clone() if k in ("exp_avg", "exp_avg_sq") else v.clone())
                        for k, v in opt.state[old_p].items()}
    return kept, new
