"""The GAIL discriminator (Ho & Ermon 2016, as Zhu et al. 2018 use it) as a model learner.

``D(x) = sigmoid(logit(x))`` is the probability that the features ``x`` come from the
demonstrations. It is trained to maximise ``E_demo[log D] + E_agent[log(1 - D)]`` (the
paper's eq. 1; binary cross-entropy with demos labelled 1), and rewards the policy with
``r_gail = -log(1 - D) = softplus(logit)``, clipped to ``[0, max_reward]`` (10 in the
paper); ``reward_form="logit"`` rewards with ``log D - log(1 - D)`` instead (AIRL's form).

Features are the concatenation of the observation keys ``obs_keys`` (the object-centric
``object`` of the Jaco tasks: the paper hides the arm's state from the discriminator, which
otherwise becomes too strong) taken from each transition's *next* observation
(``final_obs``), so the reward credits the action that reached the state; with
``use_action`` the action is appended (the paper's D(s, a)). They are normalised by
running statistics of the agent's and the demonstrations' features, updated before each
training round. An optional gradient penalty (Gulrajani et al. 2017's, on random
interpolates of demo and agent features, towards unit norm, taken on the network's
normalised input) regularises D.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax
from brax.training.acme import running_statistics
from flax import struct

from mjxrl import learner as learner_lib
from mjxrl import nets, optim


REWARD_FORMS = ("gail", "logit")


@dataclasses.dataclass(frozen=True)
class DiscriminatorConfig:
    """The discriminator's network and training (paper defaults, Appendix B)."""

    hidden: tuple[int, ...] = (100, 64)
    activation: str = "tanh"
    learning_rate: float = 1e-4
    updates_per_batch: int = 5  # Adam steps per collected batch (the paper's 5)
    batch_size: int = 256  # agent transitions per step, and as many demonstration transitions
    obs_keys: tuple[str, ...] = ("object",)
    use_action: bool = False  # optional in the paper's ablation (Fig. 5a): little difference
    gradient_penalty: float = 0.0  # weight of the gradient penalty; 0: none (the paper uses none)
    max_reward: float = 10.0
    # "gail": the paper's r = -log(1 - D), clipped to [0, max_reward]; "logit": r = log D - log(1 - D)
    # (the logit itself, AIRL's form, Fu et al. 2018), clipped to [-max_reward, max_reward]: zero where D
    # cannot tell (D = 0.5), negative where the agent's states are. With a smooth (gradient-penalised) D,
    # whose logit falls about linearly away from the demonstrations, it is a cone around them, as a
    # -distance reward is; -log(1 - D) = softplus(logit) flattens to 0 away from them, so an agent out
    # there sees little slope (pure GAIL on FetchReach learnt faster and steadier with "logit")
    reward_form: str = "gail"
    normalize: bool = True

    def validate(self) -> None:
        """Raise ``ValueError`` on values that cannot work."""
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"gail.discriminator.hidden needs layers of >= 1 unit, got {self.hidden}")
        nets.activation(self.activation)
        if self.learning_rate <= 0 or self.updates_per_batch < 1 or self.batch_size < 1:
            raise ValueError("gail.discriminator: learning_rate > 0, updates_per_batch >= 1 and batch_size >= 1")
        if not self.obs_keys:
            raise ValueError("gail.discriminator.obs_keys must name at least one observation key")
        if self.gradient_penalty < 0 or self.max_reward <= 0:
            raise ValueError("gail.discriminator: gradient_penalty >= 0 and max_reward > 0")
        if self.reward_form not in REWARD_FORMS:
            raise ValueError(f"gail.discriminator.reward_form must be one of {', '.join(REWARD_FORMS)}, got "
                             f"{self.reward_form!r}")


@struct.dataclass
class DiscriminatorState:
    """Parameters, optimiser state and the feature statistics."""

    params: Any
    opt_state: Any
    normalizer: running_statistics.RunningStatisticsState


def features(config: DiscriminatorConfig, obs: dict[str, jax.Array], action: jax.Array | None = None) -> jax.Array:
    """The discriminator's input: ``obs_keys`` (and the action) concatenated on the last axis."""
    missing = [k for k in config.obs_keys if k not in obs]
    if missing:
        raise ValueError(f"the discriminator's obs_keys {missing} are not observations of this env (it has "
                         f"{', '.join(obs)}); set gail.discriminator.obs_keys to some of them")
    parts = [obs[k] for k in config.obs_keys]
    if config.use_action:
        parts.append(action)
    return jnp.concatenate(parts, axis=-1).astype(jnp.float32)


def transition_features(config: DiscriminatorConfig, batch) -> jax.Array:
    """Features of every transition of a batch (``[..., feature]``): its next observation (and action)."""
    return features(config, batch.final_obs, batch.action)


def gail_reward(logit: jax.Array, max_reward: float, form: str = "gail") -> jax.Array:
    """``-log(1 - D)`` with ``D = sigmoid(logit)``, clipped to ``[0, max_reward]`` (``form="gail"``),
    or ``log D - log(1 - D) = logit`` clipped to ``[-max_reward, max_reward]`` (``form="logit"``)."""
    if form == "logit":
        return jnp.clip(logit, -max_reward, max_reward)
    return jnp.clip(jax.nn.softplus(logit), 0.0, max_reward)


