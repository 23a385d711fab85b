# Does compiling only the loss graphs (forward + AOT backward), optimiser steps eager, beat eager on this CPU?
import time, torch, dataclasses
torch.set_num_threads(1)
from cuprl.config import preset
from cuprl.learners.grouped import build_group
from cuprl.sources.specs import load_sources
from cuprl.sources.base import limit_source_means
from cuprl.learners.sac import critic_loss, sac_actor_loss, soft_bellman_target

for algo in ("sac", "cup"):
    cfg = preset("cpu", algo)
    cfg = dataclasses.replace(cfg, sac=dataclasses.replace(cfg.sac, precision="fp32"),
        cup=dataclasses.replace(cfg.cup, score_precision="fp32", kl_start=0),
        sources=("zoo:reach-v3","zoo:push-v3","zoo:pick-place-v3") if algo=="cup" else ())
    src = limit_source_means(load_sources(cfg.source_specs(),39,4), 3.0) if algo=="cup" else []
    L = build_group(algo,[0],cfg,39,4,src); L.env_step = 1
    g=torch.Generator().manual_seed(0); R,B=1,256
    batch={"obs":torch.randn(R,B,39,generator=g),"next_obs":torch.randn(R,B,39,generator=g),"action":torch.rand(R,B,4,generator=g)*2-1,"reward":torch.randn(R,B,generator=g),"terminated":torch.zeros(R,B)}
    batch.update(L.source_outputs(batch["obs"]))
    # the critic loss as a pure function of the batch and a given noise (so it can be compiled whole)
    def closs(batch, eps):
        with torch.no_grad():
            mean, log_std = L.actor(batch["next_obs"])
            from cuprl.policies.networks import sample_tanh_gaussian
            a, lp = sample_tanh_gaussian(mean, log_std, noise=eps)[:2]
            nq = L.critic_target(batch["next_obs"], a)
            tgt = soft_bellman_target(batch["reward"], batch["terminated"], nq, lp, L.alpha, 0.99)
        q = L.critic(batch["obs"], batch["action"])
        return critic_loss(q, tgt).sum()
    cc = torch.compile(closs, dynamic=False)
    eps = torch.randn(R,B,4,generator=g)
    def step(fn):
        L.critic_opt.zero_grad(set_to_none=True); fn(batch, eps).backward(); L.critic_opt.step()
    t=time.perf_counter(); step(cc); print(algo, "compile s", round(time.perf_counter()-t,1))
    for _ in range(3): step(closs); step(cc)
    be=bc=1e9
    for _ in range(5):
        t=time.perf_counter()
        for _ in range(30): step(closs)
        be=min(be,(time.perf_counter()-t)/30)
        t=time.perf_counter()
        for _ in range(30): step(cc)
        bc=min(bc,(time.perf_counter()-t)/30)
    print(algo, f"critic step eager {be*1e3:.2f} ms compiled-loss {bc*1e3:.2f} ms ratio {be/bc:.2f}", flush=True)
    # the whole CUP actor step's regulariser (scoring pass) eager vs compiled
    if algo == "cup":
        import types
        def reg(batch):
            mean, log_std = L.actor(batch["obs"])
            return L.actor_regularizer(batch, mean, log_std)[0].sum()
        rc = torch.compile(reg, dynamic=False)
        t=time.perf_counter(); rc(batch).backward(); print("reg compile s", round(time.perf_counter()-t,1))
        be=bc=1e9
        for _ in range(5):
            t=time.perf_counter()
            for _ in range(10): L.actor.zero_grad(); reg(batch).backward()
            be=min(be,(time.perf_counter()-t)/10)
            t=time.perf_counter()
            for _ in range(10): L.actor.zero_grad(); rc(batch).backward()
            bc=min(bc,(time.perf_counter()-t)/10)
        print(f"cup regulariser fwd+bwd eager {be*1e3:.2f} ms compiled {bc*1e3:.2f} ms ratio {be/bc:.2f}", flush=True)
