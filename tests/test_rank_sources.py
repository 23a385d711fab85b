"""`cuprl rank-sources` and cuprl.analysis.rank_sources on the PointGoal toy task: a source known to be good
(go-to-goal) ranks above one known to be useless (a constant push into a corner), the report's files and
columns, the disagreement warning on a constructed case, and one line per bad input."""

import csv
import math

import pytest
from doubles import ConstSource

from cuprl.analysis import rank_sources as rs
from cuprl.cli.main import main
from cuprl.config import CUPConfig, SACConfig, TrainConfig
from cuprl.errors import CuprlError
from cuprl.sources.toy import GoToGoalSource

TOY = "cuprl/PointGoal-v0"


def toy_base() -> TrainConfig:
    """A CUP run small enough for a test: KL from step 300 of 600, tiny networks."""
    return TrainConfig(task=TOY, algo="cup", num_envs=1, random_steps=200, torch_threads=1,
                       sac=SACConfig(hidden=(32, 32), batch_size=64), cup=CUPConfig(kl_start=300))


def toy_sources():
    return [ConstSource([-2.0, -2.0], [-1.0, -1.0], "corner"), GoToGoalSource()]


@pytest.fixture(scope="module")
def ranked(tmp_path_factory):
    out = tmp_path_factory.mktemp("rank")
    lines: list[str] = []
    ranking = rs.rank_sources(TOY, toy_sources(), out, episodes=4, steps=600, seed=1, base_config=toy_base(),
                              log=lines.append, progress=False, parallel=True)
    return ranking, out, lines


def _check_critic_view_against_the_run(ranking, out):
    """cup_select: each source's selection share in the short run's metrics.csv, averaged over the last quarter
    of the rows after the KL start (the shares of sources and target sum to 1); cup_ea: the mean of its column
    in ea_along_episode.csv; action_distance: mean over the states the source visits alone (the same
    evaluation episodes, replayed) of the RMS per action dim of tanh(source mean) - tanh(run's final mean)."""
    import numpy as np
    import torch

    from cuprl.policies.export import load_policy

    with (out / "cup_run" / "metrics.csv").open() as f:
        logged = [r for r in csv.DictReader(f) if r.get("cup/select/target")]
    after = [r for r in logged if float(r["step"]) > toy_base().cup.kl_start]
    last = after[-max(1, math.ceil(len(after) * rs.LAST_FRACTION)):]
    assert last and sum(ranking.cup.select.values()) == pytest.approx(1.0)
    with (out / "ea_along_episode.csv").open() as f:
        episode = list(csv.DictReader(f))
    actor, _ = load_policy(out / "cup_run")
    by_name = {s.name: s for s in toy_sources()}
    assert sorted(by_name) == sorted(r.source for r in ranking.rows)
    for r in ranking.rows:
        src = by_name[r.source]
        assert r.cup_select == pytest.approx(np.mean([float(x[f"cup/select/{r.source}"]) for x in last])), r.source
        assert r.cup_ea == pytest.approx(np.mean([float(x[f"ea/{r.source}"]) for x in episode])), r.source
        states = rs.act_alone(src, TOY, 1, 4, record_states=True).states
        with torch.no_grad():
            mine = np.tanh(src.distribution(torch.as_tensor(states))[0].double().numpy())
            theirs = np.tanh(actor(torch.as_tensor(states))[0].double().numpy())
        assert r.action_distance == pytest.approx(np.sqrt(((mine - theirs) ** 2).mean(1)).mean(), rel=1e-5), r.source


def test_good_source_ranks_first_and_the_report_is_written(ranked):
    ranking, out, lines = ranked
    first, last = ranking.rows
    assert (first.source, first.rank_alone, last.source) == ("go-to-goal", 1, "corner")
    assert first.success_alone == 1.0 and last.success_alone == 0.0
    assert first.return_alone > last.return_alone and math.isfinite(first.return_sampled)
    # the critic's view and the distance from the short run's policy, recomputed from the run's own files
    _check_critic_view_against_the_run(ranking, out)
    assert ranking.target_alone is not None and ranking.recommendation.startswith("reuse go-to-goal")
    with (out / "ranking.csv").open() as f:
        reader = csv.DictReader(f)
        table = list(reader)
    assert tuple(reader.fieldnames[:5]) == ("source", "success_alone", "return_alone", "cup_select", "cup_ea")
    assert [r["source"] for r in table] == ["go-to-goal", "corner"]
    assert (out / "rank_sources.png").stat().st_size > 0 and (out / "ranking.json").exists()
    assert (out / "cup_run" / "metrics.csv").exists() and any("short CUP run" in line for line in lines)


def test_an_existing_run_directory_gives_the_same_critic_view(ranked):
    ranking, out, _ = ranked
    again = rs.rank_sources(TOY, toy_sources(), None, episodes=4, seed=1, run_dir=out / "cup_run", parallel=False)
    assert [(r.source, r.cup_select, r.success_alone) for r in again.rows] == [
        (r.source, r.cup_select, r.success_alone) for r in ranking.rows]


def test_steps_zero_leaves_the_critic_columns_empty():
    ranking = rs.rank_sources(TOY, toy_sources(), None, episodes=2, steps=0, seed=1)
    assert ranking.rows[0].source == "go-to-goal" and ranking.cup is None
    assert all(math.isnan(r.cup_select) and math.isnan(r.action_distance) for r in ranking.rows)
    assert any("--steps 0" in n for n in ranking.notes) and ranking.disagreement is None


