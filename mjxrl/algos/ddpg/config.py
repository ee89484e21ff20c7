"""DDPG hyperparameters (one frozen dataclass; ``--set ddpg.<field>=...`` on the CLI)."""

from __future__ import annotations

import dataclasses
from typing import Literal


@dataclasses.dataclass(frozen=True)
class DDPGConfig:
    """Deep deterministic policy gradient (Lillicrap et al. 2016) with a device replay buffer.

    Networks as Lillicrap et al. and Luck et al.: actor and critic 400-300 ReLU, the actor's
    output squashed by tanh into [-1, 1], the action entering the critic with the
    observation. Each iteration every env takes ``unroll_length`` steps into the replay
    buffer, then ``grad_steps`` critic/actor steps run on minibatches drawn uniformly from it
    (0: one per env step collected). Before ``warmup_steps`` transitions are stored, actions
    are uniform random and nothing is trained.

    Exploration: Ornstein-Uhlenbeck noise dx = theta (0 - x) dt + sigma dW per action
    dimension, stepped exactly (x' = x e^(-theta dt) + sigma sqrt((1 - e^(-2 theta dt)) /
    (2 theta)) N(0, 1)), reset to 0 at each episode start; Luck et al. use sigma 0.5,
    theta 0.15 (the experiment sets them); the default is Lillicrap et al.'s 0.2. ``"gaussian"``:
    independent N(0, sigma^2) per step. ``"trajopt"``: Luck et al.'s Alg. 1 (no noise): the
    actor's ``horizon``-step plan through the learned dynamics, improved by
    ``lbfgs_iterations`` L-BFGS steps on ``objective`` (``"q"``: f_Q; ``"r+q"``: f_r+Q, with a
    reward model r(s) (MLP ``critic_hidden``) regressed on the stored rewards of the reached
    states; ``"final_q"``), first action executed (:mod:`mjxrl.algos.latent.trajopt`).

    Critic: ``"q"`` (Eq. 7) or ``"v"``, a value function learned through the dynamics model
    (Eqs. 9-10: V(z') regressed on r(z') + gamma V'(Psi(z', pi'(z'))) at each stored
    transition's reached state z' and reward; actor loss -V(Psi(z, pi(z))); assumes a
    state-dependent reward, as the paper). A dynamics model (MLP ``dynamics_hidden``, Eq. 5,
    its own Adam at ``dynamics_learning_rate``) is learned on the replayed minibatches whenever
    the critic is ``"v"`` or exploration is ``"trajopt"``. ``dynamics_substate``: the size of
    the newest frame's part of a stacked observation (20 for 3 stacked 20-d latents): the
    model predicts it and the stack rotates (Eq. 4); 0 predicts the whole next observation.
    With a stacked latent, turn ``normalize_observations`` off (the rotation moves raw
    sub-states).

    Demonstrations: ``demo_episodes`` > 0 puts that many successful demonstrations into the
    replay buffer before the first collect (Luck et al.'s insertion runs start with 5 of
    their 19 positive demonstrations), from ``demos_file`` (a file of ``mjxrl demos collect``)
    or else the env's scripted expert (collected once and cached). Their actions are replayed
    in the run's own env from each demonstration's start, so the stored observations are the
    learner's (e.g. the latent of a frozen encoder), up to the episode's end.
    """

    actor_hidden: tuple[int, ...] = (400, 300)
    critic_hidden: tuple[int, ...] = (400, 300)
    activation: str = "relu"
    actor_learning_rate: float = 1e-4
    critic_learning_rate: float = 1e-3
    discounting: float = 0.99
    tau: float = 0.005  # target networks: polyak rate per gradient step
    batch_size: int = 256
    unroll_length: int = 1
    grad_steps: int = 0
    buffer_size: int = 1_000_000
    warmup_steps: int = 10_000
    exploration: Literal["ou", "gaussian", "trajopt"] = "ou"
    noise_sigma: float = 0.2
    ou_theta: float = 0.15
    ou_dt: float = 1e-2
    reward_scaling: float = 1.0
    normalize_observations: bool = True
    obs_key: str = "state"
    max_grad_norm: float = 0.0  # 0: no clipping
    critic: Literal["q", "v"] = "q"
    dynamics_hidden: tuple[int, ...] = (400, 400)
    dynamics_learning_rate: float = 1e-3
    dynamics_substate: int = 0
    horizon: int = 10
    objective: Literal["q", "r+q", "final_q"] = "q"
    lbfgs_iterations: int = 20
    lbfgs_linesearch_steps: int = 8  # evaluations per line search at most (benchmarks/notes/ddpg_throughput.md)
    # envs planned together (one vmap); 0: all of them. Under vmap the line search's loops run
    # to the slowest env's end, and on a CPU planning one env at a time is faster
    # (benchmarks/notes/ddpg_throughput.md)
    plan_batch: int = 0
    # the plan's H steps as straight-line code rather than a loop (a loop step costs a host round trip
    # on a GPU; longer compiles), see mjxrl.algos.latent.trajopt
    plan_unroll: bool = False
    demo_episodes: int = 0
    demos_file: str = ""

    @property
    def uses_dynamics(self) -> bool:
        """Whether a dynamics model is learned (a V critic or trajectory optimisation needs one)."""
        return self.critic == "v" or self.exploration == "trajopt"

    @property
    def uses_reward_model(self) -> bool:
        """Whether a reward model is learned (the f_r+Q planning objective needs one)."""
        return self.exploration == "trajopt" and self.objective == "r+q"

    def validate(self) -> None:
        """Raise ``ValueError`` on a value that cannot work."""
        if self.exploration not in ("ou", "gaussian", "trajopt"):
            raise ValueError(f"unknown exploration {self.exploration!r}; valid: ou, gaussian, trajopt")
        if self.critic not in ("q", "v"):
            raise ValueError(f"unknown critic {self.critic!r}; valid: q, v")
        if self.objective not in ("q", "r+q", "final_q"):
            raise ValueError(f"unknown objective {self.objective!r}; valid: q, r+q, final_q")
        for name in ("actor_learning_rate", "critic_learning_rate", "ou_dt", "dynamics_learning_rate"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.tau <= 1 or not 0 <= self.discounting <= 1:
            raise ValueError(f"tau must be in (0, 1] and discounting in [0, 1], got {self.tau}, {self.discounting}")
        for name in ("batch_size", "unroll_length", "buffer_size", "horizon", "lbfgs_iterations",
                     "lbfgs_linesearch_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("grad_steps", "warmup_steps", "noise_sigma", "ou_theta", "max_grad_norm", "dynamics_substate",
                     "plan_batch", "demo_episodes"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
