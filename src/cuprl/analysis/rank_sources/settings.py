"""rank-sources' defaults, bounds and margins: the numbers every part of the report shares."""

from __future__ import annotations

from collections.abc import Callable

DEFAULT_SOURCES = ("zoo:reach-v3", "zoo:push-v3", "zoo:pick-place-v3")
DEFAULT_EPISODES = 10
"""fresh-goal episodes per source and action mode (a default call must fit in 5 minutes on 2 cores)"""
DEFAULT_STEPS = 12_000
"""env steps of the short CUP run: the cpu preset's 10k before the KL starts, then 2k of scoring"""
LAST_FRACTION = 0.25
"""the part of the rows after the KL start (the latest ones) that the selection share averages"""
SELECT_MARGIN = 0.02
"""selection shares closer than this (2% of the states) do not make one source the critic's favourite"""
EA_MARGIN = 0.10
"""nor do mean EAs closer than this fraction of the larger magnitude"""
ALONE_SUCCESS_MARGIN = 0.2
ALONE_RETURN_MARGIN = 0.5
"""a source is clearly worse alone than the best one when its success is lower by ALONE_SUCCESS_MARGIN (2 of 10
episodes) or its return by more than ALONE_RETURN_MARGIN of the best's magnitude; closer is within the noise of
a few episodes (push-wall-v3's push and pick-place swap places between 10 and 20 episodes)"""
SHORT_RUN_BUFFER = 100_000
"""replay capacity of the short CUP run"""
SAMPLE_TAG = 11
"""derive_seed tag of the sampled-action generator (1-8 are the trainers', cuprl.training.skeleton)"""
CSV_COLUMNS = ("source", "success_alone", "return_alone", "cup_select", "cup_ea", "success_sampled",
               "return_sampled", "action_distance", "rank_alone", "rank_cup")

Log = Callable[[str], None]


MAX_EPISODES = 1000
"""the most fresh-goal episodes per source and action mode (the defaults' 10 take about a minute)"""
MAX_STEPS = 200_000
"""the most env steps of the short CUP run (the default 12k take about 3 min on 2 cores; a longer run is
trained with `cuprl train` and ranked from with --run-dir)"""
