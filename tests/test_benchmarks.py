"""The benchmark runner's suite table, the result-file layout and the shared ``--set`` parsing
(nothing here measures: every check runs in well under a second)."""

from __future__ import annotations

import argparse
import importlib.util
import json
import pathlib
import sys

import pytest

# the benchmarks package is not installed: the repository root goes last on the path, so the
# installed mjxrl (with its mjxrl.envs mapping) still wins over the source folder
sys.path.append(str(pathlib.Path(__file__).resolve().parents[1]))
from benchmarks import __main__ as runner  # noqa: E402
from benchmarks import common, presets  # noqa: E402


def test_every_suite_step_names_a_module_that_exists():
    for name, suite in runner.SUITES.items():
        assert suite.steps, name
        for step in suite.steps:
            assert importlib.util.find_spec(step.module) is not None, f"{name}: {step.module}"
        names = [s.name for s in suite.steps]
        assert len(names) == len(set(names)), f"{name}: two steps write the same result file"


def test_runner_commands_place_results_and_pass_sets(tmp_path):
    args = argparse.Namespace(only="train_throughput", device_tag="h100", results=str(tmp_path), variant="bf16",
                              set=["ppo.compute_dtype=bfloat16"], extra=[])
    [(step, cmd, env)] = runner.commands(runner.SUITES["gpu-train"], args)
    assert cmd[1:3] == ["-m", "benchmarks.train_throughput"]
    assert cmd[cmd.index("--variant") + 1] == "bf16"
    assert cmd[-2:] == ["--set", "ppo.compute_dtype=bfloat16"]
    assert env[common.RESULTS_ENV] == str(tmp_path) and env[common.DEVICE_TAG_ENV] == "h100"
    with pytest.raises(SystemExit, match="unknown step"):
        runner.commands(runner.SUITES["gpu-train"], argparse.Namespace(**{**vars(args), "only": "nope"}))


def test_device_tags():
    assert common.device_tag("cpu (2 cores, x86_64)") == "cpu-2core"
    assert common.device_tag("gpu NVIDIA H100 80GB HBM3") == "h100"
    assert common.device_tag("gpu NVIDIA H200") == "h200"


def test_result_file_holds_provenance_and_rows(tmp_path):
    path = common.result_path("train_throughput", "bf16", tag="h100", root=tmp_path)
    assert path == tmp_path / "h100" / "train_throughput-bf16.json"
    common.write_rows(path, [{"num_envs": 8}], env_id="CheetahRun")
    data = json.loads(path.read_text())
    assert {"commit", "command", "device", "versions", "variant"} <= set(data)
    assert data["env_id"] == "CheetahRun" and common.read_rows(path) == [{"num_envs": 8}]


def test_sets_go_through_the_cli_parser():
    p = argparse.ArgumentParser()
    common.add_set_arguments(p)
    args = p.parse_args(["--set", "ppo.learning_rate=3e-4", "--set", "reset_pool=4", "--env-set", "ls_iterations=4"])
    sets = common.parse_sets(args)
    assert sets == {"train": {"reset_pool": "4"}, "learner": {"learning_rate": "3e-4"}, "env": {"ls_iterations": "4"}}
    cfg = presets.preset(False, sets["learner"])  # strings coerced by mjxrl.config.replace
    assert cfg.learning_rate == 3e-4 and cfg.unroll_length == presets.PLAYGROUND_PPO.unroll_length
    with pytest.raises(ValueError, match="unknown"):
        presets.preset(True, {"no_such_field": "1"})
    assert common.parse_env_sets(["fingertip_spheres=0", "env.finger_contacts=true"]) == {
        "fingertip_spheres": "0", "finger_contacts": "true"}


def test_fit_batch_holds_whole_env_batches():
    cfg = presets.fit_batch(presets.CPU_PPO, 1024)
    assert (cfg.batch_size * cfg.num_minibatches) % 1024 == 0
    assert presets.fit_batch(presets.PLAYGROUND_PPO, 2048) is presets.PLAYGROUND_PPO
