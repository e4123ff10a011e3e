"""Several seeds in one process: S agents trained in lock-step with batched updates (issue 8).

A ``SeedGroup`` takes S agents built from one config that differ only in ``seed``. Every weight
tensor of the S agents becomes a slice of one stacked tensor with a leading seed axis — and so
do their Adam moments and their target critics — so one update of the group is one batched
matmul per layer over S·E critic members (S actors), one fused Adam step and one Polyak lerp,
while each agent still owns its parameters (as views) and its optimiser state (as views). The
trainers of the seeds therefore keep working as single runs: each acts, evaluates, calibrates,
logs and writes checkpoints and model files of the single-run format into its own run
directory, so ``stqe train --resume`` of one seed's directory continues it alone. The
calibrator's MC-return options (``calib_soft_return``'s log π at acting, ``calib_tail``'s value
of the final state) run in each trainer's env step on its own agent, whose weights are views of
the group's, so they work in a group as in a single run.

Same arithmetic per seed as a single run (ALGORITHMS.md §1–6): each seed draws its minibatch
indices, policy noise and member subsets from its own generator in the single run's order, its
target uses its own rule (its own calibrated drop), its loss is its own loss, and the group's
loss is the sum over seeds (Adam is elementwise, so one Adam over the stack is S Adams). The
first updates of a seed equal its single run's within float rounding (tests/test_multiseed.py);
the actor's layers run as one batched matmul over seeds instead of ``addmm``, which may round
differently in the last bit, so trajectories agree statistically, not bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from stqe.agent import Agent, make_adam
from stqe.errors import StqeError
from stqe.losses import actor_loss, alpha_loss, soft_td_target, soft_value
from stqe.nn.actor import gaussian_head, tanh_gaussian_sample
from stqe.nn.ensemble import ensemble_mlp
from stqe.nn.mixed import affine
from stqe.replay import Batch, ReplayBuffer

_ADAM_STATE = ("exp_avg", "exp_avg_sq")
_COMPILE = (
    "compile is not supported with several seeds in one process yet; drop --compile "
    "or train the seeds one by one"
)


def _first_difference(a: dict[str, Any], b: dict[str, Any]) -> tuple[str, Any, Any]:
    """The first field (flat name) in which config dicts ``a`` and ``b`` differ."""
    for key in a:
        va, vb = a[key], b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            for k in va:
                if va[k] != vb.get(k):
                    return k, va[k], vb.get(k)
        elif va != vb:
            return key, va, vb
    return "config", a, b


def _config_without_seed(agent: Agent) -> dict[str, Any]:
    d = agent.cfg.to_dict()
    d["run"] = {k: v for k, v in d["run"].items() if k not in ("seed", "label")}
    return d


def _stack(params: Sequence[Tensor]) -> Tensor:
    """One tensor (S, *shape) holding ``params``; each param's data becomes its slice."""
    stacked = torch.stack([p.detach() for p in params])
    for s, p in enumerate(params):
        p.data = stacked[s]
    return stacked


class _Stacked:
    """Corresponding parameters of S agents stacked into group parameters, with one Adam over
    the group whose moment tensors the agents' own optimisers hold as views."""

    def __init__(
        self,
        per_agent: list[list[Tensor]],
        optimisers: list[torch.optim.Optimizer],
        lr: float,
    ) -> None:
        self.params: list[Tensor] = [
            nn.Parameter(_stack(ps)) for ps in zip(*per_agent, strict=True)
        ]
        self.opt = make_adam(self.params, lr)
        for j, group_param in enumerate(self.params):
            members = [ps[j] for ps in per_agent]
            states = [opt.state.get(p, {}) for opt, p in zip(optimisers, members, strict=True)]
            if all(states):
                steps = {float(st["step"]) for st in states}
                if len(steps) != 1:
                    raise StqeError(
                        f"the seeds' optimisers are at different steps ({sorted(steps)}); a seed "
                        "group needs runs at the same point: resume them one at a time"
                    )
                step = states[0]["step"].detach().clone()
                moments = {k: torch.stack([st[k] for st in states]) for k in _ADAM_STATE}
            elif not any(states):
                dtype = torch.float32
                step = torch.zeros((), dtype=dtype, device=group_param.device)
                moments = {k: torch.zeros_like(group_param.detach()) for k in _ADAM_STATE}
            else:
                raise StqeError("some seeds have optimiser state and some do not")
            self.opt.state[group_param] = {"step": step, **moments}
            for s, (opt, p) in enumerate(zip(optimisers, members, strict=True)):
                opt.state[p] = {"step": step, **{k: v[s] for k, v in moments.items()}}

    def step(self) -> None:
        self.opt.step()

    def zero_grad(self) -> None:
        self.opt.zero_grad(set_to_none=True)


