"""The paper experiments' plumbing: every variant is a valid engine config, and a run
folder's evaluations become per-seed curves with CIs (training is covered by the learners' tests)."""

import csv
import pathlib
import sys

import numpy as np
import pytest

# experiments/ is not installed (it is run from a checkout, `python -m experiments...`): reach it
# from the checkout, after the installed packages so that mjxrl stays the installed one
sys.path.append(str(pathlib.Path(__file__).parent.parent))

from experiments import common, latent_ddpg, rl_imitation  # noqa: E402


@pytest.mark.parametrize("budget", [rl_imitation.quick_budget(), rl_imitation.Budget()], ids=["quick", "paper"])
def test_every_rl_imitation_variant_is_a_valid_config(budget):
    for exp in rl_imitation.EXPERIMENTS:
        variants = rl_imitation.variants_for(exp, budget)
        for task in rl_imitation.TASKS:
            for name, (learner, env) in variants.items():
                config = rl_imitation.run_config(task, learner, env, budget)  # validates every override
                assert config.train.algo == "gail" and config.train.num_seeds == budget.seeds
                assert config.env["pixels"] == (budget.obs == "pixels")
                steps = config.train.iterations_per_chunk * rl_imitation._steps_per_iteration(
                    {**budget.learner, **learner})
                assert 0.5 * budget.eval_every <= steps <= 2 * budget.eval_every, (exp, name)
    fig4 = rl_imitation.variants_for("fig4", budget)
    assert fig4["RL"][0]["lam"] == 0.0 and fig4["GAIL"][0]["lam"] == 1.0
    assert fig4["RL w/o curriculum"][0]["curriculum_eps"] == 1.0
    lams = [v[0]["lam"] for v in rl_imitation.variants_for("fig5b", budget).values()]
    assert lams == list(rl_imitation.LAMBDAS)


def test_pixel_budget_trains_the_visuomotor_policy_and_the_value_on_state():
    config = rl_imitation.run_config("JacoLift", {}, {}, rl_imitation.Budget())
    ppo = config.learner.ppo
    assert (ppo.policy_pixels_key, ppo.policy_obs_key, ppo.recurrent, ppo.value_obs_key) == (
        "pixels", "proprio", True, "state")
    assert (ppo.learning_rate, ppo.value_learning_rate, ppo.unroll_length) == (1e-4, 1e-3, 50)
    assert ppo.aux_obs_key == "aux_target" and (ppo.objective, ppo.gae_lambda) == ("kl", 1.0)
    assert rl_imitation.run_config("JacoLift", *rl_imitation.variants_for("fig5a", rl_imitation.Budget())[
        "no auxiliary head"], rl_imitation.Budget()).learner.ppo.aux_obs_key == ""


def test_unknown_variant_and_observation_mode_are_refused(tmp_path):
    with pytest.raises(ValueError, match="valid: ours, RL"):
        rl_imitation.run_variants("fig4", "JacoLift", rl_imitation.quick_budget(), tmp_path, tmp_path,
                                  only=["nope"])
    with pytest.raises(ValueError, match="valid: pixels, state"):
        rl_imitation.observation_overrides("depth")


def _write_metrics(path, rows):
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["seed", "iteration", "env_steps", "eval_return", "eval_success", "loss"])
        w.writeheader()
        w.writerows(rows)


def test_summarise_reads_per_seed_evaluations_and_their_confidence_interval(tmp_path):
    rows = []
    for seed, finals in ((0, (1.0, 3.0)), (1, (2.0, 5.0))):
        for i, (steps, ret) in enumerate(zip((0, 1000), finals)):
            rows.append({"seed": seed, "iteration": i, "env_steps": steps, "eval_return": ret,
                         "eval_success": ret / 10, "loss": ""})
            rows.append({"seed": seed, "iteration": i, "env_steps": steps + 500, "eval_return": "",
                         "eval_success": "", "loss": 0.1})  # a training row: not an evaluation
    _write_metrics(tmp_path / "metrics.csv", rows)
    out = rl_imitation.summarise(tmp_path, seeds=2)
    assert out["samples"] == [0, 1000]
    assert out["return"]["per_seed"] == [[1.0, 3.0], [2.0, 5.0]]
    assert out["return"]["final_mean"] == 4.0
    assert out["return"]["final_ci95"] == pytest.approx(1.96 * np.std([3.0, 5.0], ddof=1) / np.sqrt(2))
    assert out["success"]["final_mean"] == pytest.approx(0.4)
    common.plot_curves(tmp_path / "c.png", "t", {"a": {"samples": out["samples"], **out["return"]}}, ylim=None)
    assert (tmp_path / "c.png").stat().st_size > 1000


