"""A throw-away probe: does compiling only the loss graphs (forward + AOT backward), with the optimiser
steps left eager, beat eager on this CPU? The critic step of SAC and of CUP, and CUP's regulariser.

    python benchmarks/results/compile_speed/loss_only_probe.py
"""

from __future__ import annotations

import dataclasses
import time

import torch

from cuprl.config import preset
from cuprl.learners.grouped import build_group
from cuprl.learners.sac import critic_loss, soft_bellman_target
from cuprl.policies.networks import sample_tanh_gaussian
from cuprl.sources.base import limit_source_means
from cuprl.sources.specs import load_sources

SOURCES = ("zoo:reach-v3", "zoo:push-v3", "zoo:pick-place-v3")


def best_of(fn, rounds: int = 5, n: int = 30) -> float:
    best = float("inf")
    for _ in range(rounds):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t) / n)
    return best


def probe(algo: str) -> None:
    cfg = preset("cpu", algo)
    cfg = dataclasses.replace(cfg, sac=dataclasses.replace(cfg.sac, precision="fp32"),
                              cup=dataclasses.replace(cfg.cup, score_precision="fp32", kl_start=0),
                              sources=SOURCES if algo == "cup" else ())
    sources = limit_source_means(load_sources(cfg.source_specs(), 39, 4), 3.0) if algo == "cup" else []
    learner = build_group(algo, [0], cfg, 39, 4, sources)
    learner.env_step = 1
    g = torch.Generator().manual_seed(0)
    r, b = 1, cfg.sac.batch_size
    batch = {"obs": torch.randn(r, b, 39, generator=g), "next_obs": torch.randn(r, b, 39, generator=g),
             "action": torch.rand(r, b, 4, generator=g) * 2 - 1, "reward": torch.randn(r, b, generator=g),
             "terminated": torch.zeros(r, b)}
    batch.update(learner.source_outputs(batch["obs"]))
    eps = torch.randn(r, b, 4, generator=g)

    def loss(batch: dict, eps: torch.Tensor) -> torch.Tensor:  # the critic loss of a given noise
        with torch.no_grad():
            mean, log_std = learner.actor(batch["next_obs"])
            action, log_prob = sample_tanh_gaussian(mean, log_std, noise=eps)[:2]
            next_q = learner.critic_target(batch["next_obs"], action)
            target = soft_bellman_target(batch["reward"], batch["terminated"], next_q, log_prob, learner.alpha, 0.99)
        return critic_loss(learner.critic(batch["obs"], batch["action"]), target).sum()

    compiled = torch.compile(loss, dynamic=False)

    def step(fn) -> None:  # the optimiser step eager, as in both arms
        learner.critic_opt.zero_grad(set_to_none=True)
        fn(batch, eps).backward()
        learner.critic_opt.step()

    step(compiled)
    eager_s, compiled_s = best_of(lambda: step(loss)), best_of(lambda: step(compiled))
    print(f"{algo}: critic step eager {eager_s * 1e3:.2f} ms, compiled loss {compiled_s * 1e3:.2f} ms, "
          f"{eager_s / compiled_s:.2f}x", flush=True)
    if algo == "cup":
        def regulariser(batch: dict) -> torch.Tensor:
            mean, log_std = learner.actor(batch["obs"])
            return learner.actor_regularizer(batch, mean, log_std)[0].sum()

        reg_compiled = torch.compile(regulariser, dynamic=False)
        reg_compiled(batch).backward()
        eager_s = best_of(lambda: regulariser(batch).backward(), n=10)
        compiled_s = best_of(lambda: reg_compiled(batch).backward(), n=10)
        print(f"cup: regulariser forward+backward eager {eager_s * 1e3:.2f} ms, compiled {compiled_s * 1e3:.2f} ms, "
              f"{eager_s / compiled_s:.2f}x", flush=True)


if __name__ == "__main__":
    torch.set_num_threads(1)
    for algo in ("sac", "cup"):
        probe(algo)
