"""The shipped yaml presets load through ``--config_path`` with LeRobot's own parsing (draccus into
``TrainPipelineConfig`` / ``EvalPipelineConfig``), and every value written in them reaches the parsed config
unchanged: a key the config would ignore, a mistyped value or a section that is not the intended class fails.
Every ``configs/policy/*.yaml`` and ``configs/env/*.yaml`` is covered, new ones included."""

from __future__ import annotations

from pathlib import Path

import draccus
import pytest
import yaml
from conftest import REPO_ROOT

import lerobot_policy_gralp  # noqa: F401  (what lerobot's plugin discovery imports: registers gralp and the envs)
from lerobot_gralp.configuration_gralp import GralpConfig
from lerobot_gralp.envs.adroit import AdroitEnvConfig
from lerobot_gralp.envs.kitchen import KitchenEnvConfig
from lerobot_gralp.envs.pointmaze import PointMazeEnvConfig
from lerobot_gralp.envs.robosuite import RobosuiteEnvConfig

POLICY_YAMLS = sorted((REPO_ROOT / "configs" / "policy").glob("*.yaml"))
ENV_YAMLS = sorted((REPO_ROOT / "configs" / "env").glob("*.yaml"))
ENV_CLASSES = {"adroit": AdroitEnvConfig, "kitchen": KitchenEnvConfig, "pointmaze": PointMazeEnvConfig,
               "robosuite": RobosuiteEnvConfig}


def _ids(paths: list[Path]) -> list[str]:
    return [p.stem for p in paths]


@pytest.fixture(autouse=True)
def _keep_the_yaml_device(monkeypatch):
    """The GPU presets say ``device: cuda``; on a machine without one LeRobot's ``PreTrainedConfig`` switches
    to the available device while parsing. Report every device as available so the parsed value is the yaml's."""
    monkeypatch.setattr("lerobot.configs.policies.is_torch_device_available", lambda device: True)


def _assert_written_values_parsed(written: dict, parsed, where: str) -> None:
    """Every value of the yaml mapping ``written`` equals the attribute of ``parsed`` (recursing into sections).

    ``type`` is the registry choice (a property of the parsed class); ``null`` means "derived default", so it is
    compared with what the class itself derives from the other written values."""
    for key, value in written.items():
        name = f"{where}.{key}" if where else key
        assert hasattr(parsed, key), f"{name} is not a field of {type(parsed).__name__}"
        got = getattr(parsed, key)
        if isinstance(value, dict):
            _assert_written_values_parsed(value, got, name)
            continue
        if value is None:
            others = {k: v for k, v in written.items() if k != "type" and not isinstance(v, dict)}
            value = getattr(type(parsed)(**others), key)
        assert got == value, f"{name}: yaml {value!r}, parsed {got!r}"
        same_type = type(got) is type(value) or (type(got) is float and type(value) is int)
        assert same_type, f"{name}: yaml {type(value).__name__} {value!r}, parsed {type(got).__name__} {got!r}"


def test_every_preset_is_found():
    assert {p.name for p in POLICY_YAMLS} >= {"gralp_d4rl.yaml", "gralp_quickstart.yaml", "gralp_robosuite.yaml"}
    assert {p.name for p in ENV_YAMLS} >= {"adroit_pen.yaml", "kitchen.yaml", "pointmaze_medium.yaml",
                                          "robosuite_can.yaml", "robosuite_lift.yaml"}


@pytest.mark.parametrize("path", POLICY_YAMLS, ids=_ids(POLICY_YAMLS))
def test_policy_preset_parses_with_every_written_value(path):
    from lerobot.configs.train import TrainPipelineConfig

    written = yaml.safe_load(path.read_text())
    cfg = draccus.parse(TrainPipelineConfig, config_path=path, args=["--dataset.repo_id=local/x"])
    assert isinstance(cfg.policy, GralpConfig)
    assert written["policy"]["type"] == "gralp"
    _assert_written_values_parsed(written, cfg, "")
    # lerobot-train's --steps is the total of GRALP's two stages
    assert cfg.steps == cfg.policy.stage1_steps + cfg.policy.stage2_steps


@pytest.mark.parametrize("path", ENV_YAMLS, ids=_ids(ENV_YAMLS))
def test_env_preset_parses_with_every_written_value(path):
    from lerobot.configs.eval import EvalPipelineConfig

    written = yaml.safe_load(path.read_text())
    assert {"env", "eval"} <= written.keys()
    cfg = draccus.parse(EvalPipelineConfig, config_path=path, args=[])
    assert type(cfg.env) is ENV_CLASSES[written["env"]["type"]]
    _assert_written_values_parsed(written, cfg, "")


def test_env_presets_take_command_line_overrides_and_derive_the_horizon():
    from lerobot.configs.eval import EvalPipelineConfig

    pen = draccus.parse(EvalPipelineConfig, config_path=REPO_ROOT / "configs/env/adroit_pen.yaml", args=[])
    assert isinstance(pen.env, AdroitEnvConfig) and (pen.env.task, pen.env.episode_length) == ("pen", 100)
    door = draccus.parse(EvalPipelineConfig, config_path=REPO_ROOT / "configs/env/adroit_pen.yaml",
                         args=["--env.task=door", "--eval.n_episodes=4"])
    assert (door.env.task, door.env.episode_length, door.eval.n_episodes) == ("door", 200, 4)
    kitchen = draccus.parse(EvalPipelineConfig, config_path=REPO_ROOT / "configs/env/kitchen.yaml",
                            args=["--env.observation_noise=false"])
    assert isinstance(kitchen.env, KitchenEnvConfig) and not kitchen.env.observation_noise
