"""The SAC-like zoo (`zoo-sac:TASK`): every clone has one, it loads, is intact, and its card's numbers hold."""

from __future__ import annotations

import math
import shlex
import warnings

import numpy as np
import pytest
import torch

from cuprl.envs import make_env
from cuprl.envs.pool import derive_seed
from cuprl.errors import CuprlError
from cuprl.policies.export import load_policy, read_card, save_policy, sha256_file
from cuprl.policies.networks import TanhGaussianActor
from cuprl.sources import load_source
from cuprl.sources.sac_like import calibrate_log_std, make_sac_like_policy, mean_log_pi, soft_limit
from cuprl.sources.specs import ZOO_DIR
from cuprl.sources.zoo import ZOO_TASKS

torch.set_num_threads(1)
SAC_DIR = ZOO_DIR / "sac"
# The fit aims at L * tanh(mean / L) with L = 2 but overshoots at the extremes (measured: 2.1-3.3 on the
# fit states; up to 5.85 on push-back's own stochastic states, which drift off the clone's path); the
# clones reach |33|. tanh(3.5) = 0.998.
MAX_ABS_MEAN = {"fit_states": 3.5, "own_stochastic_eval_states": 6.0}
# Every zoo task has one (peg-insert-side and shelf-place with two DAgger rounds: benchmarks/make_sac_zoo.py).
NOT_BUILT: tuple[str, ...] = ()
BUILT = tuple(t for t in ZOO_TASKS if t not in NOT_BUILT)


def test_the_shipped_sac_like_policies_are_the_built_ones():
    assert sorted(p.stem for p in SAC_DIR.glob("*.safetensors")) == sorted(BUILT)
    assert sorted(p.stem for p in SAC_DIR.glob("*.json")) == sorted(BUILT)


@pytest.mark.parametrize("task", BUILT)
def test_card_numbers_meet_the_thresholds(task):
    card = read_card(SAC_DIR / f"{task}.json")
    assert card["name"] == f"zoo-sac:{task}" and card["task"] == task
    assert card["sha256"] == sha256_file(SAC_DIR / f"{task}.safetensors")
    assert card["built_from"]["sha256"] == sha256_file(ZOO_DIR / f"{task}.safetensors")  # from today's clone
    for where in ("fit_states", "own_stochastic_eval_states"):
        assert 3.0 <= card["mean_log_pi_own_task"][where]["value"] <= 5.0
        assert card["mean_log_pi_own_task"][where]["states"] >= 1000
        assert card["max_abs_pre_tanh_mean"][where] <= MAX_ABS_MEAN[where]
    det, sto = card["eval"]["deterministic"], card["eval"]["stochastic"]
    assert det["episodes"] == sto["episodes"] == 50
    assert det["success_rate"] >= 0.9 and card["eval"]["success_rate"] == det["success_rate"]
    # CUP acts with the sources' samples, not their means: the sampled policy must solve the task too
    assert sto["success_rate"] >= 0.9
    for rate in (det["success_rate"], sto["success_rate"]):
        assert abs(rate * 50 - round(rate * 50)) < 1e-9  # a count of 50 episodes
    # the recorded command gives back the card's settings (benchmarks/make_sac_zoo.py's defaults otherwise)
    argv = shlex.split(card["command"])
    assert argv[:4] == ["python", "benchmarks/make_sac_zoo.py", "--tasks", task]
    flags = dict(zip(argv[4::2], argv[5::2], strict=True))
    assert set(flags) <= {"--seed", "--limit", "--log-std", "--target-log-pi", "--epochs", "--lr", "--dagger-rounds"}
    if "--log-std" in flags:
        assert float(flags["--log-std"]) == card["log_std"]
    assert int(flags["--seed"]) == card["training"]["seed"]
    assert float(flags.get("--limit", 2.0)) == card["limit_L"]
    assert float(flags.get("--target-log-pi", 4.0)) == card["target_log_pi"]
    assert int(flags.get("--epochs", 30)) == card["training"]["epochs"]
    assert float(flags.get("--lr", 3e-4)) == card["training"]["lr"]
    assert int(flags.get("--dagger-rounds", 0)) == card["training"].get("dagger_rounds", 0)


@pytest.mark.parametrize("task", BUILT)
def test_spec_loads_with_the_cards_constant_std(task):
    source = load_source(f"zoo-sac:{task}", 39, 4)
    assert source.name == f"zoo-sac:{task}"
    card = read_card(SAC_DIR / f"{task}.json")
    mean, log_std = source.distribution(torch.randn(8, 39))
    assert mean.shape == (8, 4) and torch.isfinite(mean).all()
    torch.testing.assert_close(log_std, torch.full_like(log_std, card["log_std"]), rtol=0, atol=1e-5)


def test_missing_task_error_lists_what_exists():
    with pytest.raises(CuprlError, match=r"no policy for 'nope-v3'; it has: .*push-v3") as e:
        load_source("zoo-sac:nope-v3", 39, 4)
    assert "\n" not in str(e.value)


