"""Apply each one-line mutation to an exported copy of the repository, run the new test and the old one (from
commit 28097d1, as tests/old_*.py in the copy), and restore the file. Never touches the checkout you work in.

    export MUT_ROOT=$(mktemp -d) && git archive HEAD | tar -x -C $MUT_ROOT
    for t in test_cli_errors test_precision test_cup_exact test_group test_cup_math test_rank_sources \\
             test_sweep_packing; do git show 28097d1:tests/$t.py > $MUT_ROOT/tests/old_$t.py; done
    python benchmarks/results/test_power/run_mutations.py [INDEX ...]
"""
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(os.environ["MUT_ROOT"])  # the exported copy, never the working checkout
MUTATIONS = [
    ("test_cli_errors.py::test_spec_help_names_exactly_the_kinds_that_are_accepted",
     "old_test_cli_errors.py::test_spec_help_copy_matches",
     "src/cuprl/sources/zoo.py", 'SPEC_HELP = ("zoo:TASK, zoo-sac:TASK, zoo-rl:TASK,',
     'SPEC_HELP = ("zoo:TASK, zoo-rl:TASK,'),
    ("test_cli_errors.py::test_spec_help_names_exactly_the_kinds_that_are_accepted",
     "old_test_cli_errors.py::test_spec_help_copy_matches",
     "src/cuprl/cli/sources_cmd.py", 'if kind.startswith("zoo-") and re.search', 'if False and re.search'),
    ("test_precision.py::test_real_probe_on_this_machine",
     "old_test_precision.py::test_real_probe_on_this_machine",
     "src/cuprl/precision.py", "    if amx or avx512_bf16:\n", "    if True:\n"),
    ("test_cup_exact.py::test_regularizer_exact_value_on_the_hand_made_case",
     "old_test_cup_exact.py::test_regularizer_exact_value_on_the_hand_made_case",
     "src/cuprl/learners/cup.py", "self.cup.num_samples, self.cup.critic_reduce, self.cup.score_log_prob, generator,",
     'self.cup.num_samples, self.cup.critic_reduce, "tanh", generator,'),
    ("test_group.py::test_runs_do_not_leak_into_each_other",
     "old_test_group.py::test_runs_do_not_leak_into_each_other",
     "src/cuprl/learners/grouped.py",
     "        info = self.critic_step(batch)\n        info.update(",  # GroupSAC.update's first line
     "        return {}\n        info.update("),
    ("test_cup_math.py::test_authors_kl_is_their_formula_by_hand",
     "old_test_cup_math.py::test_authors_kl_differs_from_the_true_kl",
     "src/cuprl/learners/cup.py", "    return per_dim.mean(-1) / num_candidates",
     "    return per_dim.sum(-1) / num_candidates"),
    ("test_rank_sources.py::test_good_source_ranks_first_and_the_report_is_written",
     "old_test_rank_sources.py::test_good_source_ranks_first_and_the_report_is_written",
     "src/cuprl/analysis/rank_sources.py", "(torch.tanh(mean) - torch.tanh(ref_mean)).pow(2).mean(-1).sqrt().mean()",
     "(torch.tanh(mean) - torch.tanh(ref_mean)).pow(2).sum(-1).sqrt().mean()"),
    ("test_sweep_packing.py::test_the_group_size_probe_times_the_runs_shapes",
     "old_test_sweep_packing.py::test_the_group_size_probe_times_the_runs_shapes",
     "src/cuprl/training/group.py", "tuple(cfg.sac.hidden), cfg.sac.batch_size,", "tuple(cfg.sac.hidden), 64,"),
]
env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
only = set(sys.argv[1:])
for i, (new, old, path, before, after) in enumerate(MUTATIONS):
    if only and str(i) not in only:
        continue
    f = ROOT / path
    text = f.read_text()
    assert text.count(before) == 1, (path, before)
    f.write_text(text.replace(before, after))
    try:
        print(f"=== mutation {i}: {path}: {before.strip()!r} -> {after.strip()!r}", flush=True)
        for label, node in (("new", new), ("old", old)):
            r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-n", "0",
                                f"tests/{node}"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
            lines = r.stdout.splitlines()
            errors = [line for line in lines if line.startswith("E ")][:3]
            print(f"  {label} test {node}: rc={r.returncode} :: {lines[-1] if lines else r.stderr[-300:]}")
            for line in errors:
                print("     ", line[:220])
    finally:
        f.write_text(text)
        assert f.read_text() == text
