"""Every hyper-parameter of a run, as dataclasses that tyro turns into CLI options.

Two presets fill the defaults; any field can still be overridden on the command line:
- `paper`: the paper's Table (Appendix "Hyper-Parameter Details") and the authors' code (docs/design.md).
- `cpu`: a smaller setting chosen by learning per wall-clock second on a 2-core CPU
  (benchmarks/results/preset_learning/).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

from cuprl.registry import AlgoName


@dataclass
class SACConfig:
    """Soft Actor-Critic (Haarnoja et al. 2018), as in the paper's Eq. (3)."""

    hidden: tuple[int, ...] = (256, 256)
    """hidden layer widths of actor and critics"""
    batch_size: int = 256
    """transitions per gradient step"""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor"""
    critic_lr: float = 3e-4
    """Adam learning rate of the two critics"""
    alpha_lr: float = 3e-4
    """Adam learning rate of the temperature"""
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """target network Polyak rate"""
    init_temperature: float = 1.0
    """initial entropy temperature alpha"""
    target_entropy: float | None = None
    """None means -|A| (the SAC default the paper uses)"""
    log_std_min: float = -20.0
    """lower clamp of the actor's pre-tanh log-std"""
    log_std_max: float = 2.0
    """upper clamp of the actor's pre-tanh log-std"""
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    """bf16 runs network forward/backward under torch.autocast, losses in fp32; auto: bf16 only where this
    machine has bf16 instructions and a timing of the run's shapes shows it faster (cuprl.precision)"""


@dataclass
class CUPConfig:
    """CUP's additions (paper Sec. 3 and Appendix "Additional Implementation Details")."""

    beta1: float = 30.0
    """Eq. (12) scale of the KL weight"""
    beta2: float = 3e-3
    """Eq. (12) clip: the weight is at most beta1 * beta2 * |V(s)|"""
    num_samples: int = 3
    """actions sampled per candidate to estimate its expected soft Q (appendix: 3)"""
    critic_reduce: Literal["max", "min", "mean"] = "max"
    """how the two target-critic heads are combined when scoring candidates (appendix: max)"""
    kl_start: int = 500_000
    """env transitions before the KL term is added (paper table: 500k; authors' code: 150k)"""
    kl_form: Literal["exact", "authors"] = "exact"
    """exact: closed-form KL of the pre-tanh Gaussians summed over dims; authors: their code's formula"""
    guided_exploration: float = 0.0
    """beyond the paper (QMP/IOB idea): probability of acting with the guidance policy's sample"""
    score_precision: Literal["auto", "fp32", "bf16"] = "auto"
    """precision of the candidate-scoring critic pass (forward only, the bulk of CUP's extra cost); auto: bf16 only
    where this machine runs it faster (cuprl.precision; 20-30x SLOWER on CPUs without AMX/AVX512-BF16). bf16
    picks the same guidance as fp32 as often as fp32 agrees with itself on fresh samples
    (benchmarks/results/score_precision)"""
    score_log_prob: Literal["tanh", "gaussian"] = "tanh"
    """log pi in Eq. (7)'s score: tanh = exact tanh-Gaussian (the paper); gaussian = pre-tanh density without
    the tanh term, as the authors' code scores sources (docs/design.md)"""
    preview_every: int = 100
    """before --cup.kl-start, score every N-th update's batch for the logged selection columns only (0: never);
    its own noise, so training is identical whatever N is"""


@dataclass
class MultipolarConfig:
    """MULTIPOLAR (Barekatain et al. 2021) on SAC; see cuprl.learners.multipolar and docs/baselines.md."""

    aggregation: Literal["action", "pretanh", "original"] = "action"
    """how (1/K) sum_k W_k a_k enters the tanh-Gaussian: action = atanh(clip(aggregate)) + residual (the
    aggregate IS the deterministic action at zero residual); pretanh = aggregate the sources' pre-tanh means;
    original = the authors' code (aggregate of tanh-squashed actions used as the pre-tanh mean: squashed twice)"""
    action_clip: float = 0.999
    """aggregation=action: |aggregate| is clipped to this before atanh (atanh(0.999) = 3.8)"""