def test_tampered_weights_are_refused(tmp_path):
    for ext in (".safetensors", ".json"):
        (tmp_path / f"policy{ext}").write_bytes((SAC_DIR / f"reach-v3{ext}").read_bytes())
    with open(tmp_path / "policy.safetensors", "r+b") as f:
        f.seek(-4, 2)
        f.write(b"\x00\x01\x02\x03")
    with pytest.raises(CuprlError, match="sha256"):
        load_policy(tmp_path)


@pytest.mark.parametrize("task", ["reach-v3", "pick-place-v3"])
def test_log_pi_on_held_out_rollout_states_matches_the_card(task):
    """200 states of one fresh-goal stochastic episode on env seeds no build used: log pi near the card's."""
    actor, card = load_policy(SAC_DIR / f"{task}.safetensors")
    env = make_env(task, derive_seed(12345, 7))
    gen = torch.Generator().manual_seed(0)
    states = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        obs, _ = env.reset()
        for _ in range(200):
            states.append(np.asarray(obs, dtype=np.float32))
            a = actor.act(torch.as_tensor(states[-1]), deterministic=False, generator=gen)
            obs, *_ = env.step(a.numpy())
    env.close()
    with torch.no_grad():
        mean, log_std = actor(torch.from_numpy(np.stack(states)))
    lp = mean_log_pi(mean, log_std, samples=8)
    assert abs(lp - card["mean_log_pi_own_task"]["fit_states"]["value"]) < 1.0
    assert float(mean.abs().max()) <= MAX_ABS_MEAN["own_stochastic_eval_states"]


def test_calibration_hits_the_target_on_the_decreasing_branch():
    gen = torch.Generator().manual_seed(1)  # not mean_log_pi's noise seed (0): independent draws
    mean = soft_limit(torch.randn(4000, 4, generator=gen) * 0.5, 2.0)
    c, lp = calibrate_log_std(mean, 4.0)
    assert abs(lp - 4.0) < 0.02
    assert mean_log_pi(mean, torch.full_like(mean, c - 0.3)) > lp > mean_log_pi(mean, torch.full_like(mean, c + 0.3))


def test_tiny_build_on_a_toy_task(tmp_path):
    torch.manual_seed(0)
    clone = TanhGaussianActor(4, 2, (16, 16), log_std_min=math.log(0.1))
    with torch.no_grad():
        clone.net[-1].weight.mul_(30.0)  # saturated like the clones
    save_policy(tmp_path / "clone.safetensors", clone, {"name": "toy-clone"})
    card = make_sac_like_policy(
        "cuprl/PointGoal-v0",
        tmp_path / "clone.safetensors",
        tmp_path / "out.safetensors",
        # 3.0, not 2.0: this toy policy's log pi(c) bottoms out near 2.0-2.1 nats (the value varies
        # across CPUs), so a target of 2.0 can be unreachable; 3.0 is on the decreasing branch.
        target_log_pi=3.0,
        episodes=4,
        epochs=60,
        lr=3e-3,
        eval_episodes=2,
        num_envs=2,
        log=lambda _: None,
    )
    assert abs(card["mean_log_pi_own_task"]["fit_states"]["value"] - 3.0) < 0.1
    mx = card["max_abs_pre_tanh_mean"]
    # soft-limited (L = 2); the MSE fit overshoots L at the extremes, as on the real zoo (the bound above)
    assert mx["fit_states"] < min(MAX_ABS_MEAN["fit_states"], mx["clone_fit_states"])
    actor, card2 = load_policy(tmp_path / "out.safetensors")
    assert card2["built_from"]["sha256"] == sha256_file(tmp_path / "clone.safetensors")


def test_dagger_round_fits_the_policys_own_states(tmp_path):
    """A DAgger round adds the SAC-like policy's own stochastic states (labelled by the clone) to the fit
    set: the card counts them and still meets the target log pi."""
    torch.manual_seed(0)
    clone = TanhGaussianActor(4, 2, (16, 16), log_std_min=math.log(0.1))
    with torch.no_grad():
        clone.net[-1].weight.mul_(30.0)
    save_policy(tmp_path / "clone.safetensors", clone, {"name": "toy-clone"})
    common = dict(target_log_pi=3.0, episodes=2, epochs=20, lr=3e-3, eval_episodes=2, num_envs=2, log=lambda _: None)
    plain = make_sac_like_policy("cuprl/PointGoal-v0", tmp_path / "clone.safetensors", tmp_path / "a.safetensors",
                                 **common)
    dagger = make_sac_like_policy("cuprl/PointGoal-v0", tmp_path / "clone.safetensors", tmp_path / "b.safetensors",
                                  dagger_rounds=1, **common)
    n = plain["mean_log_pi_own_task"]["fit_states"]["states"]
    assert dagger["mean_log_pi_own_task"]["fit_states"]["states"] == 2 * n  # as many own states as first ones
    assert dagger["training"]["dagger_rounds"] == 1 and "dagger_rounds" not in plain["training"]
    assert abs(dagger["mean_log_pi_own_task"]["fit_states"]["value"] - 3.0) < 0.1
