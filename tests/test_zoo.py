"""The shipped zoo: every policy loads, fits its task, is documented, works, and is refused when damaged."""

from __future__ import annotations

import json
import shlex
import shutil
from dataclasses import fields

import numpy as np
import pytest
import torch

from cuprl.cli import sources_cmd
from cuprl.envs import make_env
from cuprl.errors import CuprlError
from cuprl.policies.export import load_policy, read_card, sha256_file
from cuprl.sources import load_source
from cuprl.sources.specs import ZOO_DIR
from cuprl.sources.zoo import ZOO_TASKS, ZooConfig, list_zoo, make_command
from cuprl.zoo_build import _Student, input_map

torch.set_num_threads(1)

CARD_KEYS = ("name", "task", "made_by", "command", "training", "eval", "versions")
MAX_BYTES = 2 * 1024 * 1024


def _run(argv: list[str]) -> int:
    """`cuprl ARGV` for a `sources` command, in this process, with its CuprlError raised (not printed)."""
    assert argv[0] == "sources"
    return sources_cmd.main(argv[1:])


@pytest.mark.parametrize("task", ZOO_TASKS)
def test_zoo_policy_loads_and_matches_metaworld_spaces(task):
    env = make_env(task, 0)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()
    assert (obs_dim, act_dim) == (39, 4)
    source = load_source(f"zoo:{task}", obs_dim, act_dim)
    assert source.name == f"zoo:{task}"
    mean, log_std = source.distribution(torch.zeros(2, obs_dim))
    assert mean.shape == log_std.shape == (2, act_dim)
    assert torch.isfinite(mean).all() and torch.isfinite(log_std).all()


@pytest.mark.parametrize("task", ZOO_TASKS)
def test_zoo_card_is_complete(task):
    weights = ZOO_DIR / f"{task}.safetensors"
    card = read_card(ZOO_DIR / f"{task}.json")
    missing = [k for k in CARD_KEYS if k not in card]
    assert not missing, f"{task} card lacks {missing}"
    assert card["name"] == f"zoo:{task}" and card["task"] == task
    assert "scripted expert" in card["made_by"]
    assert card["command"].startswith(f"cuprl sources make {task} ")
    for key in ("rounds", "rounds_run", "episodes", "env_steps", "expert_noise", "student_noise", "seed", "epochs"):
        assert key in card["training"], f"{task} card's training lacks {key}"
    ev = card["eval"]
    assert ev["episodes"] == 50
    assert ev["success_rate"] >= 0.9, f"{task}: success {ev['success_rate']} < 0.9"
    assert np.isfinite(ev["mean_return"])
    assert set(card["versions"]) >= {"cuprl", "torch", "metaworld", "numpy"}
    assert weights.stat().st_size < MAX_BYTES
    assert sha256_file(weights) == card["sha256"]


def test_card_command_reproduces_the_card_config():
    """The recorded command, parsed by `cuprl sources make`, gives back the recorded knobs."""
    card = read_card(ZOO_DIR / "push-v3.json")
    argv = shlex.split(card["command"])
    assert argv[:3] == ["cuprl", "sources", "make"]
    args = sources_cmd.parse_make(argv[3:])
    assert args.task == "push-v3" and args.seed == card["training"]["seed"]
    for f in fields(ZooConfig):
        assert getattr(args.knobs, f.name) == card["training"][f.name], f.name


def test_list_zoo_has_every_task():
    rows = {r["task"]: r for r in list_zoo()}
    assert set(ZOO_TASKS) <= set(rows)
    for task in ZOO_TASKS:
        r = rows[task]
        assert r["name"] == f"zoo:{task}" and r["success"] >= 0.9 and 0 < r["size"] < MAX_BYTES
        assert "scripted expert" in r["provenance"]


@pytest.mark.parametrize("task", ["reach-v3", "push-v3"])
def test_zoo_policy_solves_its_task(task):
    actor, _ = load_policy(ZOO_DIR / f"{task}.safetensors")
    env = make_env(task, 12345)
    successes = []
    for _ in range(3):
        obs, _ = env.reset()
        success = False
        for _ in range(500):
            action = actor.act(torch.as_tensor(obs, dtype=torch.float32)[None], deterministic=True)[0]
            obs, _, terminated, truncated, info = env.step(action.numpy())
            success = success or float(info["success"]) > 0
            if success or terminated or truncated:
                break
        successes.append(success)
    env.close()
    assert any(successes), f"zoo:{task} never succeeded in 3 episodes"


