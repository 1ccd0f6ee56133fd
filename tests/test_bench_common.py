"""benchmarks/common.py: the benchmarks' one JSON result line, checked by parsing the printed line
with the standard json module."""

import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks"))
import common

SCHEMA = ["bench", "device", "ours_per_s", "baselines", "accuracy", "settings"]


def test_printed_line_parses_back_with_the_schema(capsys):
    common.print_result(
        "demo",
        np.float32(1500.0),
        {"pool": np.float64(300.0), "compiled": "torch.compile failed: RuntimeError: x"},
        accuracy={"median_mm": np.float32(0.5), "worst": float("nan")},
        settings={"batch": np.int64(64), "sizes": (1, 2), "mask": np.array([True, False])},
        device="test device",
    )
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1
    line = json.loads(lines[0])
    assert list(line) == SCHEMA
    assert line == {
        "bench": "demo",
        "device": "test device",
        "ours_per_s": 1500.0,
        "baselines": {"pool": 300.0, "compiled": "torch.compile failed: RuntimeError: x"},
        "accuracy": {"median_mm": 0.5, "worst": None},
        "settings": {"batch": 64, "sizes": [1, 2], "mask": [True, False]},
    }


def test_default_device_names_jax_and_cores():
    import jax

    line = common.result_line("demo", 1.0, {})
    assert line["device"].startswith(jax.devices()[0].device_kind)
    assert line["device"].endswith(f"{os.cpu_count()} CPU cores")
    assert common.result_line("demo", None, {})["ours_per_s"] is None


@pytest.mark.parametrize("bad,error", [(0.0, ValueError), (-1.0, ValueError),
                                       (float("nan"), ValueError), (float("inf"), ValueError),
                                       (True, TypeError), ("fast", TypeError)])
def test_bad_ours_is_named(bad, error):
    with pytest.raises(error, match="ours_per_s"):
        common.result_line("demo", bad, {})


@pytest.mark.parametrize("bad,error", [(0.0, ValueError), (-1.0, ValueError),
                                       (float("nan"), ValueError), (True, TypeError),
                                       (None, TypeError)])
def test_bad_baseline_is_named(bad, error):
    with pytest.raises(error, match="'pool'"):
        common.result_line("demo", 1.0, {"pool": bad})


def test_bad_name_and_settings_are_named():
    with pytest.raises(ValueError, match="bench"):
        common.result_line("", 1.0, {})
    with pytest.raises(TypeError, match="object"):
        common.result_line("demo", 1.0, {}, settings={"x": object()})


def test_random_policy_needs_a_vae_for_the_latent_head():
    from dexjax.models.policy import PolicyConfig
    from dexjax.train.policy_config import PolicyTrainConfig

    with pytest.raises(ValueError, match="VAEConfig"):
        common.random_policy(PolicyTrainConfig(policy=PolicyConfig(head="latent")))


def test_physics_config_sets_the_named_fields():
    from dexjax.sim.task import EnvConfig

    cfg = common.physics_config("iterations=2,ls_iterations=4,solver=CG", EnvConfig(episode_len=7))
    assert (cfg.iterations, cfg.ls_iterations, cfg.solver) == (2, 4, "CG")
    assert cfg.episode_len == 7 and cfg.substeps == EnvConfig().substeps
    assert common.physics_config("default") == EnvConfig()


@pytest.mark.parametrize("text, error", [
    ("iterations", "'iterations' is not key=value"),
    ("episode_len=3", "unknown key 'episode_len'"),
    ("iterations=two", "iterations='two'; expected an int"),
    ("iterations=0", "EnvConfig.iterations"),
])  # fmt: skip
def test_bad_physics_settings_are_named(text, error):
    with pytest.raises(ValueError, match=error):
        common.physics_config(text)