_DISCRETE = (
    "several seeds in one process (--seeds) support Box action spaces only; train the seeds of "
    "a Discrete env one by one, or in parallel with `stqe sweep`"
)


def check_group(agents: list[Agent], names: Sequence[str] | None = None) -> None:
    """The agents can form a group: one config but the seed, no ``compile``; a difference
    names the field and the runs (``names``: the run directories)."""
    if not agents:
        raise StqeError("a seed group needs at least one agent")
    a0 = agents[0]
    names = list(names) if names is not None else [f"run {i}" for i in range(len(agents))]
    base = _config_without_seed(a0)
    for name, a in zip(names[1:], agents[1:], strict=True):
        mine = _config_without_seed(a)
        if mine != base:
            key, ours, theirs = _first_difference(mine, base)
            raise StqeError(
                f"the runs of a seed group must share one config but the seed: {name} has "
                f"{key}={ours!r}, {names[0]} has {key}={theirs!r}"
            )
    if a0.discrete:
        raise StqeError(_DISCRETE)
    if a0.cfg.optim.compile:
        raise StqeError(_COMPILE)


class SeedGroup:
    """The batched update of S agents of one config (see the module docstring)."""

    def __init__(self, agents: list[Agent]) -> None:
        check_group(agents)
        a0 = agents[0]
        self.agents, self.cfg, self.device = agents, a0.cfg, a0.device
        self.S, self.E = len(agents), a0.cfg.critic.ensemble_size
        lr = a0.cfg.optim.lr
        self.critic = _Stacked(
            [a.critic.online_parameters() for a in agents], [a.critic_opt for a in agents], lr
        )
        targets = [list(a.critic.target.parameters()) for a in agents]
        self.target = [_stack(ps) for ps in zip(*targets, strict=True)]
        self.actor = _Stacked(
            [list(a.actor.parameters()) for a in agents], [a.actor_opt for a in agents], lr
        )
        self.log_alpha = _Stacked(
            [[a.log_alpha] for a in agents], [a.alpha_opt for a in agents], lr
        )
        self._matmuls: Callable[[], Any] = a0._matmuls

    # ----------------------------------------------------------------------------- networks
    def _critic(self, params: list[Tensor], x: Tensor, members: list[Tensor | None]) -> Tensor:
        """(S, B, in) -> (S, E', B, K) for stacked (S, E, …) critic weights [W1, b1, …]."""
        S, E = self.S, self.E
        flat = [p.reshape(S * E, *p.shape[2:]) for p in params]
        m = E
        if members[0] is not None:
            rows = torch.cat([s * E + mem for s, mem in enumerate(members) if mem is not None])
            flat = [p.index_select(0, rows) for p in flat]
            m = len(members[0])
        xin = x.unsqueeze(1).expand(S, m, *x.shape[1:]).reshape(S * m, *x.shape[1:])
        out = ensemble_mlp(xin, list(zip(flat[0::2], flat[1::2], strict=True)))
        return out.view(S, m, *out.shape[1:])

    def _actor_sample(self, obs: Tensor, params: list[Tensor]) -> tuple[Tensor, Tensor]:
        """Each seed's reparameterized action and log π for (S, B, obs), with each seed's
        noise drawn from its own generator (a single run's draw)."""
        h = obs
        layers = list(zip(params[0::2], params[1::2], strict=True))
        n = len(layers)
        for i, (w, b) in enumerate(layers):  # nn.Linear layout: w (S, out, in), b (S, out)
            # fp32 thin layers under bf16, as the single run's actor (nn/mixed.py)

            def layer(x: Tensor, w: Tensor = w, b: Tensor = b) -> Tensor:
                return torch.baddbmm(b.unsqueeze(1), x, w.mT)

            h = affine(i, n, layer, h)
            if i < n - 1:
                h = h.relu()
        mu, log_std = gaussian_head(h)
        noise = torch.stack(
            [
                torch.randn(mu.shape[1:], generator=a.generator, device=mu.device, dtype=mu.dtype)
                for a in self.agents
            ]
        )
        return tanh_gaussian_sample(mu, log_std, noise)

    # ----------------------------------------------------------------------------- updates
    def update(self, replays: list[ReplayBuffer]) -> list[dict[str, Tensor]]:
        """One env step's updates of every seed (Agent.update, batched); metrics per seed."""
        o = self.cfg.optim
        parts = [
            r.gather(r.sample_indices((o.utd, o.batch_size), a.generator))
            for a, r in zip(self.agents, replays, strict=True)
        ]
        batches = Batch(*(torch.stack(f) for f in zip(*parts, strict=True)))  # (S, G, B, dim)
        alpha = self.log_alpha.params[0].detach().exp()  # (S,)
        closs: list[Tensor] = []
        qmean: list[Tensor] = []
        for g in range(o.utd):
            closs, qmean = self._critic_step(Batch(*(f[:, g] for f in batches)), alpha)
        pi_loss, entropy = self._actor_step(batches.obs[:, -1], alpha)
        return [
            {
                "critic_loss": closs[s],
                "actor_loss": pi_loss[s],
                "alpha": alpha[s],
                "entropy": entropy[s],
                "mean_q": qmean[s],
            }
            for s in range(self.S)
        ]

    def _critic_step(self, batch: Batch, alpha: Tensor) -> tuple[list[Tensor], list[Tensor]]:
        gamma = self.cfg.optim.gamma
        with torch.no_grad():
            with self._matmuls():
                next_act, next_logp = self._actor_sample(batch.next_obs, self.actor.params)
                members = [a.rule.select_members(a.generator, self.device) for a in self.agents]
                x = torch.cat([batch.next_obs, next_act], dim=-1)
                next_q = self._critic(self.target, x, members)  # (S, E', B, K)
            ys = []
            for s, a in enumerate(self.agents):
                backup = a.rule.target(next_q[s].float())
                next_value = soft_value(backup, alpha[s], next_logp[s])
                ys.append(soft_td_target(batch.rew[s], batch.terminated[s], gamma, next_value))
        with self._matmuls():
            q = self._critic(self.critic.params, torch.cat([batch.obs, batch.act], -1), [None])
        losses = [a.rule.loss(q[s].float(), ys[s]) for s, a in enumerate(self.agents)]
        self.critic.zero_grad()
        torch.stack(losses).sum().backward()
        self.critic.step()
        with torch.no_grad():
            torch._foreach_lerp_(self.target, self.critic.params, self.cfg.optim.tau)
        for a in self.agents:
            a.grad_steps += 1
        qd = q.detach()
        return [v.detach() for v in losses], [qd[s].mean() for s in range(self.S)]

    def _actor_step(self, obs: Tensor, alpha: Tensor) -> tuple[list[Tensor], list[Tensor]]:
        for p in self.critic.params:
            p.requires_grad_(False)
        try:
            with self._matmuls():
                act, logp = self._actor_sample(obs, self.actor.params)
                q = self._critic(self.critic.params, torch.cat([obs, act], -1), [None]).float()
        finally:
            for p in self.critic.params:
                p.requires_grad_(True)
        log_alpha = self.log_alpha.params[0]
        actor_losses, alpha_losses = [], []
        for s, a in enumerate(self.agents):
            value = a.rule.actor_value(q[s])
            actor_losses.append(actor_loss(alpha[s], logp[s], value))
            alpha_losses.append(alpha_loss(log_alpha[s], logp[s], a.target_entropy))
        self.actor.zero_grad()
        torch.stack(actor_losses).sum().backward()
        self.actor.step()
        self.log_alpha.zero_grad()
        torch.stack(alpha_losses).sum().backward()
        self.log_alpha.step()
        entropy = [-logp[s].detach().mean() for s in range(self.S)]
        return [v.detach() for v in actor_losses], entropy


