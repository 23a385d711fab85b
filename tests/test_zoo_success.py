"""The zoo's success rates re-measured, not read from the cards: a few fresh-goal episodes per policy on its own
task, from an env seed no build or card evaluation used, compared with the card's 50-episode rate."""

from __future__ import annotations

import warnings
from math import comb

import pytest
import torch
from scipy.stats import beta

from cuprl.envs import make_env
from cuprl.envs.pool import derive_seed
from cuprl.policies.export import load_policy
from cuprl.sources.specs import ZOO_DIR

EPISODES = 6
FRESH_SEED = derive_seed(4242, 11)  # the cards used derive_seed(0, 2, i) (evaluation) and (0, 3, i) (fit states)


def measured_successes(actor, task: str, deterministic: bool, episodes: int = EPISODES) -> int:
    """Episodes (of up to 500 steps, a new goal and object layout at every reset) in which info['success']
    is true at some step: the cards' definition. An episode stops at its first success."""
    env = make_env(task, FRESH_SEED)
    gen = torch.Generator().manual_seed(0)
    wins = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(episodes):
            obs, _ = env.reset()
            for _ in range(500):
                action = actor.act(torch.as_tensor(obs, dtype=torch.float32), deterministic, generator=gen)
                obs, _, terminated, truncated, info = env.step(action.numpy())
                if float(info["success"]) > 0:
                    wins += 1
                    break
                if terminated or truncated:
                    break
    env.close()
    return wins


def consistent_with_card(wins: int, n: int, card_rate: float, card_episodes: int) -> bool:
    """True unless `wins` of `n` is below what the card's rate allows: P(X <= wins) >= 1% for X ~ Binomial(n, p)
    with p the lower end of the card's 95% Clopper-Pearson interval (50/50 gives p = 0.93: at most two
    failures of six pass, three fail)."""
    k = round(card_rate * card_episodes)
    p = 0.0 if k == 0 else float(beta.ppf(0.025, k, card_episodes - k + 1))
    tail = sum(comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(wins + 1))
    return tail >= 0.01


def test_the_consistency_rule_by_hand():
    assert consistent_with_card(6, 6, 1.0, 50) and consistent_with_card(4, 6, 1.0, 50)
    assert not consistent_with_card(3, 6, 1.0, 50) and not consistent_with_card(0, 6, 0.94, 50)
    assert consistent_with_card(0, 6, 0.0, 50)


# (policy file, card entry holding the rate, deterministic actions?)
CASES = {
    "zoo:reach-v3": (ZOO_DIR / "reach-v3.safetensors", ("eval",), True),
    "zoo:push-v3": (ZOO_DIR / "push-v3.safetensors", ("eval",), True),
    "zoo-sac:reach-v3/deterministic": (ZOO_DIR / "sac" / "reach-v3.safetensors", ("eval", "deterministic"), True),
    "zoo-sac:push-v3/stochastic": (ZOO_DIR / "sac" / "push-v3.safetensors", ("eval", "stochastic"), False),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_success_re_measured_on_fresh_goals_agrees_with_the_card(case):
    path, keys, deterministic = CASES[case]
    actor, card = load_policy(path)
    entry = card
    for key in keys:
        entry = entry[key]
    wins = measured_successes(actor, card["task"], deterministic)
    assert consistent_with_card(wins, EPISODES, entry["success_rate"], entry["episodes"]), (
        f"{case}: {wins}/{EPISODES} successes on fresh goals; the card says {entry['success_rate']} "
        f"over {entry['episodes']} episodes")
