"""PPO hyperparameters (one frozen dataclass; ``--set ppo.<field>=...`` on the CLI)."""

from __future__ import annotations

import dataclasses
from typing import Literal

from mjxrl import nets


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters.

    Defaults are a CPU-sized CheetahRun configuration (Brax/Playground's GPU config is
    unroll 30, batch 1024 x 32 minibatches, 16 epochs, policy 4x32, value 5x256,
    discount 0.995: too heavy for a 2-core CPU).
    """

    unroll_length: int = 20
    batch_size: int = 64  # sequences per minibatch
    num_minibatches: int = 8  # minibatches per epoch: an update batch is batch_size x num_minibatches sequences
    num_updates_per_batch: int = 4
    learning_rate: float = 1e-3
    # the value network's learning rate; 0: learning_rate (one rate for both). Zhu et al. 2018
    # train the policy at 1e-4 and the value at 1e-3 (the same schedule scales both)
    value_learning_rate: float = 0.0
    lr_schedule: Literal["constant", "linear"] = "constant"
    # PPO updates (iterations) over which the linear schedule decays to 0; 0: the run's length
    schedule_updates: int = 0
    entropy_cost: float = 1e-2
    discounting: float = 0.99
    gae_lambda: float = 0.95
    reward_scaling: float = 1.0
    objective: Literal["clip", "kl"] = "clip"
    clipping_epsilon: float = 0.3
    kl_target: float = 0.01
    kl_coef_init: float = 1.0
    value_clipping: float = 0.0
    value_cost: float = 0.5
    normalize_advantage: bool = True
    # when GAE advantages and value targets are computed: "minibatch" (default, as Brax PPO)
    # at every minibatch step with the current critic, normalised per minibatch: the critic
    # gets a fresh lambda-return backup every step instead of one per update, which matters
    # at long horizons (discount 0.995) with few updates; "batch" once per update with the
    # rollout's critic, normalised over the batch (the A/B on the main job:
    # `benchmarks/notes/main_job.md`)
    advantages: Literal["batch", "minibatch"] = "minibatch"
    normalize_observations: bool = True
    max_grad_norm: float = 1.0
    policy_hidden: tuple[int, ...] = (64, 64)
    value_hidden: tuple[int, ...] = (128, 128)
    activation: str = "swish"
    recurrent: bool = False
    lstm_size: int = 64
    action_squash: Literal["tanh", "clip"] = "tanh"
    # the policy's initial action std (pre-squash); 0: softplus(0) ~ 0.69, the head's default
    init_std: float = 0.0
    policy_obs_key: str = "state"
    # a pixel observation key (e.g. "pixels"): the policy is then visuomotor (nets.VisuomotorCore:
    # a CNN on these pixels and an MLP on policy_obs_key, e.g. "proprio", into the LSTM);
    # needs recurrent=True; the value still reads value_obs_key (e.g. the physical "state")
    policy_pixels_key: str = ""
    # Zhu et al.'s auxiliary head: an observation key (e.g. "aux_target", the blocks' positions)
    # that an MLP (200, 100) on the pixel encoder's features learns to predict (squared error),
    # which trains the encoder too; needs policy_pixels_key. Per update, aux_updates Adam steps
    # (the paper's 5) at aux_learning_rate, each on aux_batch_size random frames of the batch
    # (at most as many as it has)
    aux_obs_key: str = ""
    aux_updates: int = 5
    aux_batch_size: int = 256
    aux_learning_rate: float = 1e-4
    value_obs_key: str = "state"
    # matmul precision of the learner's networks (acting and updating): "highest" is float32;
    # "high" lets GPUs use TF32 tensor cores (faster matmuls, 10-bit mantissa inputs),
    # "default" is the platform's default (bf16 passes on TPU). Physics is not affected.
    matmul_precision: Literal["highest", "high", "default"] = "highest"
    # dtype of the MLP networks' matmuls and activations (parameters, optimiser, losses and
    # log-probabilities stay float32): "bfloat16" for the update's memory- and math-bound
    # value MLP on a GPU (the gpu_profile benchmark traces the update); not for recurrent policies
    compute_dtype: Literal["float32", "bfloat16"] = "float32"
    # optimise all network parameters as one flat vector: the same update up to float
    # rounding (Adam is elementwise), but each minibatch step carries 3 buffers instead of 3
    # per weight array through the update loop: fewer HLO ops, fewer small kernels and copies
    # per step on a GPU
    flat_optimizer: bool = True

    @property
    def num_sequences(self) -> int:
        """Sequences per update batch."""
        return self.batch_size * self.num_minibatches

    def validate(self) -> None:
        """Raise ``ValueError`` on values that cannot work."""
        for name in ("unroll_length", "batch_size", "num_minibatches", "num_updates_per_batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"ppo.{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 < self.discounting <= 1.0:
            raise ValueError(f"ppo.discounting must be in (0, 1], got {self.discounting}")
        if not 0.0 <= self.gae_lambda <= 1.0:
            raise ValueError(f"ppo.gae_lambda must be in [0, 1], got {self.gae_lambda}")
        if self.learning_rate <= 0:
            raise ValueError(f"ppo.learning_rate must be > 0, got {self.learning_rate}")
        if self.value_learning_rate < 0:
            raise ValueError(f"ppo.value_learning_rate must be >= 0 (0: ppo.learning_rate), "
                             f"got {self.value_learning_rate}")
        nets.activation(self.activation)
        if self.policy_pixels_key and not self.recurrent:
            raise ValueError("ppo.policy_pixels_key needs ppo.recurrent=true (pixels and proprioception meet in "
                             "the LSTM, as Zhu et al.'s policy)")
        if self.aux_obs_key and not self.policy_pixels_key:
            raise ValueError("ppo.aux_obs_key (the auxiliary head) needs ppo.policy_pixels_key: it predicts the "
                             "target from the pixel encoder's features")
        if self.aux_obs_key and (self.aux_updates < 1 or self.aux_batch_size < 1 or self.aux_learning_rate <= 0):
            raise ValueError("ppo.aux_updates >= 1, ppo.aux_batch_size >= 1 and ppo.aux_learning_rate > 0 "
                             "with ppo.aux_obs_key")
        if self.init_std and self.init_std <= nets.MIN_STD:
            raise ValueError(f"ppo.init_std must be 0 (the head's default) or > {nets.MIN_STD}, got {self.init_std}")
        if self.advantages not in ("batch", "minibatch"):
            raise ValueError(f"ppo.advantages must be 'batch' or 'minibatch', got {self.advantages!r}")
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"ppo.compute_dtype must be 'float32' or 'bfloat16', got {self.compute_dtype!r}")
        if self.compute_dtype != "float32" and self.recurrent:
            raise ValueError("ppo.compute_dtype='bfloat16' covers MLP networks only; use float32 with recurrent=True")
        if self.matmul_precision not in ("highest", "high", "default"):
            raise ValueError(f"ppo.matmul_precision must be one of highest, high, default; "
                             f"got {self.matmul_precision!r}")