def test_curves_without_evaluations_say_so(tmp_path):
    _write_metrics(tmp_path / "metrics.csv", [{"seed": 0, "iteration": 1, "env_steps": 10, "eval_return": "",
                                               "eval_success": "", "loss": 1.0}])
    with pytest.raises(ValueError, match="no 'eval_return' rows"):
        common.curves(tmp_path, 1, "eval_return")


@pytest.mark.parametrize("budget", [latent_ddpg.quick_budget(), latent_ddpg.Budget()], ids=["quick", "paper"])
def test_every_latent_ddpg_variant_is_a_valid_config(budget, tmp_path):
    encoder = tmp_path / "enc.msgpack"  # not read: a config only names it
    for exp in latent_ddpg.EXPERIMENTS:
        for name, learner in latent_ddpg.variants_for(exp).items():
            config = latent_ddpg.run_config(exp, learner, budget, None if exp == "state" else encoder)
            d, t = config.learner, config.train
            assert t.algo == "ddpg" and t.env_id == latent_ddpg.task_of(exp)
            if exp == "state":
                assert d.obs_key == "state" and t.encoder == "" and t.num_seeds == budget.seeds
                continue
            assert (d.obs_key, d.normalize_observations, d.noise_sigma, d.ou_theta) == ("latent", False, 0.5, 0.15)
            # one env per seed, one episode per collect (the paper's gradient steps per episode)
            assert t.encoder == str(encoder) and t.num_envs == 1 and d.unroll_length == (20 if exp == "table1" else 420)
            if exp == "table1":
                assert d.critic == "v" and d.demo_episodes == 5 and d.dynamics_substate == 0
                assert t.total_steps == budget.table_episodes * 20 and t.num_seeds == budget.table_seeds
            else:
                assert d.dynamics_substate == 20 and t.total_steps == budget.episodes * 420
                assert d.grad_steps == budget.grad_steps * (3 if exp == "fig6" else 1)
    assert [v.get("horizon") for v in latent_ddpg.variants_for("fig7").values()] == list(latent_ddpg.HORIZONS)
    assert [v["objective"] for v in latent_ddpg.variants_for("fig8").values()] == ["q", "r+q", "final_q"]
    table = latent_ddpg.variants_for("table1")
    assert table["OU"]["exploration"] == "ou" and [table[f"H={h}"]["horizon"] for h in (1, 3, 5, 15)] == [1, 3, 5, 15]
    with pytest.raises(ValueError, match="unknown experiment 'fig9'; valid: state, fig5"):
        latent_ddpg.variants_for("fig9")


def test_best_window_is_the_best_run_of_consecutive_training_episodes(tmp_path):
    # per iteration: (episodes ended, their mean success); seed 0's best 4 episodes: iterations 2-3
    per_seed = {0: [(2, 0.0), (2, 0.5), (2, 1.0), (2, 1.0), (1, 0.0)], 1: [(3, 1 / 3), (1, 0.0), (4, 0.25), (0, "")]}
    with (tmp_path / "metrics.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["seed", "iteration", "env_steps", "episodes", "final_success"])
        w.writeheader()
        for seed, rows in per_seed.items():
            for i, (n, s) in enumerate(rows):
                w.writerow({"seed": seed, "iteration": i + 1, "env_steps": 20 * (i + 1), "episodes": n,
                            "final_success": s})
    best = latent_ddpg.best_window(tmp_path, seeds=2, window=4)
    np.testing.assert_allclose(best, [1.0, 0.25])  # seed 1: 1 of the first 4, then 1 of 5, then 1 of 4