def _network(config: DiscriminatorConfig) -> nets.MLP:
    return nets.MLP(config.hidden, 1, act=config.activation)


def normalized(state: DiscriminatorState, config: DiscriminatorConfig, x: jax.Array) -> jax.Array:
    """Features as the network sees them (normalised by the running statistics when ``normalize``)."""
    return running_statistics.normalize(x, state.normalizer) if config.normalize else x


def _net_logits(config: DiscriminatorConfig, params: Any, x: jax.Array) -> jax.Array:
    return _network(config).apply(params, x)[..., 0]


def logits(state: DiscriminatorState, config: DiscriminatorConfig, x: jax.Array) -> jax.Array:
    """``logit D`` of features ``x`` (``[..., feature]`` -> ``[...]``)."""
    return _net_logits(config, state.params, normalized(state, config, x))


def reward(config: DiscriminatorConfig):
    """``reward(state, batch) -> r_gail`` per transition (the batch's reward shape)."""

    def fn(state: DiscriminatorState, batch) -> jax.Array:
        return gail_reward(logits(state, config, transition_features(config, batch)), config.max_reward,
                           config.reward_form)

    return fn


def bce_loss(logit_demo: jax.Array, logit_agent: jax.Array) -> jax.Array:
    """Binary cross-entropy with demonstrations labelled 1 and the agent's transitions 0."""
    return jnp.mean(jax.nn.softplus(-logit_demo)) + jnp.mean(jax.nn.softplus(logit_agent))


def make(config: DiscriminatorConfig, demo_features: jax.Array) -> learner_lib.Learner:
    """The discriminator learner: each update, ``updates_per_batch`` Adam steps, each on
    ``batch_size`` random transitions of the batch against as many random rows of
    ``demo_features`` ``(M, feature)`` (the demonstrations' transitions, fixed)."""
    config.validate()
    demo_features = jnp.asarray(demo_features, jnp.float32)
    if demo_features.ndim != 2 or demo_features.shape[0] < 1:
        raise ValueError(f"demo_features must be (M >= 1, feature), got shape {demo_features.shape}")
    size = demo_features.shape[1]
    net = _network(config)
    opt = optax.adam(config.learning_rate)

    def init(key):
        params = net.init(key, jnp.zeros(size))
        return DiscriminatorState(params=params, opt_state=opt.init(params),
                                  normalizer=running_statistics.init_state(jax.ShapeDtypeStruct((size,), jnp.float32)))

    def update(state, batch, key):
        agent = transition_features(config, batch).reshape(-1, size)
        if agent.shape[-1] != size:
            raise ValueError(f"the batch's discriminator features have size {agent.shape[-1]}, the demos' {size}")
        k_norm, k_steps = jax.random.split(key)
        if config.normalize:
            demo_rows = demo_features[jax.random.randint(k_norm, (agent.shape[0],), 0, demo_features.shape[0])]
            state = state.replace(normalizer=running_statistics.update(
                state.normalizer, jnp.concatenate([agent, demo_rows])))
        normalizer = state.normalizer

        def loss(params, mb):
            x_demo, x_agent, mix = mb
            s = state.replace(params=params, normalizer=normalizer)
            l_demo, l_agent = logits(s, config, x_demo), logits(s, config, x_agent)
            total = bce_loss(l_demo, l_agent)
            metrics = {"disc_loss": total, "disc_accuracy": 0.5 * (jnp.mean(l_demo > 0) + jnp.mean(l_agent < 0))}
            if config.gradient_penalty > 0:
                # on the network's own (normalised) input: the norm target 1 is then in units of the
                # features' spread, whatever their physical units (in metres a raw-feature gradient
                # of norm 1 is ~1/std times flatter and the penalty holds D near 0.5 everywhere)
                n_demo, n_agent = normalized(s, config, x_demo), normalized(s, config, x_agent)
                x_mix = mix[:, None] * n_demo + (1 - mix[:, None]) * n_agent
                grads = jax.vmap(jax.grad(lambda x: _net_logits(config, params, x)))(x_mix)
                penalty = jnp.mean((jnp.linalg.norm(grads, axis=-1) - 1.0) ** 2)
                total = total + config.gradient_penalty * penalty
                metrics["disc_gradient_penalty"] = penalty
            return total, metrics

        def sample(k):
            k_demo, k_agent, k_mix = jax.random.split(k, 3)
            demo = demo_features[jax.random.randint(k_demo, (config.batch_size,), 0, demo_features.shape[0])]
            agent_rows = agent[jax.random.randint(k_agent, (config.batch_size,), 0, agent.shape[0])]
            return demo, agent_rows, jax.random.uniform(k_mix, (config.batch_size,))

        params, opt_state, metrics = optim.sampled(opt, loss, state.params, state.opt_state, sample, k_steps,
                                                   config.updates_per_batch)
        out = {k: v.mean() for k, v in metrics.items() if k != "grad_norm"}
        return DiscriminatorState(params, opt_state, normalizer), out

    return learner_lib.Learner(init=init, update=update)
