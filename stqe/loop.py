"""The training loop, top to bottom (ALGORITHMS.md §2, §6.2; CleanRL's layout).

One env step of a run, in order: reset if the last episode ended → act (uniform random in the
warm-up) → env.step → guards → store the transition → counters and the MC-return tracker → at an
episode end, close its MC returns and run a due calibration (before this step's updates) → G
critic updates and one actor/α update once the buffer holds ``warmup`` transitions → log,
evaluate and keep the episode-end snapshot on their env-step multiples.

The loop knows no files, locks, signals, progress bars or status: :class:`Hooks` (given by
stqe/lifecycle.py) write the status heartbeat and the due checkpoints, and say when to stop.
One loop drives S >= 1 runs of one config: a seed group is the same loop with a batched
``update`` (stqe/multiseed.py), and seeds resumed from uneven checkpoints first catch up one by
one with their single-run update, which the group update reproduces.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Protocol

from torch import Tensor

from stqe.build import Run
from stqe.errors import StqeError
from stqe.evaluation import eval_row
from stqe.guards import checked_obs, checked_reward
from stqe.snapshot import capture, diverged

Update = Callable[[list[Run]], list[dict[str, Tensor]]]


class Hooks(Protocol):
    """What the loop leaves to its caller."""

    def stop_requested(self) -> bool: ...  # a signal arrived: stop after this env step
    def on_log(self, run: Run) -> None: ...  # a train.csv row was logged (status heartbeat)
    def on_checkpoint_due(self, run: Run) -> None: ...  # write the episode-end snapshot
    def on_step(self, run: Run) -> bool: ...  # after each env step of the lead run; False stops


def single_update(runs: list[Run]) -> list[dict[str, Tensor]]:
    """Each run's own update (Agent.update): G critic steps, then actor and α. (A plain loop,
    not a comprehension, so profilers see Agent.update called from here.)"""
    metrics = []
    for r in runs:
        metrics.append(r.agent.update(r.replay))
    return metrics


def train(runs: list[Run], end: int, update: Update, hooks: Hooks) -> None:
    """Step ``runs`` until the first is at env step ``end``, a signal arrives or a hook says
    stop."""
    while runs[0].env_step < end and not hooks.stop_requested():
        step(runs, update, hooks)
        if not hooks.on_step(runs[0]):
            break


def step(runs: list[Run], update: Update, hooks: Hooks) -> None:
    """One env step of every run (or, while seeds are not level, of each seed that lags)."""
    lead = max(r.env_step for r in runs)
    if lagging := [r for r in runs if r.env_step < lead]:
        for r in lagging:
            step([r], single_update, hooks)
        return
    # ---- ENV: reset if needed, act, step, guard, store, close an episode (+ calibration)
    due = [collect(r) for r in runs]
    # ---- ALGO LOGIC: G critic steps on fresh minibatches, then one actor and one α step
    if any(due):
        if not all(due):
            raise StqeError("the seeds of a group fell out of lock-step (replay sizes differ)")
        for r, metrics in zip(runs, update(runs), strict=True):
            take_metrics(r, metrics)
    # ---- LOG / EVALUATE / SNAPSHOT on their env-step multiples; checkpoint when due
    for r in runs:
        after_step(r, hooks)


def collect(run: Run) -> bool:
    """The env side of a step; returns whether the updates are due."""
    cfg, agent, env, env_id = run.cfg, run.agent, run.env, run.cfg.run.env
    if run.obs is None:
        obs, _ = env.reset(seed=run.reset_seed)
        run.reset_seed = None
        run.obs = checked_obs(obs, run.obs_shape, env_id, "reset observation")
    in_warmup = run.env_step < cfg.run.warmup
    bonus = 0.0  # −α·log π of the action, for calib_soft_return's MC returns
    if in_warmup:
        action = env.action_space.sample()
        if agent.soft_return:
            bonus = agent.entropy_bonus(agent.uniform_log_prob())
    elif agent.soft_return:
        action, log_prob = agent.act_with_log_prob(run.obs)
        bonus = agent.entropy_bonus(log_prob)
    else:
        action = agent.act(run.obs)
    next_obs, reward, term, trunc, _ = env.step(action)
    reward = checked_reward(reward, env_id, run.env_step + 1)
    next_obs = checked_obs(next_obs, run.obs_shape, env_id, "observation", run.env_step + 1)
    transition = run.replay.total
    run.replay.add(run.obs, action, reward, next_obs, bool(term), bool(trunc))
    run.env_step += 1
    run.meter.env_steps += 1
    run.ep_return += reward
    if agent.tracker is not None:
        agent.tracker.observe(transition, reward, in_warmup, bonus)
    run.episode_end = bool(term or trunc)
    if run.episode_end:
        run.episodes += 1
        run.last_episode_return, run.ep_return = run.ep_return, 0.0
        if agent.tracker is not None:
            agent.end_episode(next_obs, bool(term), bool(trunc))
            try:
                rec = agent.maybe_calibrate(run.env_step, run.replay)
            except FloatingPointError as exc:
                raise diverged(run, str(exc)) from None
            if rec is not None:
                run.logger.log("calibration", rec.row())
        run.obs = None
    else:
        run.obs = next_obs
    return len(run.replay) >= max(cfg.run.warmup, cfg.optim.batch_size)


def take_metrics(run: Run, metrics: dict[str, Tensor]) -> None:
    """Record one env step's update metrics as floats (a non-finite loss stops the run)."""
    run.meter.grad_steps += run.cfg.optim.utd
    check = float(metrics["critic_loss"] + metrics["actor_loss"])
    if not math.isfinite(check):
        raise diverged(run, "a non-finite critic or actor loss")
    run.metrics = {k: float(v) for k, v in metrics.items()}


def after_step(run: Run, hooks: Hooks) -> None:
    """Log, evaluate and keep the episode-end snapshot on their env-step multiples."""
    r = run.cfg.run
    if run.env_step % r.log_every == 0:
        log_train(run)
        hooks.on_log(run)
    if run.env_step % r.eval_every == 0:
        evaluate_now(run)
    if run.episode_end and run.keep_snapshots:
        run.boundary = capture(run)
        last = run.checkpoint_step or 0
        if run.env_step // r.checkpoint_every > last // r.checkpoint_every:
            hooks.on_checkpoint_due(run)


def log_train(run: Run) -> None:
    """One train.csv row: counters, the last update's metrics and the throughput."""
    rates = run.meter.take()
    row: dict[str, Any] = {
        "env_step": run.env_step,
        "grad_step": run.agent.grad_steps,
        "drop": run.agent.drop,
        "knob": run.agent.knob,
        "train_return": run.last_episode_return,
        **rates,
    }
    if run.metrics is not None:
        row.update(run.metrics)
    run.logger.log("train", row)


def evaluate_now(run: Run) -> dict[str, Any]:
    """Deterministic evaluation plus the bias probe; one eval.csv row."""
    row = {"env_step": run.env_step, **eval_row(run.agent, run.eval_env, run.cfg.run, run.probe)}
    row["wall_time"] = run.meter.elapsed()
    run.evals += 1
    run.logger.log("eval", row)
    return row
