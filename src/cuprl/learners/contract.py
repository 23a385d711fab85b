"""What a trainer asks of a learner: the hooks, their inputs and outputs, and when each is called.

`OffPolicyLearner` is driven by `cuprl.training.group.GroupTrainer` (SAC, CUP and, once their stacked learners
are registered, MULTIPOLAR, PTF, HAAR): a stacked learner trains the R runs of a group (seeds of one
configuration; R = 1 is `--seed N`) at once, every tensor with the run axis first. `GroupSAC`
(cuprl.learners.grouped) implements every hook with plain SAC's behaviour, and a method overrides only what it
changes. `OnPolicyLearner` is driven by `cuprl.training.onpolicy.OnPolicyTrainer` (MAMBA).

Rules every learner keeps (tests/test_learner_contract.py and tests/test_registry.py check them):
- Run r of a group is the same seed trained alone, bit for bit: its parameters, optimiser moments and
  collection state are its slices, every random draw of run r comes from run r's own generators (seeded with
  `derive_seed(seed, TAG)`), and nothing mixes runs (the group's loss is the sum of the runs' losses, so run r's
  gradient is its own loss's; a norm or a mean is taken per run).
- No state passes between hooks except through their arguments and return values; what a learner keeps
  across steps (PTF's and HAAR's active options, their generators) is collection state, saved per run by
  `run_state` so that a resumed run equals an uninterrupted one.
- `update` returns detached (R,) tensors; keys starting with `loss/` are checked for finiteness.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch


@runtime_checkable
class OffPolicyLearner(Protocol):
    """The hooks of a stacked off-policy learner, in the order the group trainer calls them. Shapes: R runs,
    N env copies per run, B transitions per run's batch.

    Once: `extra_fields` (buffer layout), then `load_run_states` on resume. Per env step of every run
    (obs (R, N, D)): `env_step` is set, `source_outputs`, `behaviour_action` (after the warm-up), every run's
    envs step, `observe_step` (where `observes_steps`), the transitions are stored in each run's buffer. Per
    gradient step: `env_step` is set, `update` on a batch stacked from every run's buffer. Per evaluation:
    `eval_policy(run)`. At the end: `export_actor(run)` is saved with `policy_card()`. At every checkpoint:
    `run_state(run)`.
    """

    runs: int
    """R, the number of stacked runs"""
    seeds: list[int]
    """their seeds, in run order"""
    env_step: int
    """env transitions per run so far; the trainer sets it before collecting and before updating (schedules)"""
    num_updates: int
    """gradient steps so far, the same for every run (logged; saved in each run's state)"""
    observes_steps: bool
    """True when `observe_step` stores fields or keeps collection state (otherwise it is not called)"""

    @property
    def uses_sources(self) -> bool:
        """True when the learner reuses source policies; only then is `source_outputs` called."""

    def extra_fields(self) -> dict[str, tuple[int, ...]]:
        """Once, before the replay buffers are made: the per-transition fields stored beyond obs, action,
        reward, next_obs and terminated (name -> per-transition shape), the union of what `source_outputs` and
        `observe_step` return."""

    def source_outputs(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every env step, before acting (also during the warm-up): fields (R, N, ...) computed from the
        observations (R, N, D) the actions are taken from (each source's pre-tanh mean and log-std, (R, N, n, A),
        queried run by run: a matrix product's last bits depend on its row count). Stored with the transitions
        and passed to `behaviour_action` as `extras`."""

    def behaviour_action(
        self, obs: torch.Tensor, extras: dict[str, torch.Tensor], rngs: list[np.random.Generator]
    ) -> torch.Tensor:
        """Every env step after the uniform-random warm-up: the actions executed, (R, N, A) in [-1, 1], given
        this step's `source_outputs` and each run's action generator `rngs[r]` (saved in its checkpoints). SAC:
        a sample of each run's policy; CUP: guided exploration; HAAR: the active option acts; MULTIPOLAR: the
        policy sample from the stored source means."""

    def observe_step(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        next_obs: torch.Tensor,
        new_obs: torch.Tensor,
        done: torch.Tensor,
        policy_acted: bool,
    ) -> dict[str, torch.Tensor]:
        """After every run's env step, before the transitions are stored, all (R, N, ...): `action` was
        executed, `next_obs` is each transition's true successor, `new_obs` what the policy sees next (a fresh
        reset where `done` = terminated or truncated), `policy_acted` is False for warm-up steps. Returns fields
        stored with the transitions; may advance collection state."""

    def act(self, obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        """Each run's policy action at obs (R, N, D) (a sample from run r's generator, or tanh of the mean),
        (R, N, A), without gradients."""

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One gradient step of every run on its own replay batch (core fields plus `extra_fields`,
        (R, B, ...)); returns detached (R,) tensors, entry r run r's value, that the trainer averages over each
        evaluation interval and logs in run r's metrics."""

    def eval_policy(self, run: int) -> Callable[[np.ndarray], np.ndarray]:
        """At each evaluation: run `run`'s evaluated policy (numpy obs -> numpy action); it may have
        `observe_done(done)`, called after each evaluation step (HAAR: the hierarchy)."""

    def export_actor(self, run: int) -> torch.nn.Module:
        """At export: run `run`'s policy as a one-run module, saved to policy.safetensors."""

    def policy_card(self) -> dict[str, Any]:
        """At export: entries merged into policy.json (a policy that is not a plain tanh-Gaussian actor says
        so, with what it needs at act time)."""

    def run_state(self, run: int) -> dict[str, Any]:
        """At every checkpoint of run `run`: its slice of every network, optimiser and temperature, its
        generators, its collection state and the counters (tensors, numbers, lists, dicts: loadable with
        weights_only), the same whatever the group's size."""

    def load_run_states(self, states: list[dict[str, Any]]) -> None:
        """On resume, before collection continues: every run's `run_state`, in run order (saved alone or in a
        group of any size)."""


@runtime_checkable
class OnPolicyLearner(Protocol):
    """What `OnPolicyTrainer` (MAMBA) asks: acting with the learner or a source, value functions of the
    sources, and the policy update on the learner's own steps (cuprl.learners.mamba has the equations)."""

    actor: torch.nn.Module
    num_updates: int
    num_sources: int

    def act(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(action, pre-tanh sample u, log_prob) of the learner at every row, with the global torch generator."""

    def source_act(self, k: int, obs: torch.Tensor) -> torch.Tensor:
        """A sample of source k's action at `obs` (roll-out steps)."""

    def baseline(self, obs: torch.Tensor) -> torch.Tensor:
        """f(s) = max_k V_k(s), (B,)."""

    def values(self, obs: torch.Tensor) -> torch.Tensor:
        """V_k(s) of every source, (K, B)."""

    def update_value(self, k: int, buffer: dict[str, torch.Tensor], generator: torch.Generator) -> float | None:
        """Minibatch steps of V_k on source k's roll-out buffer; its mean loss, None when it is empty."""

    def update_policy(self, obs: torch.Tensor, u: torch.Tensor, old_log_prob: torch.Tensor, adv: torch.Tensor,
                      generator: torch.Generator) -> dict[str, float]:
        """The policy epochs on the learner's steps of one batch; logged floats."""

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...