def _copy(tmp_path, task="reach-v3"):
    for ext in (".safetensors", ".json"):
        shutil.copy(ZOO_DIR / f"{task}{ext}", tmp_path / f"policy{ext}")
    return tmp_path / "policy.safetensors", tmp_path / "policy.json"


def test_flipped_bytes_are_refused(tmp_path):
    weights, _ = _copy(tmp_path)
    data = bytearray(weights.read_bytes())
    for i in range(len(data) // 2, len(data) // 2 + 16):
        data[i] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(CuprlError, match="sha256|corrupt"):
        load_policy(weights)
    with pytest.raises(CuprlError, match="sha256|corrupt"):
        load_source(str(weights), 39, 4)


def test_truncated_file_is_refused(tmp_path):
    weights, _ = _copy(tmp_path)
    weights.write_bytes(weights.read_bytes()[:1000])
    with pytest.raises(CuprlError, match="sha256|corrupt|truncated"):
        load_policy(weights)


def test_card_with_wrong_format_is_refused(tmp_path):
    weights, card_path = _copy(tmp_path)
    card = json.loads(card_path.read_text())
    card["format"] = "something-else"
    card_path.write_text(json.dumps(card))
    with pytest.raises(CuprlError, match="not a cuprl policy card"):
        load_policy(weights)
    card_path.write_text("{not json")
    with pytest.raises(CuprlError, match="not valid JSON"):
        load_policy(weights)


def test_exported_actor_equals_the_trained_student():
    """Folding standardisation and relative-position features into layer 1 must not change the policy."""
    rng = np.random.default_rng(0)
    obs = rng.normal(0.5, 0.2, size=(300, 39)).astype(np.float32)
    feat_a, feat_c = input_map(obs, rel_scale=0.01)
    assert feat_a.shape == (39 + 15, 39)
    student = _Student(39, 4, feat_a, feat_c, std_floor=0.1)
    torch.nn.init.normal_(student.net[0].weight, std=0.05)  # non-zero weights on the relative features
    actor = student.export_actor()
    x = torch.as_tensor(obs)
    with torch.no_grad():
        m_student, ls_student = student.raw(x)
        m_actor, ls_actor = actor(x)
    assert torch.allclose(m_student, m_actor, atol=1e-4)
    assert torch.allclose(ls_student.clamp(np.log(0.1), 2.0), ls_actor, atol=1e-4)
    assert actor.log_std_min == pytest.approx(np.log(0.1))


def test_cli_list_and_show(capsys):
    assert _run(["sources", "list"]) == 0
    out = capsys.readouterr().out
    assert "zoo:reach-v3" in out and "shelf-place-v3" in out
    assert _run(["sources", "show", "zoo:push-v3"]) == 0
    assert json.loads(capsys.readouterr().out)["name"] == "zoo:push-v3"
    assert _run(["sources", "show", "scripted:push-v3:0.2"]) == 0
    assert "0.2" in capsys.readouterr().out
    assert _run(["sources", "show", "random:3"]) == 0
    assert "random3" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv",
    [
        ["sources", "make", "pushv3"],
        ["sources", "show", "zoo:nope-v3"],
        ["sources", "show", "scripted:nope-v3"],
        ["sources", "show", "bogus"],
    ],
)
def test_cli_user_errors_are_one_line(argv):
    with pytest.raises(CuprlError) as err:
        _run(argv)
    assert "\n" not in str(err.value)


def test_cli_make_tiny(tmp_path, capsys):
    """A make with minimal knobs writes a loadable policy whose card records the command."""
    argv = ["sources", "make", "reach-v3", "--out", str(tmp_path), "--rounds", "1", "--expert-episodes", "2"]
    argv += ["--episodes-per-round", "1", "--epochs", "1", "--final-epochs", "1", "--eval-episodes", "1"]
    argv += ["--num-envs", "1", "--post-success-steps", "0"]
    assert _run(argv) == 0
    assert "wrote" in capsys.readouterr().out
    actor, card = load_policy(tmp_path / "reach-v3.safetensors")
    assert card["name"] == "zoo:reach-v3" and card["eval"]["episodes"] == 1
    assert f"--out {tmp_path}" in card["command"] and "--rounds 1" in card["command"]
    assert actor.obs_dim == 39 and actor.act_dim == 4
    assert make_command("reach-v3", 0, ZooConfig()).startswith("cuprl sources make reach-v3 --seed 0 ")
