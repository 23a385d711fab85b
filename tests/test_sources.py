"""Source specs and safe loading: every kind of source, and every kind of bad file."""

import json

import numpy as np
import pytest
import torch

from cuprl.envs import make_env
from cuprl.errors import CuprlError
from cuprl.policies.export import save_policy
from cuprl.policies.networks import TanhGaussianActor
from cuprl.sources import RandomSource, ScriptedSource, load_source


def _export(tmp_path, obs_dim=39, act_dim=4, name="p"):
    actor = TanhGaussianActor(obs_dim, act_dim, (16,))
    save_policy(tmp_path / name, actor, {"name": name, "task": "reach-v3"})
    return tmp_path / name, actor


def test_scripted_source_is_centred_on_the_expert_action():
    env = make_env("push-v3", seed=0)
    obs, _ = env.reset()
    src = load_source("scripted:push-v3:0.2", 39, 4)
    mean, log_std = src.distribution(torch.as_tensor(obs[None], dtype=torch.float32))
    expert = src.expert.get_action(obs)
    np.testing.assert_allclose(torch.tanh(mean)[0].numpy(), np.clip(expert, -0.999, 0.999), atol=1e-4)
    assert torch.allclose(log_std, torch.full_like(log_std, np.log(0.2)))


def test_random_source_is_seeded_and_does_not_touch_global_rng():
    torch.manual_seed(7)
    expected = torch.rand(1)
    torch.manual_seed(7)
    a, b = RandomSource(39, 4, seed=3), RandomSource(39, 4, seed=3)
    assert torch.equal(torch.rand(1), expected)
    obs = torch.randn(5, 39)
    assert torch.equal(a.distribution(obs)[0], b.distribution(obs)[0])
    assert not torch.equal(a.distribution(obs)[0], RandomSource(39, 4, seed=4).distribution(obs)[0])
    assert load_source("random:3", 39, 4).name == "random3"


def test_exported_policy_round_trip(tmp_path):
    path, actor = _export(tmp_path)
    src = load_source(str(path), 39, 4)
    obs = torch.randn(3, 39)
    torch.testing.assert_close(src.distribution(obs)[0], actor(obs)[0])
    for p in (path / "policy.safetensors", path / "policy.json"):
        assert load_source(str(p), 39, 4).name == "p"


def test_space_mismatch_names_source_and_dims(tmp_path):
    path, _ = _export(tmp_path, obs_dim=11, act_dim=3, name="mismatched-policy")
    with pytest.raises(CuprlError, match=r"observation dim 11 .* 39") as e:
        load_source(str(path), 39, 4)
    # the message names the source (by its card's name, quoted), and is one line
    assert str(e.value).startswith("source 'mismatched-policy': ") and "\n" not in str(e.value)
    with pytest.raises(CuprlError, match="action dim 4"):
        load_source("scripted:push-v3", 39, 2)


EXPECTED_WORDS = {"truncate": "sha256", "flip": "sha256", "missing_weights": "weights .* are missing",
                  "missing_card": "card .* is missing", "not_cuprl": "cuprl", "bad_json": "not valid JSON",
                  "missing_both": "no policy at .*: neither"}


@pytest.mark.parametrize("damage", ["truncate", "flip", "missing_weights", "missing_card", "not_cuprl", "bad_json",
                                    "missing_both"])
def test_bad_policy_files_are_refused_in_one_line(tmp_path, damage):
    path, _ = _export(tmp_path)
    weights, card = path / "policy.safetensors", path / "policy.json"
    if damage == "truncate":
        weights.write_bytes(weights.read_bytes()[:100])
    elif damage == "flip":
        data = bytearray(weights.read_bytes())
        data[-5] ^= 0xFF
        weights.write_bytes(bytes(data))
    elif damage == "missing_weights":
        weights.unlink()
    elif damage == "missing_card":
        card.unlink()
    elif damage == "not_cuprl":
        card.write_text(json.dumps({"format": "something-else"}))
    elif damage == "bad_json":
        card.write_text("{not json")
    elif damage == "missing_both":
        weights.unlink()
        card.unlink()
    with pytest.raises(CuprlError, match=EXPECTED_WORDS[damage]) as e:
        load_source(str(path), 39, 4)
    assert "\n" not in str(e.value) and str(e.value).startswith("source ")


def test_non_finite_weights_are_refused(tmp_path):
    actor = TanhGaussianActor(39, 4, (16,))
    with torch.no_grad():
        actor.net[0].weight[0, 0] = float("nan")
    save_policy(tmp_path / "nan", actor, {"name": "nan"})
    with pytest.raises(CuprlError, match="non-finite"):
        load_source(str(tmp_path / "nan"), 39, 4)


def test_unknown_spec_and_unknown_scripted_task():
    with pytest.raises(CuprlError, match="not a source spec"):
        load_source("nonsense", 39, 4)
    with pytest.raises(CuprlError, match="scripted expert"):
        load_source("scripted:fly-to-moon-v3", 39, 4)
    with pytest.raises(CuprlError, match="zoo has no policy"):
        load_source("zoo:fly-to-moon-v3", 39, 4)


def test_scripted_source_batches_rows_independently():
    env = make_env("reach-v3", seed=1)
    obs = np.stack([env.reset()[0] for _ in range(3)]).astype(np.float32)
    src = ScriptedSource("reach-v3")
    batched = src.distribution(torch.as_tensor(obs))[0]
    looped = torch.cat([src.distribution(torch.as_tensor(o[None]))[0] for o in obs])
    torch.testing.assert_close(batched, looped)


def test_the_sac_trained_zoo_loads_and_names_what_it_has():
    """zoo-rl:TASK: SAC trained on the task's own reward (the study's part 0), shipped with a card that says
    how it was made and how well it does."""
    import json

    from cuprl.sources.specs import ZOO_DIR, load_source

    src = load_source("zoo-rl:reach-v3", 39, 4)
    assert src.name == "zoo-rl:reach-v3"
    card = json.loads((ZOO_DIR / "rl" / "reach-v3.json").read_text())
    assert card["source_kind"] == "sac_trained" and card["eval"]["episodes"] == 50
    assert card["eval"]["success_rate"] >= 0.9 and "mean_log_pi_own_states" in card and card["command"]
    with pytest.raises(CuprlError, match=r"the SAC-trained zoo has no policy for 'nope-v3'; it has: .*reach-v3"):
        load_source("zoo-rl:nope-v3", 39, 4)