class GroupUpdate:
    """The update of a seed group for :func:`stqe.loop.train` (a ``loop.Update``): the
    ``SeedGroup`` forms at the first call, when the agents' tensors become slices of the
    group's."""

    def __init__(self) -> None:
        self.group: SeedGroup | None = None

    def __call__(self, runs: list[Any]) -> list[dict[str, Tensor]]:
        if self.group is None:
            self.group = SeedGroup([r.agent for r in runs])
        return self.group.update([r.replay for r in runs])


class SeedGroupTrainer:
    """Trainers of one config and S seeds stepped in lock-step by the one loop
    (stqe/loop.py) with the group's batched update; each trainer keeps its own env, buffer,
    logs and run directory.

    Resumed runs may stand at different env steps: a checkpoint holds an episode end, and with
    episodes of different lengths the seeds' last episode ends differ. Until they are level,
    the loop advances only the seeds that lag, each with its own single-run update (which a
    group update reproduces), then the group forms and steps them together; so a group resumed
    from any set of checkpoints continues as the uninterrupted runs would."""

    def __init__(self, trainers: list[Any]) -> None:
        check_group([t.agent for t in trainers], [f"'{t.run_dir}'" for t in trainers])
        self.trainers = trainers
        self.update = GroupUpdate()

    @property
    def group(self) -> SeedGroup | None:
        return self.update.group

    @property
    def env_step(self) -> int:
        """The env step of the seed furthest behind."""
        return int(min(t.env_step for t in self.trainers))

    def step(self) -> None:
        """One env step of every seed, the updates in one batched pass (or, while the seeds
        are not level, one single-run step of each seed that lags)."""
        from stqe.lifecycle import FileHooks
        from stqe.loop import step

        step(
            [t.run for t in self.trainers], self.update, FileHooks([t.files for t in self.trainers])
        )

    def run_until(self, end: int, progress_bar: bool = False) -> None:
        """Train every seed to env step ``end`` (Trainer.run_until for the group)."""
        from stqe.lifecycle import run_loop

        for t in self.trainers:
            t.warn_new_phase()
        run_loop([t.files for t in self.trainers], end, self.update, progress_bar)

    def close(self) -> None:
        for t in self.trainers:
            t.close()