@dataclass
class PTFConfig:
    """PTF (Yang et al. 2020) on SAC; defaults from the authors' continuous-control (Reacher) command and
    the CUP authors' Meta-World command (see cuprl.learners.ptf and docs/baselines.md)."""

    option_hidden: tuple[int, ...] = (20,)
    """hidden widths of the option network (option_layer_1 = 20)"""
    option_lr: float = 1e-3
    """Adam step of the option-value loss (learning_rate_o)"""
    termination_lr: float = 1e-3
    """Adam step of the termination loss (learning_rate_t)"""
    option_batch_size: int = 16
    """transitions per option-network update (option_batch_size); the first rows of the SAC batch"""
    target_update_every: int = 1000
    """option updates between hard copies into the target option network (replace_target_iter)"""
    grad_clip: float = 10.0
    """per-tensor gradient-norm clip of the option network (clip_value)"""
    option_start: int = 10_000
    """env transitions before the option network learns and epsilon starts to fall (learning_step)"""
    eps_start: float = 1.0
    """exploration probability of the epsilon-greedy option choice at the start (1 - start_greedy)"""
    eps_end: float = 0.05
    """final exploration probability (1 - e_greedy, e_greedy = 0.95)"""
    eps_anneal_steps: int = 47_500
    """env transitions over which epsilon falls linearly (0.95 / 1e-2 per episode = 95 episodes of 500 steps)"""
    xi: float | None = None
    """termination margin; None is the authors' default: 0.8 * (best - second best option value) at s'"""
    c1: float = 0.001
    """imitation weight scale (c1; the authors' Reacher and the CUP authors' Meta-World commands)"""
    c3: float = 1e-6
    """imitation decay per env transition: weight = c1 * (0.5 + 0.5 * tanh(3 - c3 * t)) (c3 = 5e-4 per episode
    in the authors' code = 1e-6 per transition with 500-step episodes)"""
    imitation_option: Literal["stored", "greedy"] = "stored"
    """which source the actor imitates at a replayed state: the option active when it was collected, or the
    option network's current greedy choice there"""
    double_q: bool = True
    """max over options at s' evaluated as Qbar(s', argmax_o Q(s', o)) (the authors' code) instead of max Qbar"""


@dataclass
class HAARConfig:
    """HAAR (Li et al. 2019), off-policy: a discrete-SAC high level over {sources + one SAC low level};
    see cuprl.learners.haar and docs/baselines.md."""

    option_every: int = 10
    """k: env steps between high-level option choices (HAAR: 10-25 steps for 500-step episodes; 10 divides 500)"""
    high_hidden: tuple[int, ...] | None = None
    """hidden widths of the high-level Q network (two heads); None: the same as --sac.hidden"""
    high_lr: float = 3e-4
    """Adam step of the high-level Q loss (the paper table's 3e-4 for all networks)"""
    high_alpha_lr: float = 3e-4
    """Adam step of the high-level temperature"""
    high_init_temperature: float = 1.0
    """initial temperature of the high-level Boltzmann policy softmax(Q_high / alpha_high)"""
    high_target_entropy_ratio: float = 0.5
    """high-level target entropy = ratio * log(number of options) (discrete SAC uses 0.98: about uniform)"""
    high_learn_temperature: bool = True
    """learn alpha_high toward the target entropy; false keeps it at --haar.high-init-temperature"""
    low_level_data: Literal["own", "all"] = "own"
    """transitions the low-level critic learns from: own = only those it acted in (HAAR: a skill learns from its
    own windows); all = every transition, with the auxiliary reward of the option that acted"""
    env_reward_weight: float = 0.0
    """low-level reward = r_aux + this * env reward (HAAR: auxiliary reward only, 0)"""

    def __post_init__(self) -> None:
        if self.high_hidden is not None:  # a list from config.json
            self.high_hidden = tuple(self.high_hidden)


