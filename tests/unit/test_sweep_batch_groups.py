"""Which runs of a sweep share a batch (deviation 103): runs of one layout (scenarios equal but for seed and
disturbances), at most ``batch`` a batch, split over the workers under auto; the rest a process each."""
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "system"))
from small_scenarios import small_hybrid  # noqa: E402

from taichi_cov.protocol.disturbances import GustDisturbance  # noqa: E402
from taichi_cov.studies.batch import AUTO_BATCH, batch_groups, layout_of  # noqa: E402


def _seeds(n, **top):
    base = small_hybrid(**top)
    return [base.with_overrides(seed=s) for s in range(n)]


def test_runs_that_differ_only_in_seed_or_disturbances_share_a_layout():
    a, b = _seeds(2)
    gusty = dataclasses.replace(a, disturbances=dataclasses.replace(a.disturbances, gust=GustDisturbance(sigma=0.2)))
    assert layout_of(a) == layout_of(b) == layout_of(gusty)
    assert layout_of(a) != layout_of(a.with_overrides(c_star=4.0))
    assert layout_of(a.with_overrides(decay_rate=0.01)) is None  # one field clock: never shared
    assert layout_of(a.with_overrides(call_time_limit=5.0)) is None  # a watchdog per run: a process each


def test_seeds_of_one_layout_are_one_batch_and_other_points_are_batches_of_their_own():
    runs = _seeds(3) + [sc.with_overrides(c_star=4.0) for sc in _seeds(2)]
    assert batch_groups(runs, None, workers=1) == [[0, 1, 2], [3, 4]]
    assert batch_groups(runs, 2, workers=1) == [[0, 1], [2], [3, 4]]
    assert batch_groups(runs, 1, workers=1) == [[0], [1], [2], [3], [4]]


def test_auto_splits_a_group_evenly_over_the_workers_and_caps_a_batch():
    assert batch_groups(_seeds(8), None, workers=2) == [[0, 1, 2, 3], [4, 5, 6, 7]]
    assert batch_groups(_seeds(2), None, workers=2) == [[0], [1]]  # two workers: a process each, as before
    many = batch_groups(_seeds(AUTO_BATCH + 3), None, workers=1)
    assert [len(t) for t in many] == [AUTO_BATCH, 3]


def test_a_run_with_information_decay_keeps_a_process_of_its_own():
    runs = [sc.with_overrides(decay_rate=0.01) for sc in _seeds(3)]
    assert batch_groups(runs, None, workers=1) == [[0], [1], [2]]
