"""Deep Deterministic Policy Gradient (Lillicrap et al. 2016; paper §5.1, eq. 10–11).

One update, in the paper's words and symbols:

* critic, eq. (10): y = r + γ·(1 − terminated)·Q'(s', μ'(s')), and minimise
  L = mean (y − Q(s, a))² over a minibatch drawn uniformly from the replay buffer;
* actor, eq. (11): follow ∇θμ J ≈ mean ∇a Q(s, a)|a=μ(s) · ∇θμ μ(s), i.e. minimise
  −mean Q(s, μ(s));
* targets: θ' ← τθ + (1 − τ)θ' for both networks.

The defaults are the paper's Table 1. The additions are documented knobs:

* ``hidden`` sizes, which the paper does not give;
* ``reward_scale``: rewards reach −150 a step, so Q would reach −10⁴; the critic
  learns (r + offset) × 0.01 and ``value`` reports it back in those reward units;
* ``reward_offset``: the paper's reward is negative almost everywhere (−100 a step
  while the intruder is out of view, still about −30 while it is seen but far), so
  ending the episode early — losing the intruder on purpose — beats tracking it
  badly, and plain DDPG learns exactly that (measured here: tracked fraction
  0.86 → 0.12 after 60 k steps). A constant added to every step's reward while
  learning (an "alive bonus", as in MuJoCo's locomotion tasks) makes a lost step
  worth about 0 and a tracked one positive, so termination is what it should be: a
  loss. Every reported reward and metric stays the paper's;
* ``base_controller``: with ``"pid"`` the actor learns a *residual* on top of the
  PID baseline — the command flown is clip(PID(s) + μ(s)) — as in residual policy
  learning (Silver et al. 2018; Johannink et al. 2019). The actor's last layer
  starts near zero, so a fresh policy flies like the PID and DDPG only has to learn
  where to do better (measured here: plain DDPG's deterministic policy tracked
  4–6 % of steps after 30 k transitions; a PID-cloned actor 9–12 %). The critic
  values the residual actually applied. ``"none"`` is the paper's plain DDPG;
* ``critic_warmup_updates``: the first updates train the critic only, so the actor
  does not follow the gradient of a critic that has not learned anything yet;
* ``residual_penalty``: with a base controller the actor minimises
  −Q(s, μ(s)) / mean|Q| + λ·mean ‖μ(s)‖², the form of TD3+BC (Fujimoto & Gu 2021)
  with the PID as the behaviour to stay near: the residual grows only where the
  critic is sure it pays. The Q term is normalised so λ does not depend on the
  reward's scale. Without a base the loss is the paper's −mean Q(s, μ(s));
* ``temporal_smoothness`` and ``spatial_smoothness``: the actor also minimises
  λT·mean ‖μ(s) − μ(s')‖ over the minibatch's transitions and λS·mean ‖μ(s) − μ(s̃)‖,
  s̃ the state moved by Gaussian noise of ``smoothness_sigma`` in the networks' input
  units (CAPS, Mysore et al. 2021, made for quadrotor attitude policies). A residual
  whose forward command jumps from one step to the next makes the velocity loop
  pitch the chaser, and so the camera, back and forth; the box jumps, and the PID's
  climb loop under it chatters (measured here on the shipped policy of 2026-12-13:
  the residual's forward share moved 3× as much a step as the PID's, and it lost the
  intruder in 5 of 10 endurance runs where the PID lost none; the same residual
  averaged over about 3 steps kept all of them).
"""

from __future__ import annotations

import copy
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, Field
from torch import nn

from trainer_client.networks import Actor, Critic


class DDPGConfig(BaseModel):
    """DDPG's hyper-parameters; defaults from the paper's Table 1 where it gives them."""

    gamma: float = Field(0.99, gt=0, le=1, description="discount factor γ")
    batch_size: int = Field(128, ge=1, description="minibatch size B")
    actor_lr: float = Field(
        1e-3,
        gt=0,
        description="actor learning rate ηπ; the shipped recipe (policies/recipe.json) "
        "uses 1e-4: with 1e-3 and no residual penalty the residual left the PID within "
        "6 k updates here (tracked 99.9 % → 10.5 % on 'straight')",
    )
    critic_lr: float = Field(1e-3, gt=0, description="critic learning rate ηQ")
    buffer_size: int = Field(100_000, ge=1, description="replay buffer size N")
    tau: float = Field(1e-3, gt=0, le=1, description="target update parameter τ")
    hidden: list[int] = Field([256, 256], min_length=1, description="hidden layer sizes")
    reward_scale: float = Field(0.01, gt=0, description="critic learns r × this")
    ou_theta: float = Field(0.15, ge=0)
    ou_sigma: float = Field(
        0.1,
        ge=0,
        description="OU σ at the start of training; measured here, the PID still tracks "
        "85–90 % of steps under σ = 0.1 but under 25 % under σ = 0.2",
    )
    ou_sigma_final: float = Field(0.03, ge=0, description="σ after noise_decay_steps")
    noise_decay_steps: int = Field(100_000, ge=1, description="env steps of the σ decay")
    warmup_steps: int = Field(2_000, ge=0, description="env steps before the first update")
    updates_per_step: float = Field(1.0, gt=0, description="updates per env transition")
    reward_offset: float = Field(100.0, description="added to each step's reward to learn")
    base_controller: Literal["none", "pid"] = Field("pid", description="μ(s) is added to it")
    critic_warmup_updates: int = Field(10_000, ge=0, description="first updates: critic only")
    residual_penalty: float = Field(
        0.4, ge=0, description="weight of mean ‖μ(s)‖² in the actor loss (with a base)"
    )
    temporal_smoothness: float = Field(
        0.0, ge=0, description="λT: weight of mean ‖μ(s) − μ(s')‖ in the actor loss (CAPS)"
    )
    spatial_smoothness: float = Field(
        0.0, ge=0, description="λS: weight of mean ‖μ(s) − μ(s̃)‖ in the actor loss (CAPS)"
    )
    smoothness_sigma: float = Field(
        0.02, gt=0, description="sd of s̃ − s in the networks' input units (StateScaler)"
    )
    grad_clip: float = Field(10.0, gt=0, description="max gradient norm of each network")