def row(source, success, ret, select, ea=0.0):
    return rs.SourceRow(source, success, ret, cup_select=select, cup_ea=ea)


def test_disagreement_warning_fires_when_the_critic_favours_a_poor_source():
    # push-back-v3 at 50k: push acts best alone, the critic picks reach on a third of the states
    rows = rs.assign_ranks([row("reach", 0.0, 4.0, 0.32), row("push", 0.15, 74.0, 0.11), row("pick", 0.0, 4.4, 0.01)])
    warning = rs.disagreement(rows)
    assert warning and "push acts best alone" in warning and "picks reach most" in warning
    assert "reach" in rs.recommend(rows, None, warning) and rs.recommend(rows, None, warning).startswith("reuse push")
    # before the critic picks any source, its EA still orders them
    rows = rs.assign_ranks([row("reach", 0.0, 4.0, 0.0, -0.2), row("push", 0.15, 74.0, 0.0, -0.4)])
    assert "expected advantages rank reach first" in rs.disagreement(rows)
    # no source succeeds at all (peg-insert-side-v3): the recommendation says so, and still names the favourite
    rows = rs.assign_ranks([row("reach", 0.0, 5.0, 0.0, -0.33), row("push", 0.0, 25.0, 0.0, -0.52)])
    text = rs.recommend(rows, None, rs.disagreement(rows))
    assert text.startswith("no source succeeds alone") and "leave reach out" in text
    # EAs within EA_MARGIN of each other (hammer-v3's short run) are no preference
    rows = rs.assign_ranks([row("reach", 0.9, 259.0, 0.0, -0.748), row("pick", 0.1, 153.0, 0.0, -0.747)])
    assert rs.disagreement(rows) is None and "cannot tell the sources apart" in rs.recommend(rows, None, None)
    # the critic's favourite acts about as well alone as the best (push-wall-v3's push and pick-place)
    rows = rs.assign_ranks([row("pick", 0.1, 1749.0, 0.015), row("push", 0.1, 1625.0, 0.040)])
    assert rs.disagreement(rows) is None and "about as well alone" in rs.recommend(rows, None, None)
    # agreement, a tie for best alone, or no critic evidence: no warning
    assert rs.disagreement(rs.assign_ranks([row("a", 0.5, 10.0, 0.3), row("b", 0.0, 1.0, 0.1)])) is None
    assert rs.disagreement(rs.assign_ranks([row("a", 0.0, 0.0, 0.0), row("b", 0.0, 0.0, 0.3)])) is None
    assert rs.disagreement([row("a", 0.5, 10.0, math.nan), row("b", 0.0, 1.0, math.nan)]) is None


def test_last_part_of_the_selection_averages_rows_after_the_kl_start():
    history = [{"step": s, "a": s / 100} for s in (10, 20, 30, 40, 50, 60, 70, 80, 90)]
    assert [h["step"] for h in rs.last_part(history, 10)] == [80, 90]  # 8 rows after 10: the last 25%
    assert rs.last_part(history, 90) == []


def test_library_errors_are_one_line(tmp_path):
    cases = [
        (dict(target="no-such-task-v3"), "unknown task"),
        (dict(sources=[ConstSource([0.0, 0.0], [0.0, 0.0], "wide", observation_dim=5)]), "observation dim 5"),
        (dict(sources=["zoo:reach-v3"]), "does not match"),
        (dict(run_dir=tmp_path / "missing"), "no such directory"),
        (dict(run_dir=tmp_path), "not a cuprl run directory"),
        (dict(steps=250), "the critic will not have scored anything"),
    ]
    for kwargs, expected in cases:
        args = {"target": TOY, "sources": toy_sources(), "out": None, "episodes": 1, "steps": 0,
                "base_config": toy_base(), **kwargs}
        with pytest.raises(CuprlError) as e:
            rs.rank_sources(**args)
        assert expected in str(e.value) and "\n" not in str(e.value), (kwargs, str(e.value))


def test_cli_bad_input_one_line_each(tmp_path, capsys):
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text("{not json")
    cases = [
        (["--target", "push-bak-v3"], "unknown task 'push-bak-v3'"),
        (["--target", TOY, "--steps", "0"], "observation dim 39 does not match the target env's 4"),
        (["--target", TOY, "--run-dir", str(tmp_path / "bad")], "is not valid JSON"),
        (["--target", TOY, "--sources", "random:1", "--steps", "5000"],
         "--steps 5000 does not pass the CUP KL start (10000 env steps): the critic will not have scored anything"),
        (["--target", TOY, "--steps", "100", "--run-dir", str(tmp_path)], "not both"),
    ]
    for extra, expected in cases:
        assert main(["rank-sources", "--out", str(tmp_path / "o"), *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert expected in err and len(err.splitlines()) == 1, (extra, err)


def test_cli_defaults_are_the_library_defaults():
    from cuprl.cli import rank_cmd

    assert rank_cmd.DEFAULT_SOURCES.split(",") == list(rs.DEFAULT_SOURCES)
    assert (rank_cmd.DEFAULT_EPISODES, rank_cmd.DEFAULT_STEPS) == (rs.DEFAULT_EPISODES, rs.DEFAULT_STEPS)


def test_cli_prints_the_table_and_the_recommendation(tmp_path, capsys):
    assert main(["rank-sources", "--target", TOY, "--sources", "random:1,random:2", "--steps", "0",
                 "--episodes", "2", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "random1" in printed and "recommendation:" in printed
    assert (tmp_path / "ranking.csv").exists()
