"""The DDPG learner: actor, Q critic, their target copies, and a noisy acting policy.

``make(config, obs_spec, action_size)`` returns a :class:`~mjxrl.learner.Learner`:

* ``act``: ``tanh`` actor on the (normalised) ``config.obs_key`` observation plus
  exploration noise; the carry is the noise process's state per env (zeros at an episode
  start), so Ornstein-Uhlenbeck noise is correlated within an episode and independent
  across envs.
  With ``exploration="trajopt"`` the carry is unused and the action is Alg. 1's: the
  actor's plan through the learned dynamics, improved by L-BFGS against the critic.
* ``update(state, batch, key)``: ``batch`` is a :class:`mjxrl.program.ReplayBatch`:
  ``grad_steps`` minibatches of stored transitions (``obs``, ``action``, ``reward``,
  ``discount``, ``next_obs``), the iteration's fresh observations (they update the
  observation statistics) and ``ready`` (false during warm-up: nothing is trained). Each
  step: the dynamics model (when one is learned) regresses the next observation, the
  reward model (with the f_r+Q objective) the reward of the reached state, the
  critic regresses Q(s, a) on r + gamma d Q'(s', mu'(s')) (or, ``critic="v"``, V(s') on
  r + gamma d V'(Psi(s', mu'(s'))), r being the reward of s'), the actor ascends Q(s, mu(s))
  (or V(Psi(s, mu(s)))),
  then the targets move by ``tau`` towards the online networks.

Observation statistics (Brax's ``running_statistics``) live in the state and normalise
the inputs of all four networks.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from brax.training.acme import running_statistics
from flax import struct

from mjxrl import learner as learner_lib
from mjxrl import nets, optim
from mjxrl.algos.ddpg import noise
from mjxrl.algos.ddpg.config import DDPGConfig
from mjxrl.algos.latent import models, trajopt


@struct.dataclass
class DDPGState:
    """Online and target parameters, optimiser states, observation statistics, step count."""

    actor: Any
    critic: Any
    target_actor: Any
    target_critic: Any
    actor_opt: Any
    critic_opt: Any
    normalizer: running_statistics.RunningStatisticsState
    grad_steps: jax.Array
    dynamics: Any = None  # the dynamics model's parameters (None unless one is learned)
    dynamics_opt: Any = None
    reward_model: Any = None  # r(s) for the f_r+Q objective (None unless it is the objective)
    reward_opt: Any = None


def optimizer(learning_rate: float, max_grad_norm: float) -> optax.GradientTransformation:
    """Adam, after global-norm clipping when ``max_grad_norm`` > 0."""
    adam = optax.adam(learning_rate)
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), adam) if max_grad_norm > 0 else adam


def polyak(target: Any, online: Any, tau: float) -> Any:
    """``target`` moved a fraction ``tau`` of the way to ``online`` (leafwise)."""
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def make(config: DDPGConfig, obs_spec: Any, action_size: int) -> learner_lib.Learner:
    """The DDPG learner for observations shaped like ``obs_spec`` (a dict with ``config.obs_key``)."""
    if config.obs_key not in obs_spec:
        raise ValueError(f"ddpg.obs_key {config.obs_key!r} is not an observation of this env; it has: "
                         f"{', '.join(sorted(obs_spec))}")
    obs_size = obs_spec[config.obs_key].shape[-1]
    sub = config.dynamics_substate or obs_size
    if obs_size % sub:
        raise ValueError(f"ddpg.dynamics_substate {config.dynamics_substate} does not divide the observation size "
                         f"{obs_size}; set it to one frame's part of the stack, or 0")
    actor = nets.MLP(config.actor_hidden, action_size, config.activation)
    critic = nets.MLP(config.critic_hidden, 1, config.activation)
    dyn = models.Dynamics(latent_size=sub, hidden=config.dynamics_hidden)
    actor_opt = optimizer(config.actor_learning_rate, config.max_grad_norm)
    critic_opt = optimizer(config.critic_learning_rate, config.max_grad_norm)
    dyn_opt = optimizer(config.dynamics_learning_rate, config.max_grad_norm)
    reward_net = nets.MLP(config.critic_hidden, 1, config.activation)
    reward_opt = optimizer(config.critic_learning_rate, config.max_grad_norm)
    value_critic = config.critic == "v"

    def features(normalizer, obs) -> jax.Array:
        x = obs[config.obs_key]
        return running_statistics.normalize(x, normalizer) if config.normalize_observations else x

    def mu(params, x):
        return jnp.tanh(actor.apply(params, x))

    def psi(params, x, a):  # Eq. 4: the whole next observation
        return models.predict(dyn, params, x, a)

    def q(params, x, a, dynamics=None):
        """The critic as a function of (state, action): Q, or V after the dynamics' step."""
        if value_critic:
            return critic.apply(params, psi(dynamics, x, a))[..., 0]
        return critic.apply(params, jnp.concatenate([x, a], axis=-1))[..., 0]

    def init(key):
        k_actor, k_critic, k_dyn, k_reward = jax.random.split(key, 4)
        pa = actor.init(k_actor, jnp.zeros((1, obs_size)))
        pc = critic.init(k_critic, jnp.zeros((1, obs_size if value_critic else obs_size + action_size)))
        pd = dyn.init(k_dyn, jnp.zeros((1, obs_size)), jnp.zeros((1, action_size))) if config.uses_dynamics else None
        pr = reward_net.init(k_reward, jnp.zeros((1, obs_size))) if config.uses_reward_model else None
        return DDPGState(actor=pa, critic=pc, target_actor=pa, target_critic=pc, actor_opt=actor_opt.init(pa),
                         critic_opt=critic_opt.init(pc),
                         normalizer=running_statistics.init_state(jax.ShapeDtypeStruct((obs_size,), jnp.float32)),
                         grad_steps=jnp.zeros((), jnp.int32), dynamics=pd,
                         dynamics_opt=dyn_opt.init(pd) if pd is not None else None, reward_model=pr,
                         reward_opt=reward_opt.init(pr) if pr is not None else None)

    def initial_carry(batch_shape):
        return noise.initial(batch_shape, action_size)

    def planned(state, x):
        """Alg. 1 for each env's state (in vmapped chunks of ``plan_batch``): the first action of the optimised plan."""

        reward = (lambda s: reward_net.apply(state.reward_model, s)[..., 0]) if config.uses_reward_model else None

        def one(z):
            first, _ = trajopt.explore(lambda s: mu(state.actor, s), lambda s, a: q(state.critic, s, a, state.dynamics),
                                       lambda s, a: psi(state.dynamics, s, a), z, config.horizon, config.objective,
                                       reward=reward, iterations=config.lbfgs_iterations,
                                       linesearch_steps=config.lbfgs_linesearch_steps, unrolled=config.plan_unroll)
            return first

        flat = x.reshape(-1, obs_size)
        batch = config.plan_batch or flat.shape[0]  # lax.map of vmapped chunks: 0 = one vmap over all envs
        return jax.lax.map(one, flat, batch_size=min(batch, flat.shape[0])).reshape(x.shape[:-1] + (action_size,))

    def act(state, obs, carry, key, deterministic=False):
        x = features(state.normalizer, obs)
        a = mu(state.actor, x)
        if deterministic:
            return a, None, carry
        if config.exploration == "trajopt":
            return planned(state, x), None, carry
        if config.exploration == "ou":
            carry = noise.ou_step(carry, key, config.ou_theta, config.noise_sigma, config.ou_dt)
        else:
            carry = noise.gaussian(carry, key, config.noise_sigma)
        return jnp.clip(a + carry, -1.0, 1.0), None, carry

    def critic_loss(pc, data):
        target_actor, target_critic, pd, x, a, r, d, x_next = data
        if value_critic:
            # Eq. 9 at the state the step reached, whose reward is the stored one (the reward is
            # a function of the state): V(s') on r(s') + gamma d V'(Psi(s', pi'(s'))); off-policy,
            # as nothing depends on the action that led there
            y = r * config.reward_scaling + config.discounting * d * q(target_critic, x_next,
                                                                       mu(target_actor, x_next), pd)
            pred = critic.apply(pc, x_next)[..., 0]
        else:  # Eq. 7
            y = r * config.reward_scaling + config.discounting * d * q(target_critic, x_next, mu(target_actor, x_next))
            pred = q(pc, x, a)
        err = pred - jax.lax.stop_gradient(y)
        return jnp.mean(err * err), {"critic_loss": jnp.mean(err * err), "q_target": jnp.mean(y)}

    def actor_loss(pa, data):
        pc, pd, x = data
        value = q(pc, x, mu(pa, x), pd)  # Eq. 6, or Eq. 10 through the dynamics
        return -jnp.mean(value), {"actor_q": jnp.mean(value)}

    def dynamics_loss(pd, data):
        x, a, x_next = data
        return models.dynamics_loss(dyn, pd, x, a, x_next[..., -sub:])

    def reward_loss(pr, data):
        x_next, r = data
        err = reward_net.apply(pr, x_next)[..., 0] - r
        return jnp.mean(err * err), {"reward_error": jnp.mean(err * err)}

    def grad_step(state, mb):
        x, x_next = features(state.normalizer, mb["obs"]), features(state.normalizer, mb["next_obs"])
        metrics = {}
        if config.uses_dynamics:
            (pd, od), m_dyn = optim.step(dyn_opt, dynamics_loss, state.dynamics, state.dynamics_opt,
                                         (x, mb["action"], x_next))
            state = state.replace(dynamics=pd, dynamics_opt=od)
            metrics["dynamics_error"] = m_dyn["dynamics_error"]
        if config.uses_reward_model:
            (pr, orw), m_rew = optim.step(reward_opt, reward_loss, state.reward_model, state.reward_opt,
                                          (x_next, mb["reward"] * config.reward_scaling))
            state = state.replace(reward_model=pr, reward_opt=orw)
            metrics["reward_error"] = m_rew["reward_error"]
        (pc, oc), m_critic = optim.step(critic_opt, critic_loss, state.critic, state.critic_opt,
                                        (state.target_actor, state.target_critic, state.dynamics, x, mb["action"],
                                         mb["reward"], mb["discount"], x_next))
        (pa, oa), m_actor = optim.step(actor_opt, actor_loss, state.actor, state.actor_opt, (pc, state.dynamics, x))
        state = state.replace(actor=pa, critic=pc, actor_opt=oa, critic_opt=oc,
                              target_actor=polyak(state.target_actor, pa, config.tau),
                              target_critic=polyak(state.target_critic, pc, config.tau),
                              grad_steps=state.grad_steps + 1)
        return state, {**metrics, "critic_loss": m_critic["critic_loss"], "q_target": m_critic["q_target"],
                       "actor_q": m_actor["actor_q"], "critic_grad_norm": m_critic["grad_norm"],
                       "actor_grad_norm": m_actor["grad_norm"]}

    def train(state, samples):
        state, metrics = jax.lax.scan(grad_step, state, samples)
        return state, jax.tree.map(jnp.mean, metrics)

    def skip(state, samples):
        shape = jax.eval_shape(train, state, samples)[1]
        return state, jax.tree.map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype), shape)

    def update(state, batch, key):
        del key
        fresh = batch.fresh_obs[config.obs_key]
        state = state.replace(normalizer=running_statistics.update(state.normalizer, fresh.reshape(-1, obs_size)))
        state, metrics = jax.lax.cond(batch.ready, train, skip, state, batch.samples)
        return state, {**metrics, "buffer_size": batch.buffer_size.astype(jnp.float32)}

    return learner_lib.Learner(init=init, update=update, act=act, initial_carry=initial_carry)