class DDPG:
    """Actor, critic, their targets and optimisers; ``act`` and ``update``."""

    def __init__(self, config: DDPGConfig, history: int, device: str = "cpu") -> None:
        self.config = config
        self.device = torch.device(device)
        self.actor = Actor(history, config.hidden).to(self.device)
        self.critic = Critic(history, config.hidden).to(self.device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        fused = self.device.type in ("cpu", "cuda")
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), config.actor_lr, fused=fused)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), config.critic_lr, fused=fused)
        self.updates = 0

    @torch.no_grad()
    def act(self, states: np.ndarray) -> np.ndarray:
        """μ(s) for a batch of states, as numpy, without noise."""
        s = torch.as_tensor(states, dtype=torch.float32, device=self.device)
        return self.actor(s).cpu().numpy()

    @torch.no_grad()
    def value(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Q(s, a) in reward units (the critic's scale undone)."""
        s = torch.as_tensor(states, dtype=torch.float32, device=self.device)
        a = torch.as_tensor(actions, dtype=torch.float32, device=self.device)
        return self.critic(s, a).cpu().numpy() / self.config.reward_scale

    def update(self, batch: tuple[np.ndarray, ...], actor: bool = True) -> dict[str, float]:
        """One gradient step of critic then (unless ``actor`` is false) actor, then targets."""
        cfg = self.config
        s, a, r, s2, terminated = (
            torch.as_tensor(x, dtype=torch.float32, device=self.device) for x in batch
        )
        with torch.no_grad():
            reward = cfg.reward_scale * (r + cfg.reward_offset)
            y = reward + cfg.gamma * (1.0 - terminated) * self.critic_target(
                s2, self.actor_target(s2)
            )
        q = self.critic(s, a)
        critic_loss = nn.functional.mse_loss(q, y)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.grad_clip)
        self.critic_opt.step()
        if not actor:
            self._soft_update(self.critic_target, self.critic)
            self.updates += 1
            return {"critic_loss": critic_loss.item() / cfg.reward_scale**2}

        mu = self.actor(s)
        # The actor's loss flows back through the critic to μ only: the critic's own
        # weight gradients would be thrown away by its next zero_grad, so they are not
        # computed (the same updates, bit for bit, in fewer matrix products).
        self.critic.requires_grad_(False)
        try:
            q = self.critic(s, mu)
            if cfg.base_controller == "none":
                actor_loss = -q.mean()
            else:
                actor_loss = -q.mean() / q.abs().mean().detach().clamp_min(1e-6)
                actor_loss = actor_loss + cfg.residual_penalty * mu.pow(2).sum(dim=1).mean()
            actor_loss = actor_loss + self._smoothness_loss(s, s2, mu)
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
        finally:
            self.critic.requires_grad_(True)
        nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.grad_clip)
        self.actor_opt.step()

        self._soft_update(self.actor_target, self.actor)
        self._soft_update(self.critic_target, self.critic)
        self.updates += 1
        return {
            "critic_loss": critic_loss.item() / cfg.reward_scale**2,
            "actor_loss": actor_loss.item(),
        }

    def _smoothness_loss(self, s: torch.Tensor, s2: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
        """CAPS's two terms; zero, and nothing computed, at their default weights."""
        cfg = self.config
        loss = torch.zeros((), device=mu.device)
        if cfg.temporal_smoothness > 0:
            loss = loss + cfg.temporal_smoothness * _distance(mu, self.actor(s2))
        if cfg.spatial_smoothness > 0:
            scale = self.actor.scaler.scale.reshape(s.shape[1:])
            nearby = s + cfg.smoothness_sigma * scale * torch.randn_like(s)
            loss = loss + cfg.spatial_smoothness * _distance(mu, self.actor(nearby))
        return loss

    @torch.no_grad()
    def _soft_update(self, target: nn.Module, source: nn.Module) -> None:
        """θ' ← θ' + τ (θ − θ'), every tensor of the network in one call."""
        torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), self.config.tau)

    def state_dict(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.updates = int(state["updates"])


def _distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean Euclidean distance of paired rows; the small floor keeps the gradient of
    ‖·‖ finite where two actions are equal."""
    return (a - b).pow(2).sum(dim=1).add(1e-12).sqrt().mean()
