"""Adversarial active exploration for inverse-dynamics learning (Hong et al., CoRL 2019)
and its baselines, as one jittable training program per (method, seed).

Methods (``ExplorationConfig.method``), all feeding the same inverse dynamics model
(:mod:`mjxrl.algos.inverse_dynamics`) with the same sample budget and model-update
schedule:

* ``ours``: a PPO agent (clipped objective) rewarded by the model's loss on its own
  transitions, computed with the current model and stabilised as ``r := -|r - delta|``
  (``stabilise``; the raw loss scale, never normalised before the transform).
* ``random``: uniform actions in [-1, 1].
* ``demo``: expert demonstrations instead of collection: each round draws
  ``num_envs`` episodes uniformly from the training demonstrations (1000 by default; the
  paper draws 200 episodes per iteration from 1000).
* ``curiosity``: PPO rewarded by the error of a forward model on features phi (Pathak et
  al. 2017's ICM: phi is trained by an inverse head, the forward model on stopped
  features; phi is not shared with the agent).
* ``noise``: adaptive parameter-space noise (Plappert et al. 2018) on a policy network
  that is never trained (no extrinsic reward): each episode perturbs its weights with
  N(0, sigma^2), and sigma adapts after every round so that the perturbed policy's actions
  stay ``noise_target`` (RMS) from the unperturbed one's.

Schedule (Algorithm 1 with episodes collected in parallel): a *round* runs ``num_envs``
episodes of ``horizon`` steps side by side. The agent is updated once per round from
that round's transitions (the paper's T_P = 2050 = 41 envs x 50 steps, its Z_P, which is
then discarded); the model is updated at the end of the round with
``model_batches_per_episode`` batches for each episode the round finished (the paper:
25 batches after every episode), from its buffer Z_I of all collected episodes. Rewards
for the agent are computed with the model as it is before that round's model update.
For HandReach, ``ours``, ``curiosity`` and ``noise`` start from ``warmup_samples``
(default 30K there, 0 elsewhere) of random actions, which count towards the budget.

Choices where the paper is silent (config fields): beta = 1 (with it, FetchReach's L_I
drops below delta = 1.5 early, where -|L - delta| = L - delta is just a shifted reward:
the transform binds only while losses exceed delta; ``benchmarks/NOTES.md``); PPO after Schulman et al.
2017's MuJoCo settings (policy 64x64 tanh, 10 epochs, gamma 0.99, lambda 0.95) with
Table 1's batch 2050 / minibatch 50 / lr 1e-3; the agent sees the model's state x
(``obs["observation"]``), not the goal; the same model-update schedule for every method
(Table 1 lists 500 batches per update for Curiosity and Noise without their period).

Evaluation (:mod:`mjxrl.evaluation`): every ``eval_every`` collected samples, the model
follows held-out expert episodes from their exact starts; success rate.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Literal

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mjxrl import buffers, core, evaluation, nets
from mjxrl.algos import inverse_dynamics as idm
from mjxrl.algos import ppo

METHODS = ("ours", "random", "demo", "curiosity", "noise")
STATE_KEY = "observation"


def default_ppo() -> ppo.PPOConfig:
    """Table 1's agent: batch 2050 (41 sequences of 50), minibatch 50, lr 1e-3."""
    return ppo.PPOConfig(
        unroll_length=50, batch_size=1, num_minibatches=41, num_updates_per_batch=10, learning_rate=1e-3,
        entropy_cost=0.0, discounting=0.99, gae_lambda=0.95, clipping_epsilon=0.2, policy_hidden=(64, 64),
        value_hidden=(64, 64), activation="tanh", policy_obs_key=STATE_KEY, value_obs_key=STATE_KEY,
    )