@dataclass
class MAMBAConfig:
    """MAMBA (Cheng et al. 2020), on-policy; docs/baselines.md. Fields owned by learners/mamba.py."""

    lam: float = 0.9
    """lambda of the max-baseline advantage (paper and code: 0.9)"""
    gamma: float = 0.99
    """discount of the advantage and of the sources' value functions (code: 1.0 with horizon 1000)"""
    batch_steps: int = 4_000
    """env transitions (roll-ins and roll-outs) collected per iteration (code: 8 rollouts of <= 1000 steps)"""
    policy_hidden: tuple[int, ...] = (128, 128)
    """hidden widths of the learner's TanhGaussianActor (code: policy_units (128, 128))"""
    value_hidden: tuple[int, ...] = (256, 256)
    """hidden widths of each source's value function V_k (code: value_units (256, 256))"""
    init_log_std: float = -1.0
    """initial log-std of the learner (code: init_lstd -1)"""
    policy_lr: float = 3e-4
    """Adam learning rate of the PPO epochs (code: 1e-3 for one vanilla-PG Adam step per iteration)"""
    ppo_epochs: int = 10
    """passes over each batch; 1 epoch with minibatch >= batch is one vanilla policy-gradient step"""
    minibatch: int = 500
    """transitions per PPO minibatch"""
    clip: float = 0.2
    """PPO ratio clip epsilon"""
    normalize_advantage: bool = True
    """standardise the advantages of each batch"""
    value_lr: float = 1e-3
    """Adam learning rate of the sources' value functions V_k"""
    value_updates: int = 200
    """minibatch gradient steps per V_k per iteration, on that source's roll-out buffer"""
    value_batch: int = 256
    """states per V_k gradient step"""
    value_buffer_steps: int = 50_000
    """roll-out states kept per source for its V_k (code: the last 100 iterations' roll-outs)"""

    def __post_init__(self) -> None:
        self.policy_hidden, self.value_hidden = tuple(self.policy_hidden), tuple(self.value_hidden)


@dataclass
class TrainConfig:
    """One training run of any method (`algo`) on one task."""

    task: str = "push-wall-v3"
    """Meta-World v3 task name (push-wall-v3) or any Gymnasium id with a Box action space"""
    algo: AlgoName = "sac"
    """sac; cup; or the baselines multipolar, ptf, haar, mamba (cuprl.registry); all but sac need --sources"""
    preset: Literal["cpu", "paper"] = "cpu"
    """defaults to start from: cpu (2-core machines, docs) or paper (the paper's table and the authors' code; GPUs)"""
    steps: int = 200_000
    """total environment transitions"""
    seed: int = 0
    """seeds python, numpy, torch, every env copy, the replay sampling and the random actions"""
    run_dir: str | None = None
    """where the run is written (None: runs/TASK-ALGO-sSEED)"""
    resume: bool = False
    """continue from the run directory's latest checkpoint"""
    device: str = "cpu"
    """torch device: cpu, cuda, cuda:1, ..."""
    sources: tuple[str, ...] = ()
    """source specs, comma- or space-separated: zoo:TASK, scripted:TASK[:STD], random[:SEED], or a path"""
    num_envs: int = 1
    """env copies stepped together, each with its own seed"""
    updates_per_iteration: int = 1
    """gradient steps after each step of all env copies (paper: 1 per 10 transitions)"""
    random_steps: int = 5_000
    """transitions of uniform-random actions before the policy acts (paper: 50k)"""
    catch_up_updates: int = 0
    """gradient updates run at once when the random phase ends, before the policy's first update of the loop
    (the authors' code runs init_steps of them; not in the paper; docs/design.md). 0: none"""
    buffer_size: int = 1_000_000
    """replay capacity in transitions (at least --sac.batch-size)"""
    eval_every: int = 10_000
    """transitions between evaluations (and checkpoints)"""
    eval_episodes: int = 10
    """deterministic episodes per evaluation, fresh goals; success = info['success'] at any step"""
    checkpoint_every: int | None = None
    """transitions between checkpoints; None means at every evaluation"""
    source_mean_limit: float | None = 3.0
    """clamp every source's pre-tanh means to +-this for every method that reuses sources (tanh(3) = 0.995);
    None keeps them raw (docs/design.md)"""
    fixed_goals: bool = False
    """use Meta-World MT1's 50 pre-drawn goals instead of fresh goals every episode"""
    torch_threads: int | None = None
    """torch intra-op threads; None leaves torch's default"""
    compile: Literal["auto", "on", "off"] = "auto"
    """torch.compile the update: on / off; auto: only where this machine measured it faster end to end for the
    run's budget, compilation included (cuprl.learners.compiled; eager on the AVX2 CPUs measured so far)"""
    progress: bool = True
    """show a live progress bar"""
    sac: SACConfig = field(default_factory=SACConfig)
    cup: CUPConfig = field(default_factory=CUPConfig)
    multipolar: MultipolarConfig = field(default_factory=MultipolarConfig)
    ptf: PTFConfig = field(default_factory=PTFConfig)
    haar: HAARConfig = field(default_factory=HAARConfig)
    mamba: MAMBAConfig = field(default_factory=MAMBAConfig)

    def source_specs(self) -> list[str]:
        return [s for item in self.sources for s in item.split(",") if s.strip()]


