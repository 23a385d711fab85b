"""The recommendation: the critic's clear favourite, the warning when it acts clearly worse alone than
the best source, and the one-line verdict."""

from __future__ import annotations

from cuprl.analysis.rank_sources.alone import AloneResult
from cuprl.analysis.rank_sources.ranking import SourceRow, _finite, alone_key
from cuprl.analysis.rank_sources.settings import ALONE_RETURN_MARGIN, ALONE_SUCCESS_MARGIN, EA_MARGIN, SELECT_MARGIN


def critic_favourite(rows: list[SourceRow]) -> SourceRow | None:
    """The source CUP's critic clearly ranks first, or None (no evidence, or no clear first).

    Clearly: picked on SELECT_MARGIN more of the states than any other source; or, among the sources
    whose shares are that close (a short run's are all 0), a mean EA above the runner-up's by more than
    EA_MARGIN of the larger magnitude. The margins keep noise from being read as a preference (hammer-v3's
    short run had EAs of -0.747, -0.748 and -0.751); they are round numbers, not tuned."""
    if not rows or not all(_finite(r.cup_select) for r in rows):
        return None
    by_select = sorted(rows, key=lambda r: r.cup_select, reverse=True)
    top = by_select[0]
    if top.cup_select > 0 and (len(rows) == 1 or top.cup_select - by_select[1].cup_select >= SELECT_MARGIN):
        return top
    close = sorted((r for r in rows if top.cup_select - r.cup_select < SELECT_MARGIN and _finite(r.cup_ea)),
                   key=lambda r: r.cup_ea, reverse=True)
    if len(close) < 2:
        return close[0] if close else None
    a, b = close[0].cup_ea, close[1].cup_ea
    return close[0] if a - b > EA_MARGIN * max(abs(a), abs(b)) else None


def _critic_view(favourite: SourceRow, other: SourceRow) -> str:
    ea = (f"its expected advantages rank {favourite.source} first (mean EA {favourite.cup_ea:+.3f}; "
          f"{other.source}: {other.cup_ea:+.3f})")
    if favourite.cup_select - other.cup_select >= SELECT_MARGIN:
        return (f"CUP's critic picks {favourite.source} most ({favourite.cup_select:.0%} of states; "
                f"{other.source}: {other.cup_select:.0%})")
    if favourite.cup_select < SELECT_MARGIN:
        return f"CUP's critic picks (almost) no source yet (the target on nearly every state), and {ea}"
    return (f"CUP's critic picks {favourite.source} and {other.source} about as often ({favourite.cup_select:.0%}, "
            f"{other.cup_select:.0%}), and {ea}")


def clearly_worse_alone(row: SourceRow, best: SourceRow) -> bool:
    """`row` acts clearly worse alone than `best` (the margins above), not just within a few episodes' noise."""
    s_row, s_best = alone_key(row)[0], alone_key(best)[0]
    return (s_best - s_row >= ALONE_SUCCESS_MARGIN - 1e-9
            or best.return_alone - row.return_alone > ALONE_RETURN_MARGIN * abs(best.return_alone))


def disagreement(rows: list[SourceRow]) -> str | None:
    """A warning when CUP's critic clearly favours a source that acts clearly worse alone than the best one.

    Nothing is said without CUP evidence, without a clear favourite (`critic_favourite`), or when the
    favourite acts about as well alone as the best (`clearly_worse_alone`)."""
    favourite = critic_favourite(rows)
    if favourite is None or len(rows) < 2:
        return None
    ranked = sorted(rows, key=alone_key, reverse=True)
    best = ranked[0]
    if favourite.source == best.source or not clearly_worse_alone(favourite, best):
        return None
    place = ranked.index(favourite) + 1
    return (f"the rankings disagree: {best.source} acts best alone ({_perf(best.success_alone, best.return_alone)}), "
            f"but {_critic_view(favourite, best)}; {favourite.source} is {_ordinal(place)} of {len(rows)} alone "
            f"({_perf(favourite.success_alone, favourite.return_alone)}), and CUP would pull the policy toward it "
            "(on push-back-v3 this cost CUP return against SAC)")


def _perf(success: float, ret: float) -> str:
    """`success 0.15, return 74`, or `return 74` for a task that reports no success (NaN)."""
    return (f"success {success:.2f}, " if _finite(success) else "") + f"return {ret:.0f}"


def _ordinal(n: int) -> str:
    return f"{n}{'th' if 10 <= n % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(n % 10, 'th')}"


def recommend(rows: list[SourceRow], target_alone: AloneResult | None, warning: str | None) -> str:
    """One line: which source to reuse first, and what to leave out or check."""
    ranked = sorted(rows, key=alone_key, reverse=True)
    best = ranked[0]
    how = f"{_perf(best.success_alone, best.return_alone)} alone"
    if target_alone is not None and alone_key(best) <= (
            target_alone.success_rate if _finite(target_alone.success_rate) else 0.0, target_alone.mean_return):
        return (f"no source acts better alone than the short run's own policy "
                f"({_perf(target_alone.success_rate, target_alone.mean_return)}; best source {best.source}: {how}): "
                "reusing these is unlikely to pay early; train SAC, or find a closer source")
    if len(ranked) > 1 and alone_key(ranked[1]) == alone_key(best):
        return (f"{best.source} and {ranked[1].source} do exactly as well alone ({how}); acting alone cannot "
                "tell them apart")
    favourite = critic_favourite(rows)
    if all(r.success_alone == 0 for r in rows):  # a task with a success flag, and not one success
        return (f"no source succeeds alone in any episode (best return: {best.source}, {best.return_alone:.0f}); "
                "reuse is unlikely to pay early: compare against SAC before a long CUP run"
                + (f", and leave {favourite.source} out: CUP's critic favours it but it acts worse alone"
                   if warning and favourite is not None else ""))
    if warning and favourite is not None:
        return (f"reuse {best.source} first ({how}); CUP's critic favours {favourite.source}, which acts worse "
                "alone: consider a CUP run without it, and compare against SAC before trusting CUP here")
    if favourite is not None and favourite.source == best.source:
        view = (f"CUP's critic picks it most ({best.cup_select:.0%} of states)" if best.cup_select >= SELECT_MARGIN
                else "CUP's critic's expected advantages rank it first, though it picks (almost) no source yet")
        return f"reuse {best.source}: best acting alone ({how}), and {view}"
    if favourite is not None:
        return (f"reuse {best.source} first ({how}); CUP's critic favours {favourite.source}, which acts about as "
                f"well alone ({_perf(favourite.success_alone, favourite.return_alone)})")
    if all(_finite(r.cup_select) for r in rows):
        return (f"reuse {best.source} first ({how}); CUP's critic cannot tell the sources apart yet (selection "
                "shares and expected advantages too close)")
    return f"reuse {best.source} first ({how})"