@dataclasses.dataclass(frozen=True)
class ExplorationConfig:
    """One method's data collection and model training (module docstring)."""

    method: Literal["ours", "random", "demo", "curiosity", "noise"] = "ours"
    num_envs: int = 41
    horizon: int = 50
    total_samples: int = 100_000  # Table 1: 200 iterations x 10 episodes x 50 steps
    eval_every: int = 10_000
    model_batches_per_episode: int = 25
    buffer_episodes: int = 0  # Z_I capacity; 0: every episode of the run
    stabilise: bool = True
    delta: float = 1.5
    warmup_samples: int = -1  # random-action samples first for ours/curiosity/noise; -1: 30K on HandReach, else 0
    noise_init: float = 0.1
    noise_target: float = 0.2
    noise_adapt: float = 1.01
    noise_hidden: tuple[int, ...] = (64, 64)
    icm_features: int = 64
    icm_hidden: tuple[int, ...] = (64,)
    icm_inverse_weight: float = 0.8  # Pathak et al.: (1 - beta) L_inverse + beta L_forward, beta = 0.2
    icm_batches: int = 50
    model_actions: int = -1  # action dims the model predicts; -1: 3 on blocked-gripper Fetch tasks, else all
    model: idm.InverseDynamicsConfig = idm.InverseDynamicsConfig()
    agent: ppo.PPOConfig = dataclasses.field(default_factory=default_ppo)

    @property
    def round_samples(self) -> int:
        """Transitions collected per round."""
        return self.num_envs * self.horizon

    @property
    def rounds_per_eval(self) -> int:
        """Rounds between evaluations (``eval_every`` rounded to whole rounds, >= 1)."""
        return max(1, round(self.eval_every / self.round_samples))

    @property
    def num_evals(self) -> int:
        """Evaluations after the first (at 0 samples)."""
        return max(1, math.ceil(self.total_samples / (self.round_samples * self.rounds_per_eval)))

    def warmup(self, env_id: str) -> int:
        """Random-action samples before a learned collector takes over."""
        if self.warmup_samples >= 0:
            return self.warmup_samples
        return 30_000 if env_id == "HandReach" else 0

    def model_action_size(self, env_id: str, action_size: int) -> int:
        """Action dims the model predicts: the paper's model "infers the gripper's action
        in 3-dimensional space" on the arm tasks; the gripper command a[3] has no effect
        where the gripper is blocked (Reach, Push, Slide), so it is left out there (it
        would only add irreducible noise to L_I and to the agent's reward). PickAndPlace
        needs the grasp: all 4."""
        if self.model_actions > 0:
            return min(self.model_actions, action_size)
        return 3 if env_id in ("FetchReach", "FetchPush", "FetchSlide") else action_size

    def validate(self) -> None:
        """Raise ``ValueError`` on values that cannot work."""
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; valid: {', '.join(METHODS)}")
        for name in ("num_envs", "horizon", "total_samples", "eval_every", "model_batches_per_episode"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.method in ("ours", "curiosity"):
            a = self.agent
            if a.unroll_length != self.horizon or a.num_sequences != self.num_envs:
                raise ValueError(
                    f"the agent's batch must be one round: unroll_length ({a.unroll_length}) = horizon ({self.horizon}) "
                    f"and batch_size x num_minibatches ({a.num_sequences}) = num_envs ({self.num_envs})")
        self.model.validate()


# -- collectors' learner state -------------------------------------------------------------


@struct.dataclass
class NoiseState:
    """Parameter-space noise: the (never trained) policy and the adaptive scale."""

    params: Any
    sigma: jax.Array


@struct.dataclass
class ICMState:
    """Curiosity's feature, inverse and forward networks and their optimiser."""

    params: Any
    opt_state: optax.OptState


@struct.dataclass
class ExplorationState:
    """Everything one seed's run needs to continue."""

    model: idm.InverseDynamicsState
    buffer: buffers.EpisodeBuffer
    agent: ppo.PPOState | None
    noise: NoiseState | None
    icm: ICMState | None
    key: jax.Array
    samples: jax.Array  # transitions collected (fed to the model) so far
    rounds: jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """The static side of a run: env, config, demonstrations (train/eval) as arrays."""

    env: core.Env
    env_id: str
    config: ExplorationConfig
    state_size: int
    action_size: int  # the env's
    model_action_size: int  # what the model predicts (the leading action dims)
    train_states: jax.Array | None  # (N, T + 1, dx) demo states (method demo)
    train_actions: jax.Array | None
    eval_starts: core.EpisodeStart
    eval_states: jax.Array  # (M, T + 1, dx)


def make_problem(env: core.Env, env_id: str, config: ExplorationConfig, train_demos, eval_demos) -> Problem:
    """Bundle an env, a config and demonstrations (``mjxrl.demos.Demos``) for :func:`init`/:func:`run`."""
    config.validate()
    if env.episode_length != config.horizon:
        raise ValueError(f"{env_id} episodes last {env.episode_length} steps, config.horizon is {config.horizon}")
    if config.method == "demo" and (train_demos is None or len(train_demos) == 0):
        raise ValueError("method 'demo' needs training demonstrations")
    state_size = int(eval_demos.obs[STATE_KEY].shape[-1])
    starts = core.EpisodeStart(**{k: jnp.asarray(v) for k, v in eval_demos.start.items()})
    train_states = jnp.asarray(train_demos.obs[STATE_KEY]) if train_demos is not None else None
    train_actions = jnp.asarray(train_demos.actions) if train_demos is not None else None
    return Problem(env, env_id, config, state_size, env.action_size,
                   config.model_action_size(env_id, env.action_size), train_states, train_actions,
                   starts, jnp.asarray(eval_demos.obs[STATE_KEY]))


# -- curiosity (ICM) ----------------------------------------------------------------------


def _icm_nets(cfg: ExplorationConfig, action_size: int):
    phi = nets.MLP(cfg.icm_hidden, cfg.icm_features, "tanh")
    inverse = nets.MLP(cfg.icm_hidden, action_size, "tanh")
    forward = nets.MLP(cfg.icm_hidden, cfg.icm_features, "tanh")
    return phi, inverse, forward


def _icm_init(key, cfg: ExplorationConfig, state_size: int, action_size: int) -> ICMState:
    phi, inverse, forward = _icm_nets(cfg, action_size)
    k1, k2, k3 = jax.random.split(key, 3)
    f = jnp.zeros(cfg.icm_features)
    params = {"phi": phi.init(k1, jnp.zeros(state_size)), "inverse": inverse.init(k2, jnp.concatenate([f, f])),
              "forward": forward.init(k3, jnp.concatenate([f, jnp.zeros(action_size)]))}
    return ICMState(params=params, opt_state=optax.adam(1e-3).init(params))


def _icm_losses(params, cfg: ExplorationConfig, action_size: int, x, a, x_next):
    """Per-transition (forward error = curiosity reward, inverse loss)."""
    phi, inverse, forward = _icm_nets(cfg, action_size)
    f, f_next = phi.apply(params["phi"], x), phi.apply(params["phi"], x_next)
    a_hat = inverse.apply(params["inverse"], jnp.concatenate([f, f_next], -1))
    f_pred = forward.apply(params["forward"], jnp.concatenate([jax.lax.stop_gradient(f), a], -1))
    fwd = 0.5 * jnp.sum((f_pred - jax.lax.stop_gradient(f_next)) ** 2, -1)
    inv = jnp.sum((a_hat - a) ** 2, -1)
    return fwd, inv


def _icm_update(icm: ICMState, cfg: ExplorationConfig, action_size: int, x, a, x_next, key) -> ICMState:
    n = x.shape[0]
    opt = optax.adam(1e-3)

    def loss(params, idx):
        fwd, inv = _icm_losses(params, cfg, action_size, x[idx], a[idx], x_next[idx])
        return jnp.mean(cfg.icm_inverse_weight * inv + (1 - cfg.icm_inverse_weight) * fwd)

    def step(carry, k):
        params, opt_state = carry
        grads = jax.grad(loss)(params, jax.random.randint(k, (64,), 0, n))
        upd, opt_state = opt.update(grads, opt_state, params)
        return (optax.apply_updates(params, upd), opt_state), None

    (params, opt_state), _ = jax.lax.scan(step, (icm.params, icm.opt_state), jax.random.split(key, cfg.icm_batches))
    return icm.replace(params=params, opt_state=opt_state)


# -- parameter noise ---------------------------------------------------------------------


def _noise_net(cfg: ExplorationConfig, action_size: int) -> nets.MLP:
    return nets.MLP(cfg.noise_hidden, action_size, "tanh")


def _perturb(params, sigma, key):
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(key, len(leaves))
    return jax.tree.unflatten(tree, [p + sigma * jax.random.normal(k, p.shape) for p, k in zip(leaves, keys)])


# -- init / round / run -------------------------------------------------------------------


def init(problem: Problem, key: jax.Array) -> ExplorationState:
    """A fresh run for one seed."""
    cfg = problem.config
    k_model, k_agent, k_noise, k_icm, key = jax.random.split(key, 5)
    episodes = cfg.buffer_episodes or cfg.num_evals * cfg.rounds_per_eval * cfg.num_envs
    agent = noise = icm = None
    if cfg.method in ("ours", "curiosity"):
        agent = ppo.init(k_agent, {STATE_KEY: (problem.state_size,)}, problem.action_size, cfg.agent)
    if cfg.method == "curiosity":
        icm = _icm_init(k_icm, cfg, problem.state_size, problem.action_size)
    if cfg.method == "noise":
        params = _noise_net(cfg, problem.action_size).init(k_noise, jnp.zeros(problem.state_size))
        noise = NoiseState(params=params, sigma=jnp.asarray(cfg.noise_init, jnp.float32))
    return ExplorationState(
        model=idm.init(k_model, problem.state_size, problem.model_action_size, cfg.model),
        buffer=buffers.episode_buffer(episodes, cfg.horizon, problem.state_size, problem.model_action_size),
        agent=agent, noise=noise, icm=icm, key=key,
        samples=jnp.zeros((), jnp.int32), rounds=jnp.zeros((), jnp.int32),
    )


def stabilise(reward: jax.Array, delta: float) -> jax.Array:
    """The paper's reward reshaping, eq. (4): ``-|r - delta|``."""
    return -jnp.abs(reward - delta)


def _collect(problem: Problem, st: ExplorationState, key: jax.Array, warm: jax.Array):
    """One round of ``num_envs`` episodes. Returns states (E, T+1, dx), actions (E, T, da)
    and, for PPO collectors, what the agent update needs (raw actions, log-probs)."""
    cfg, env = problem.config, problem.env
    k_reset, k_steps, k_pert = jax.random.split(key, 3)
    s0 = jax.vmap(env.reset)(jax.random.split(k_reset, cfg.num_envs))
    if cfg.method == "noise":
        keys = jax.random.split(k_pert, cfg.num_envs)
        perturbed = jax.vmap(lambda k: _perturb(st.noise.params, st.noise.sigma, k))(keys)
    net = _noise_net(cfg, problem.action_size)

    def policy(s, k):
        x = s.obs[STATE_KEY]
        uniform = jax.random.uniform(k, (cfg.num_envs, problem.action_size), minval=-1.0, maxval=1.0)
        if cfg.method in ("ours", "curiosity"):
            a, out, _ = ppo.act(st.agent, {STATE_KEY: x}, k, cfg.agent, problem.action_size)
            return jnp.where(warm, uniform, a), out.raw_action, out.log_prob
        if cfg.method == "noise":
            a = jnp.tanh(jax.vmap(net.apply)(perturbed, x))
            return jnp.where(warm, uniform, a), a, jnp.zeros(cfg.num_envs)
        return uniform, uniform, jnp.zeros(cfg.num_envs)

    def body(s, k):
        a, raw, logp = policy(s, k)
        nxt = jax.vmap(env.step)(s, a)
        return nxt, (s.obs[STATE_KEY], a, raw, logp)

    last, (x, a, raw, logp) = jax.lax.scan(body, s0, jax.random.split(k_steps, cfg.horizon))
    states = jnp.concatenate([x, last.obs[STATE_KEY][None]])  # (T + 1, E, dx)
    tm = lambda v: jnp.swapaxes(v, 0, 1)  # noqa: E731
    return tm(states), tm(a), tm(raw), tm(logp)


def _agent_batch(problem: Problem, states, raw, logp, reward) -> ppo.Transition:
    cfg = problem.config
    e, t = reward.shape
    last = jnp.zeros((e, t), bool).at[:, -1].set(True)
    return ppo.Transition(
        obs={STATE_KEY: states[:, :-1]}, raw_action=raw, log_prob=logp, reward=reward,
        terminated=jnp.zeros((e, t), bool), truncated=last, final_obs={STATE_KEY: states[:, 1:]},
        reset=jnp.zeros((e, t), bool).at[:, 0].set(True), carry0=ppo.initial_carry(cfg.agent, (e,)),
    )


def round_step(problem: Problem, st: ExplorationState) -> tuple[ExplorationState, dict[str, jax.Array]]:
    """Collect one round, update the agent (PPO collectors), update the model."""
    cfg = problem.config
    key, k_col, k_demo, k_model, k_agent = jax.random.split(st.key, 5)
    warm = st.samples < cfg.warmup(problem.env_id)
    metrics: dict[str, jax.Array] = {}
    if cfg.method == "demo":
        idx = jax.random.randint(k_demo, (cfg.num_envs,), 0, problem.train_states.shape[0])
        states, actions = problem.train_states[idx], problem.train_actions[idx]
    else:
        states, actions, raw, logp = _collect(problem, st, k_col, warm)
    agent, noise, icm = st.agent, st.noise, st.icm
    model_actions = actions[..., : problem.model_action_size]
    if cfg.method == "ours":
        loss = idm.episode_losses(st.model, cfg.model, states, model_actions)  # the current model, raw scale
        reward = stabilise(loss, cfg.delta) if cfg.stabilise else loss
        metrics.update(agent_loss_mean=loss.mean(), agent_reward_mean=reward.mean())
    if cfg.method == "curiosity":
        x, xn = states[:, :-1].reshape(-1, problem.state_size), states[:, 1:].reshape(-1, problem.state_size)
        fwd, _ = _icm_losses(icm.params, cfg, problem.action_size, x, actions.reshape(-1, problem.action_size), xn)
        reward = fwd.reshape(actions.shape[:2])
        icm = _icm_update(icm, cfg, problem.action_size, x, actions.reshape(-1, problem.action_size), xn, k_agent)
        metrics.update(agent_reward_mean=reward.mean())
    if cfg.method in ("ours", "curiosity"):
        batch = _agent_batch(problem, states, raw, logp, reward)
        updated, _ = ppo.update(agent, batch, cfg.agent, problem.action_size)
        agent = jax.tree.map(lambda new, old: jnp.where(warm, old, new), updated, agent)
    if cfg.method == "noise":
        net = _noise_net(cfg, problem.action_size)
        x = states[:, :-1].reshape(-1, problem.state_size)
        probe = _perturb(noise.params, noise.sigma, k_agent)
        dist = jnp.sqrt(jnp.mean((jnp.tanh(net.apply(probe, x)) - jnp.tanh(net.apply(noise.params, x))) ** 2))
        sigma = jnp.where(dist > cfg.noise_target, noise.sigma / cfg.noise_adapt, noise.sigma * cfg.noise_adapt)
        noise = noise.replace(sigma=jnp.where(warm, noise.sigma, sigma))
        metrics.update(noise_sigma=noise.sigma, noise_distance=dist)
    buffer = buffers.insert(st.buffer, states, model_actions)
    model = idm.observe(st.model, cfg.model, states)
    model, model_metrics = idm.update(model, cfg.model, buffer, k_model, cfg.model_batches_per_episode * cfg.num_envs)
    metrics.update(model_loss=model_metrics["model_loss"], batch_losses=model_metrics["batch_losses"])
    new = st.replace(model=model, buffer=buffer, agent=agent, noise=noise, icm=icm, key=key,
                     samples=st.samples + cfg.round_samples, rounds=st.rounds + 1)
    return new, metrics


def evaluate(problem: Problem, st: ExplorationState) -> jax.Array:
    """Success rate of the model following the held-out expert episodes."""
    cfg = problem.config

    pad = problem.action_size - problem.model_action_size

    def controller(carry, x, target):
        carry, action = idm.predict(st.model, cfg.model, problem.model_action_size, carry, x, target)
        return carry, jnp.concatenate([action, jnp.zeros(pad)])

    return evaluation.success_rate(problem.env, controller, idm.initial_carry(cfg.model), problem.eval_starts,
                                   problem.eval_states, STATE_KEY)


def chunk_fn(problem: Problem) -> Callable[[ExplorationState], tuple[ExplorationState, dict[str, jax.Array]]]:
    """``rounds_per_eval`` rounds then an evaluation (pure; vmap over seeds, jit)."""

    def chunk(st: ExplorationState):
        st, metrics = jax.lax.scan(lambda s, _: round_step(problem, s), st, None, length=problem.config.rounds_per_eval)
        return st, {**metrics, "success": evaluate(problem, st), "samples": st.samples}

    return chunk


@dataclasses.dataclass
class RunResult:
    """Per-seed learning curves of one method: success (seeds, evals + 1) at ``samples``
    (evals + 1,), the first entry before any training; model losses of every sampled
    transition per round (seeds, rounds, batches, batch_size) when kept."""

    method: str
    samples: list[int]
    success: list[list[float]]
    seconds: float
    batch_losses: Any = None


def train(problem: Problem, seeds: int | list[int], *, keep_losses: bool = False, verbose: bool = True,
          label: str = "") -> RunResult:
    """Run ``problem.config.method`` for every seed, vmapped in one jitted program per
    evaluation chunk; prints progress after each chunk."""
    import time

    import numpy as np

    seed_list = list(range(seeds)) if isinstance(seeds, int) else list(seeds)
    cfg = problem.config
    keys = jnp.stack([jax.random.PRNGKey(s) for s in seed_list])
    t0 = time.perf_counter()
    states = jax.jit(jax.vmap(lambda k: init(problem, k)))(keys)
    evaluate_all = jax.jit(jax.vmap(lambda s: evaluate(problem, s)))
    success = [np.asarray(evaluate_all(states))]
    samples = [0]
    chunk = jax.jit(jax.vmap(chunk_fn(problem)))
    losses = []
    for i in range(cfg.num_evals):
        states, metrics = chunk(states)
        success.append(np.asarray(metrics["success"]))
        samples.append(int(np.asarray(metrics["samples"])[0]))
        if keep_losses:
            losses.append(np.asarray(metrics["batch_losses"]))
        if verbose:
            s = success[-1]
            print(f"{label or cfg.method:>9} {samples[-1]:>8,} samples  success {s.mean():.3f} "
                  f"(min {s.min():.2f} max {s.max():.2f}, {len(seed_list)} seeds)  model loss "
                  f"{float(np.asarray(metrics['model_loss']).mean()):.3f}  {time.perf_counter() - t0:.0f} s", flush=True)
    curves = np.stack(success, axis=1)  # (seeds, evals + 1)
    return RunResult(cfg.method, samples, curves.tolist(), time.perf_counter() - t0,
                     np.concatenate(losses, axis=1) if keep_losses else None)