def preset(name: str, algo: str = "sac") -> TrainConfig:
    """Defaults of a named preset (`cpu` or `paper`)."""
    if name == "paper":
        return TrainConfig(
            algo=algo,  # type: ignore[arg-type]
            preset="paper",
            # The paper's table gives no total budget; 2M transitions is cuprl's choice. The authors' config
            # (config/experiment/metaworld.yaml) has num_train_steps 1,000,000 loop steps of 10 env copies.
            steps=2_000_000,
            num_envs=10,
            updates_per_iteration=1,
            random_steps=50_000,
            eval_every=50_000,
            # The authors' code (mtrl/experiment/multitask.py) runs init_steps = 5,000 updates at once when its
            # 5,000 random loop steps (50k transitions) end: the updates 1-per-10-transitions would have made
            # during the random phase. The paper does not mention it; the paper preset follows their code.
            catch_up_updates=5_000,
            sac=SACConfig(hidden=(400, 400, 400), batch_size=1280),
            cup=CUPConfig(kl_start=500_000),
        )
    if name == "cpu":
        return TrainConfig(
            algo=algo,  # type: ignore[arg-type]
            preset="cpu",
            steps=200_000,
            # Two env copies and one update per iteration = 0.5 updates per transition, chosen by learning
            # per wall-clock on reach-v3 (benchmarks/results/preset_learning/): the same success per env step
            # as 1 update per transition (3 seeds each), at twice the env steps per second.
            num_envs=2,
            updates_per_iteration=1,
            random_steps=5_000,
            eval_every=10_000,
            torch_threads=1,  # two runs side by side, one per core; 2 threads contend badly (docs/design.md)
            # Initial temperature 0.1 for every method (the paper's table says only "learned"; the authors' code
            # and the paper preset start it at 1.0): at 1.0 the -alpha log pi term of
            # Eq. 7 keeps the narrow sources from ever being chosen in a short run (selection_study), and the
            # search on hammer-v3 found no setting of it that SAC or CUP learns better with at 20k steps
            # (benchmarks/results/preset_search/).
            sac=SACConfig(hidden=(256, 256), batch_size=256, init_temperature=0.1),
            cup=CUPConfig(kl_start=10_000),
        )
    raise ValueError(f"unknown preset {name!r}; choose cpu or paper")


PRESETS = ("cpu", "paper")


def to_dict(cfg: TrainConfig) -> dict:
    return dataclasses.asdict(cfg)


def from_dict(d: dict) -> TrainConfig:
    d = dict(d)
    sac_d, cup_d = d.pop("sac", {}), dict(d.pop("cup", {}))
    if "source_mean_limit" in cup_d:  # configs from before the limit was shared by every method
        limit = cup_d.pop("source_mean_limit")
        d.setdefault("source_mean_limit", limit)
    sac = SACConfig(**{**sac_d, "hidden": tuple(sac_d.get("hidden", SACConfig().hidden))})
    cup = CUPConfig(**cup_d)
    # configs written before the baselines existed have no such sections: their defaults apply
    multipolar = MultipolarConfig(**d.pop("multipolar", {}))
    ptf_d = d.pop("ptf", {})
    ptf = PTFConfig(**{**ptf_d, "option_hidden": tuple(ptf_d.get("option_hidden", PTFConfig().option_hidden))})
    haar = HAARConfig(**d.pop("haar", {}))
    mamba = MAMBAConfig(**d.pop("mamba", {}))
    d["sources"] = tuple(d.get("sources", ()))
    return TrainConfig(**d, sac=sac, cup=cup, multipolar=multipolar, ptf=ptf, haar=haar, mamba=mamba)
