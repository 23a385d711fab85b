"""What a trainer asks of a learner: the hooks, their inputs and outputs, and when each is called.

`OffPolicyLearner` is driven by `cuprl.training.loop.Trainer` (SAC, CUP, MULTIPOLAR, PTF, HAAR);
`SACLearner` implements every hook with plain SAC's behaviour, and a method overrides only what it
changes. `OnPolicyLearner` is driven by `cuprl.training.onpolicy.OnPolicyTrainer` (MAMBA).

Rules every learner keeps (tests/test_learner_contract.py checks them):
- No state passes between hooks except through their arguments and return values; what a learner
  keeps across steps (PTF's and HAAR's active options, their generators) is collection state, saved by
  `state_dict` so that a resumed run equals an uninterrupted one.
- Randomness comes from torch's global generator (policy samples), the generator the trainer passes
  (`rng`, numpy: CUP's guided exploration), or a generator the learner seeds and checkpoints itself.
- `update` returns detached scalar tensors; keys starting with `loss/` are checked for finiteness.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch


@runtime_checkable
class OffPolicyLearner(Protocol):
    """The nine hooks of an off-policy learner, in the order the trainer calls them.

    Per run: `extra_fields` (buffer layout), then `load_state_dict` on resume. Per env step of all
    copies (obs (N, D)): `env_step` is set, `source_outputs`, `behaviour_action` (after the warm-up),
    the env steps, `observe_step`, the transition is stored. Per gradient step: `env_step` is set,
    `update`. Per evaluation: `eval_policy`. At the end: `policy_card` (and `actor` is exported).
    """

    actor: torch.nn.Module
    """the policy exported to policy.safetensors"""
    env_step: int
    """env transitions so far; the trainer sets it before collecting and before updating (schedules)"""
    num_updates: int
    """gradient steps so far (logged; saved in state_dict)"""

    @property
    def uses_sources(self) -> bool:
        """True when the learner reuses source policies; only then is `source_outputs` called."""

    def extra_fields(self) -> dict[str, tuple[int, ...]]:
        """Once, before the replay buffer is made: the per-transition fields it stores beyond obs, action,
        reward, next_obs and terminated (name -> per-transition shape), the union of what
        `source_outputs` and `observe_step` return."""

    def source_outputs(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every env step, before acting (also during the warm-up): fields computed from the observation
        the action is taken from (e.g. each source's pre-tanh mean and log-std, (N, n, A)). They are
        stored with the transition and passed to `behaviour_action` as `extras`."""

    def behaviour_action(
        self, obs: torch.Tensor, extras: dict[str, torch.Tensor], rng: np.random.Generator
    ) -> torch.Tensor:
        """Every env step after the uniform-random warm-up: the action executed in the env, (N, A) in
        [-1, 1], given this step's `source_outputs` (`extras`) and the trainer's action generator `rng`
        (saved in its checkpoints). SAC: a sample of the policy, `act(obs)`. CUP: guided exploration;
        HAAR: the active option acts; MULTIPOLAR: the policy sample from the stored source means."""

    def observe_step(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        next_obs: torch.Tensor,
        new_obs: torch.Tensor,
        done: torch.Tensor,
        policy_acted: bool,
    ) -> dict[str, torch.Tensor]:
        """Every env step, after it and before the transition is stored. `action` was executed,
        `next_obs` is each transition's true successor, `new_obs` what the policy sees next (a fresh
        reset where `done` = terminated or truncated), `policy_acted` is False for warm-up (uniform
        random) steps. Returns fields stored with the transition; may advance collection state."""

    def act(self, obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        """The policy's action at `obs` (a sample, or tanh of the mean), (N, A), without gradients."""

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One gradient step on a replay batch (core fields plus `extra_fields`, (B, ...)); returns
        detached scalars that the trainer averages over each evaluation interval and logs."""

    def eval_policy(self) -> Callable[[np.ndarray], np.ndarray]:
        """At each evaluation: the policy function (numpy obs -> numpy action) that is evaluated; it may
        have `observe_done(done)`, called after each evaluation step (HAAR: the hierarchy)."""

    def policy_card(self) -> dict[str, Any]:
        """At export: entries merged into policy.json (a policy that is not a plain tanh-Gaussian actor
        says so, with what it needs at act time)."""

    def state_dict(self) -> dict[str, Any]:
        """At every checkpoint: networks, optimisers, temperatures, counters, collection state and the
        learner's own generators (tensors, numbers, lists, dicts: loadable with weights_only)."""

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """On resume, before collection continues: restore exactly what `state_dict` saved."""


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