def seed_group(
    algo: str,
    env: str,
    seeds: list[int],
    run_dir: Callable[[str, int], Path],
    overrides: dict[str, Any],
) -> SeedGroupTrainer:
    """A group of fresh trainers, one per seed, in ``run_dir(default_name, seed)``
    (default name ``ALGO_ENV_sSEED``); trainers already built are closed if one fails."""
    from stqe.config import check_buffer_memory
    from stqe.envs import spaces_of
    from stqe.presets import make_config
    from stqe.rundir import run_name
    from stqe.runtime import resolve_device
    from stqe.trainer import Trainer

    # refuse what check_group would refuse before any run directory is made
    cfgs = [make_config(algo, env, **overrides, seed=seed) for seed in seeds]
    spaces = spaces_of(env)
    if spaces.discrete:
        raise StqeError(_DISCRETE)
    if cfgs and cfgs[0].optim.compile:
        raise StqeError(_COMPILE)
    if cfgs:  # the replay buffers of every seed at once, not one seed's
        device = resolve_device(cfgs[0].run.device).type
        check_buffer_memory(cfgs[0], spaces.obs_dim, spaces.act_width, device, copies=len(cfgs))
    trainers: list[Trainer] = []
    try:
        for seed, cfg in zip(seeds, cfgs, strict=True):
            name = run_name(algo, cfg.run.env, seed)
            trainers.append(Trainer(cfg, run_dir=run_dir(name, seed), check_length=True))
        return SeedGroupTrainer(trainers)
    except BaseException:
        for t in trainers:
            t.close()
        raise


def train_seeds(
    algo: str,
    seeds: Sequence[int] | str,
    env: str = "Pendulum-v1",
    out: str | Path = "runs",
    progress_bar: bool = False,
    **overrides: Any,
) -> list[Path]:
    """Train ``algo`` on ``env`` for every seed in one process (``stqe train --seeds``).

    One run directory per seed, ``out/ALGO_ENV_sSEED``, with the files of a single run; returns
    them (``stqe.load(path)`` gives each model). ``seeds``: a list or a string like ``"0-4"``.
    """
    from stqe.experiments.spec import parse_seeds
    from stqe.presets import canonical

    if "seed" in overrides:
        raise StqeError("give seeds=..., not seed=, to train_seeds")
    chosen = parse_seeds(list(seeds) if not isinstance(seeds, str) else seeds)
    group = seed_group(canonical(algo), env, chosen, lambda name, _: Path(out) / name, overrides)
    try:
        group.run_until(group.trainers[0].cfg.run.steps, progress_bar)
        for t in group.trainers:
            t.finish()
    finally:
        group.close()
    return [Path(t.run_dir) for t in group.trainers]
