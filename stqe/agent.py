"""The one agent: actor, ensemble critic, temperature, target rule and optional calibrator.

SAC, REDQ, AQE, STQE, TQC and ACC-TQC differ only in the config this is built from
(presets.py). Update schedule, ALGORITHMS.md §1–3: G critic steps per env step, each on a fresh
minibatch and each followed by a Polyak update; then one actor and one α step on the last of
those minibatches (REDQ's placement; the actor loss is built after the critic step, as ACC and
sb3-contrib do, §4 pitfall 4). α is read once per env step, before the critic steps (§4 pitfall 5).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from stqe.calibration import CalibrationRecord, DropCalibrator, ReturnTracker, Schedule
from stqe.config import Config, resolve, total_drop
from stqe.losses import actor_loss, alpha_loss, soft_td_target, soft_value
from stqe.nn import EnsembleCritic, TanhGaussianActor
from stqe.nn.compiling import compile_critic
from stqe.replay import Batch, ReplayBuffer
from stqe.rules import DropRule, Rule, build_rule
from stqe.runtime import resolve_precision


def make_adam(params: Sequence[torch.Tensor], lr: float) -> torch.optim.Adam:
    """Adam with the fused kernel where this torch build offers it, else the foreach one."""
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(params, lr=lr, foreach=True)


class Agent:
    """Ensemble actor-critic; ``update`` runs one env step's worth of gradient steps.

    Box actions: a tanh-Gaussian actor and critics of (s, a). Discrete actions are the subclass
    ``stqe.discrete.DiscreteAgent`` (its own actor and per-action critic head, same rules)."""

    discrete = False

    def __init__(self, cfg: Config, obs_dim: int, act_dim: int, device: torch.device) -> None:
        self.cfg, self.device = cfg, device
        self.act_dim = act_dim  # action dimensions (Box) or number of actions n (Discrete)
        res = resolve(cfg, act_dim, self.discrete)
        c, t, o = cfg.critic, cfg.target, cfg.optim
        self.actor, self.critic = self._networks(obs_dim, act_dim)
        self.actor.to(device)
        self.critic.to(device)
        self.log_alpha = torch.tensor(math.log(o.init_alpha), device=device, requires_grad=True)
        self.target_entropy = res.target_entropy
        drop = total_drop(cfg, res.knob_init if cfg.calibrator.calibrate else t.drop)
        self.rule: Rule = build_rule(
            t.rule, c.ensemble_size, c.outputs, t.subset_size, drop, t.actor_reads
        )
        self.critic_opt = make_adam(self.critic.online_parameters(), o.lr)
        self.actor_opt = make_adam(list(self.actor.parameters()), o.lr)
        self.alpha_opt = make_adam([self.log_alpha], o.lr)
        self._bf16 = resolve_precision(o.precision, device) == "bf16"
        # The critic passes of the critic steps: the modules, or with ``compile`` compiled
        # wrappers of them, built at the first critic step (nn/compiling.py).
        self._online_net: Any = self.critic.online
        self._target_net: Any = self.critic.target
        self._compile_pending = o.compile
        self.generator = torch.Generator(device=device)
        self.generator.manual_seed(cfg.run.seed)
        self.grad_steps = 0
        self.calibrator: DropCalibrator | None = None
        self.tracker: ReturnTracker | None = None
        self.schedule: Schedule | None = None
        k = cfg.calibrator
        if k.calibrate:
            self.calibrator = DropCalibrator(
                res.knob_init, res.knob_max, res.knob_scale, k.calib_lr, k.calib_ema, self._set_drop
            )
            self.tracker = ReturnTracker(
                o.gamma, k.calib_include_warmup, k.calib_mc_cutoff, k.calib_soft_return
            )
            self.schedule = Schedule(k.calib_interval, k.calib_interval_unit, k.calib_start)

    def _networks(self, obs_dim: int, act_dim: int) -> tuple[Any, Any]:
        """(actor, critic) for this action space."""
        c, o = self.cfg.critic, self.cfg.optim
        actor = TanhGaussianActor(obs_dim, act_dim, list(o.actor_hidden))
        critic = EnsembleCritic(obs_dim, act_dim, c.ensemble_size, c.outputs, list(c.critic_hidden))
        return actor, critic

    # ----------------------------------------------------------------------------------- acting
    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Action in [−1, 1] (a Box) or an action index (Discrete) for one observation (or a
        batch)."""
        x = torch.as_tensor(np.asarray(obs, np.float32), device=self.device)
        single = x.dim() == 1
        x = x.unsqueeze(0) if single else x
        if deterministic:
            a = self.actor.deterministic(x)
        else:
            a = self.actor.sample(x, self.generator)[0]
        a = a.cpu().numpy()
        return a[0] if single else a

    @torch.no_grad()
    def act_with_log_prob(self, obs: np.ndarray) -> tuple[np.ndarray, float]:
        """A stochastic action for one observation (the same draw as ``act``) and its
        log π(a|s) (the density of the squashed action in [−1, 1]ᴬ; Discrete: log π(a|s))."""
        x = torch.as_tensor(np.asarray(obs, np.float32), device=self.device).unsqueeze(0)
        a, logp = self.actor.sample(x, self.generator)
        return a.cpu().numpy()[0], float(logp.reshape(-1)[0])

    def uniform_log_prob(self) -> float:
        """log-density of the warm-up's uniform action in [−1, 1]ᴬ: −A·log 2."""
        return -self.act_dim * math.log(2.0)

    def _matmuls(self) -> torch.autocast:
        """Network passes of the updates: bf16 autocast when ``precision`` is bf16 (the master
        weights and Adam's state stay fp32; callers take outputs back to fp32), else a no-op."""
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self._bf16)

    @property
    def alpha(self) -> Tensor:
        return self.log_alpha.detach().exp()

    # --------------------------------------------------------------------------------- updating
    def critic_target(self, batch: Batch, alpha: Tensor) -> Tensor:
        """y = r + γ·(1 − terminated)·(rule(Q̄(s', ã')) − α·log π(ã'|s')), shape (B, K').

        Truncated transitions bootstrap: the mask uses ``terminated`` only (§0.2)."""
        with torch.no_grad():
            with self._matmuls():
                # (B, A), (B, 1)
                next_act, next_logp = self.actor.sample(batch.next_obs, self.generator)
                members = self.rule.select_members(self.generator, self.device)
                x = torch.cat([batch.next_obs, next_act], dim=-1)
                if self._compile_pending:
                    self._compile_critic(torch.cat([batch.obs, batch.act], dim=-1), x, members)
                next_q = self._target_net(x, members)  # (E', B, K) target-network values
            backup = self.rule.target(next_q.float())  # (B, K'), sorted and dropped in fp32
            next_value = soft_value(backup, alpha, next_logp)
            return soft_td_target(batch.rew, batch.terminated, self.cfg.optim.gamma, next_value)

    def _compile_critic(self, x: Tensor, x_next: Tensor, members: Tensor | None) -> None:
        """``compile``: compile both critic passes on this step's shapes (once per agent)."""
        self._compile_pending = False
        with torch.enable_grad():
            self._online_net, self._target_net = compile_critic(
                self.critic.online, self.critic.target, x, x_next, members, self._matmuls()
            )
        self.critic_opt.zero_grad(set_to_none=True)

    def critic_step(self, batch: Batch, alpha: Tensor) -> tuple[Tensor, Tensor]:
        """One gradient step on all members, then the Polyak update; returns (loss, mean Q)."""
        y = self.critic_target(batch, alpha)
        with self._matmuls():
            q = self._online_q(batch)  # (E, B, K)
        loss = self.rule.loss(q.float(), y)  # the loss and its reductions in fp32
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_opt.step()
        self.critic.polyak_update(self.cfg.optim.tau)
        self.grad_steps += 1
        return loss.detach(), q.detach().mean()

    def _online_q(self, batch: Batch) -> Tensor:
        """Online values at the batch's actions (E, B, K), through the (compiled) network."""
        return self._online_net(torch.cat([batch.obs, batch.act], dim=-1))

    def actor_losses(self, obs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(actor loss, α loss, log π (B, 1)) with the critic frozen (no critic gradients);
        log π's mean is the negative entropy estimate."""
        self.critic.online.requires_grad_(False)
        try:
            with self._matmuls():
                act, logp = self.actor.sample(obs, self.generator)
                value = self.rule.actor_value(self.critic(obs, act).float())  # (B,)
        finally:
            self.critic.online.requires_grad_(True)
        return (
            actor_loss(self.alpha, logp, value),
            alpha_loss(self.log_alpha, logp, self.target_entropy),
            logp.detach(),
        )

    def actor_step(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """One actor and one temperature step; returns (actor loss, entropy estimate)."""
        pi_loss, temp_loss, logp = self.actor_losses(obs)
        self.actor_opt.zero_grad(set_to_none=True)
        pi_loss.backward()
        self.actor_opt.step()
        self.alpha_opt.zero_grad(set_to_none=True)
        temp_loss.backward()
        self.alpha_opt.step()
        return pi_loss.detach(), -logp.mean()

    def update(self, replay: ReplayBuffer) -> dict[str, Tensor]:
        """One env step's updates: G critic steps on G fresh minibatches, then actor and α.

        The G minibatches are drawn in one indexing call; nothing here syncs with the host."""
        o = self.cfg.optim
        idx = replay.sample_indices((o.utd, o.batch_size), self.generator)  # (G, B)
        batches = replay.gather(idx)  # each field (G, B, dim)
        alpha = self.alpha
        closs = qmean = torch.zeros((), device=self.device)
        for g in range(o.utd):
            closs, qmean = self.critic_step(Batch(*(f[g] for f in batches)), alpha)
        pi_loss, entropy = self.actor_step(batches.obs[-1])
        return {
            "critic_loss": closs,
            "actor_loss": pi_loss,
            "alpha": alpha,
            "entropy": entropy,
            "mean_q": qmean,
        }

    # ------------------------------------------------------------------------------ calibration
    def _set_drop(self, drop: int) -> None:
        if not isinstance(self.rule, DropRule):
            raise TypeError(f"{type(self.rule).__name__} has no drop count to calibrate")
        self.rule.drop = drop

    @property
    def drop(self) -> int:
        """The integer drop (K, or total dropped atoms) in use; m for min_of_subset."""
        return int(getattr(self.rule, "drop", getattr(self.rule, "m", 0)))

    @torch.no_grad()
    def q_estimate(self, obs: Tensor, act: Tensor, estimator: str = "all") -> Tensor:
        """Per-pair critic estimate (N,) from the online critics at the given actions.

        ``all``: mean of every output (§6.2 default); ``kept``: mean of the undropped ones."""
        out = []
        for s in range(0, obs.shape[0], 8192):
            q = self._q_at(obs[s : s + 8192], act[s : s + 8192])  # (E, n, K)
            if estimator == "kept" and isinstance(self.rule, DropRule):
                out.append(self.rule.kept_sorted(q).mean(dim=1))
            else:
                out.append(q.mean(dim=(0, 2)))
        return torch.cat(out)

    def _q_at(self, obs: Tensor, act: Tensor) -> Tensor:
        """Online values (E, N, K) at given (s, a) pairs."""
        return self.critic(obs, act)

    @property
    def soft_return(self) -> bool:
        """Whether the calibrator's MC returns add entropy bonuses (``calib_soft_return``)."""
        return self.tracker is not None and self.cfg.calibrator.calib_soft_return

    def entropy_bonus(self, log_prob: float) -> float:
        """−α·log π of an action taken now (α at collection time), for the soft MC return."""
        return -float(self.alpha) * log_prob

    def end_episode(self, final_obs: np.ndarray, terminated: bool, truncated: bool) -> None:
        """Close the tracker's running episode; with ``calib_tail = "bootstrap"`` a time-limit
        cut (never a true terminal) gets V̂ of its final observation as its tail (§5 pitfall 2).
        """
        if self.tracker is None:
            return
        tail = None
        if (
            self.cfg.calibrator.calib_tail == "bootstrap"
            and truncated
            and not terminated
            and self.tracker.keeps_running_episode
        ):
            tail = self.tail_value(final_obs)
        self.tracker.end_episode(tail)

    @torch.no_grad()
    def tail_value(self, obs: np.ndarray) -> float:
        """V̂(s) for the bootstrapped tail: the mean of all outputs of all target critics (no
        drop; TQC: all atoms of all nets) at one action sampled from the current policy, minus
        α·log π of that action with ``calib_soft_return`` (ALGORITHMS.md §5 pitfalls 1–2)."""
        x = torch.as_tensor(np.asarray(obs, np.float32), device=self.device).unsqueeze(0)
        act, logp = self.actor.sample(x, self.generator)
        value = float(self.critic.target_values(x, act).float().mean())
        if self.cfg.calibrator.calib_soft_return:
            value -= float(self.alpha) * float(logp.reshape(-1)[0])
        return value

    def maybe_calibrate(self, env_step: int, replay: ReplayBuffer) -> CalibrationRecord | None:
        """At an episode end: run the ACC update if it is due (§6.2 cadence), then prune."""
        if self.calibrator is None or self.tracker is None or self.schedule is None:
            return None
        if not self.schedule.due(env_step, self.grad_steps) or not self.tracker.episodes:
            return None
        k = self.cfg.calibrator
        idx_np, returns = self.tracker.pairs(replay.capacity)
        idx = torch.as_tensor(idx_np, device=self.device)
        q = self.q_estimate(replay.obs[idx], replay.act[idx], k.calib_q_estimator)
        q_mean, r_mean = float(q.mean()), float(returns.mean())
        before = self.calibrator.kappa
        nu, b_tilde = self.calibrator.update(q_mean - r_mean)
        self.schedule.mark(env_step, self.grad_steps)
        rec = CalibrationRecord(
            env_step,
            self.grad_steps,
            before,
            self.calibrator.kappa,
            self.calibrator.drop,
            q_mean,
            r_mean,
            q_mean - r_mean,
            nu,
            b_tilde,
            len(returns),
        )
        if k.calib_tail != "none":
            rec.tail_weight = float(self.tracker.tail_weights(replay.capacity).mean())
        self.tracker.prune(k.calib_window, replay.total, replay.capacity)
        return rec

    @property
    def knob(self) -> float:
        """The continuous drop knob κ (or d), NaN without a calibrator."""
        return self.calibrator.kappa if self.calibrator is not None else float("nan")

    # ------------------------------------------------------------------------------- state I/O
    def state_dict(self, with_tracker: bool = True) -> dict[str, Any]:
        """Everything the agent learned (live references: clone before the next update).

        ``with_tracker=False`` leaves out the return tracker, whose episodes point into a replay
        buffer (model files carry no buffer; checkpoints carry both)."""
        s: dict[str, Any] = {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "log_alpha": self.log_alpha.detach().cpu(),
            "critic_opt": self.critic_opt.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(),
            "generator": self.generator.get_state(),
            "grad_steps": self.grad_steps,
            "drop": self.drop,
        }
        if self.calibrator is not None and self.tracker is not None and self.schedule:
            s["calibrator"] = self.calibrator.state_dict()
            s["schedule_last"] = self.schedule.last
            if with_tracker:
                s["tracker"] = self.tracker.state_dict()
        return s

    def load_state_dict(self, s: dict[str, Any]) -> None:
        self.actor.load_state_dict(s["actor"])
        self.critic.load_state_dict(s["critic"])
        with torch.no_grad():
            self.log_alpha.copy_(s["log_alpha"].to(self.device))
        self.critic_opt.load_state_dict(s["critic_opt"])
        self.actor_opt.load_state_dict(s["actor_opt"])
        self.alpha_opt.load_state_dict(s["alpha_opt"])
        self.generator.set_state(s["generator"])
        self.grad_steps = int(s["grad_steps"])
        if hasattr(self.rule, "drop") and "calibrator" not in s:
            self._set_drop(int(s["drop"]))
        if self.calibrator is not None and "calibrator" in s:
            assert self.tracker is not None and self.schedule is not None
            self.calibrator.load_state_dict(s["calibrator"])
            self.schedule.last = s["schedule_last"]
            if "tracker" in s:
                self.tracker.load_state_dict(s["tracker"])
