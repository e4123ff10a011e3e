"""The agent for a Discrete(n) action space: SAC-discrete with the ensemble family's rules.

Christodoulou 2019 (arXiv:1910.07207), with the target rule of ALGORITHMS.md §1–3/§6 applied per
action. The critic gives Q(s, ·) for all n actions (nn/discrete.py), so every expectation over
the policy is exact instead of sampled:

- target: y = r + γ(1 − terminated)·V(s'), V(s') = Σ_a π(a|s')[rule(Q̄(s', a)) − α log π(a|s')],
  where the rule (min of a random member subset for SAC/REDQ, mean of the lowest E·H − K for
  AQE/STQE) reduces over the target members for each action separately, the subset drawn once
  per minibatch as in the Box case;
- critic loss: each member's Q(s, a) at the stored action regresses to y (the same loss);
- actor: minimise E_s Σ_a π(a|s)(α log π(a|s) − Q_read(s, a)), Q_read the rule's actor read
  (mean of members, or min over members for SAC) of the online critics, held constant;
- α: minimise −log α·(Σ_a π(a|s) log π(a|s) + H̄) with H̄ = target_entropy_scale·log n by
  default (config.py: 0.7, the ratio of Ni et al. 2022's SAC-discrete on CartPole and
  LunarLander; Christodoulou's 0.98 and CleanRL's 0.89 are so close to the uniform policy's
  entropy log n that α grows without bound on CartPole, docs/discrete.md).

The ACC calibrator is unchanged: Monte-Carlo returns of the stored episodes against the critics
at the taken actions. With ``calib_soft_return`` the entropy bonus of a taken action is
−α·log π(a|s) of the categorical policy (uniform warm-up actions: α·log n); the bootstrapped tail
(``calib_tail``) is the exact V̂(s_T) = Σ_a π(a|s_T)(Q̄(s_T, a) − α log π(a|s_T)), Q̄ the mean of
all target critics, without the −α log π term when the return is plain. TQC and ACC-TQC are
refused (checks.py ``check_discrete``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from stqe.agent import Agent
from stqe.losses import alpha_loss, soft_td_target, soft_value
from stqe.nn.discrete import CategoricalActor, DiscreteEnsembleCritic, at_actions, per_action
from stqe.replay import Batch


class DiscreteAgent(Agent):
    """Agent whose actions are indices 0..n−1 (stored as one float column in the replay)."""

    discrete = True
    critic: DiscreteEnsembleCritic
    actor: CategoricalActor

    def _networks(self, obs_dim: int, n_actions: int) -> tuple[Any, Any]:
        c, o = self.cfg.critic, self.cfg.optim
        actor = CategoricalActor(obs_dim, n_actions, list(o.actor_hidden))
        critic = DiscreteEnsembleCritic(
            obs_dim, n_actions, c.ensemble_size, c.outputs, list(c.critic_hidden)
        )
        return actor, critic

    def critic_target(self, batch: Batch, alpha: Tensor) -> Tensor:
        """y = r + γ·(1 − terminated)·Σ_a π(a|s')(rule(Q̄(s', a)) − α·log π(a|s')), (B, 1)."""
        with torch.no_grad():
            with self._matmuls():
                probs, logp = self.actor.probs(batch.next_obs)  # (B, n) each, fp32
                members = self.rule.select_members(self.generator, self.device)
                if self._compile_pending:
                    self._compile_critic(batch.obs, batch.next_obs, members)
                next_q = self.critic.split(self._target_net(batch.next_obs, members))
            backup = per_action(self.rule.target, next_q.float())  # (B, n, 1)
            soft = (probs * soft_value(backup.squeeze(-1), alpha, logp)).sum(dim=-1, keepdim=True)
            return soft_td_target(batch.rew, batch.terminated, self.cfg.optim.gamma, soft)

    def _online_q(self, batch: Batch) -> Tensor:
        return at_actions(self.critic.split(self._online_net(batch.obs)), batch.act)

    def actor_losses(self, obs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(actor loss, α loss, Σ_a π log π (B, 1)): exact expectations over the n actions;
        the critic values are constants (no graph through the critic)."""
        with self._matmuls():
            with torch.no_grad():
                q = self.critic.all_actions(obs).float()  # (E, B, n, K)
            probs, logp = self.actor.probs(obs)  # (B, n) each
        q_read = per_action(self.rule.actor_value, q)  # (B, n)
        pi_loss = (probs * (self.alpha * logp - q_read)).sum(dim=-1).mean()
        neg_entropy = (probs * logp).sum(dim=-1, keepdim=True).detach()  # (B, 1)
        return pi_loss, alpha_loss(self.log_alpha, neg_entropy, self.target_entropy), neg_entropy

    def uniform_log_prob(self) -> float:
        """log-probability of a warm-up action drawn uniformly from the n actions: −log n."""
        return -math.log(self.act_dim)

    @torch.no_grad()
    def tail_value(self, obs: np.ndarray) -> float:
        """V̂(s) = Σ_a π(a|s)·(Q̄(s, a) − α·log π(a|s)) with Q̄ the mean of all target critics
        (no drop), exact over the n actions; the entropy term only with ``calib_soft_return``."""
        x = torch.as_tensor(np.asarray(obs, np.float32), device=self.device).unsqueeze(0)
        probs, logp = self.actor.probs(x)  # (1, n) each
        q = self.critic.split(self.critic.target(x)).float().mean(dim=(0, 3))  # (1, n)
        if self.cfg.calibrator.calib_soft_return:
            q = q - self.alpha * logp
        return float((probs * q).sum())

    def _q_at(self, obs: Tensor, act: Tensor) -> Tensor:
        return at_actions(self.critic.all_actions(obs), act)
