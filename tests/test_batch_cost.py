"""edge_runtime.core.batch_cost: the batch cap from the measured cost of calls by size."""
import pytest

from edge_runtime.core.batch_cost import REPROBE_S, BatchCost


def call_cost(plants: int) -> float:
    """A batched model: a fixed part and a smaller part per plant (seconds)."""
    return 300e-6 + 50e-6 * plants


def settle(cost: BatchCost, budget: float, calls: int, t0: float = 0.0, dt: float = 1e-3) -> list[int]:
    sizes = []
    for i in range(calls):
        n = cost.cap(budget, t0 + i * dt)
        sizes.append(n)
        cost.observe(n, call_cost(n), t0 + i * dt)
    return sizes


def test_from_a_batch_of_one_the_cap_climbs_to_the_largest_size_within_budget():
    # the per-plant rule (budget / cost per plant of a batch-1 call: 625 / 350) would stay at 1 for good
    cost = BatchCost(256)
    cost.observe(1, call_cost(1), 0.0)
    sizes = settle(cost, 625e-6, 20)
    assert sizes[:4] == [2, 4, 8, 4] and set(sizes[3:]) == {4}  # 8 costs 700 us: tried once, not again
    assert all(call_cost(n) <= 625e-6 for n in sizes[3:])


def test_a_size_over_budget_is_tried_again_once_its_figure_is_old():
    cost = BatchCost(64)
    cost.observe(1, call_cost(1), 0.0)
    settle(cost, 625e-6, 10)
    assert cost.cap(625e-6, 0.5) == 4
    assert cost.cap(625e-6, REPROBE_S + 1.0) == 8  # the load may have gone
    cost.observe(8, 400e-6, REPROBE_S + 1.0)  # and it had: 8 now fits
    assert cost.cap(625e-6, REPROBE_S + 1.1) == 16


@pytest.mark.parametrize("max_batch, sizes", [(1, [1]), (3, [1, 2, 3]), (5, [1, 2, 4, 5]), (8, [1, 2, 4, 8])])
def test_buckets_are_powers_of_two_capped_at_max_batch(max_batch, sizes):
    cost = BatchCost(max_batch)
    assert cost.sizes == sizes and cost.cap(1e-3, 0.0) == max_batch  # nothing measured: --max-batch
    assert cost.bucket(max_batch) == max_batch and cost.bucket(1) == 1
    cost.observe(max_batch, 1.0, 0.0)  # far over any budget: back to the smallest bucket, probing upwards
    assert cost.cap(1e-3, 0.1) == (2 if max_batch > 1 else 1)


def test_a_bad_max_batch_is_refused():
    with pytest.raises(ValueError, match="max_batch"):
        BatchCost(0)


def test_behind_the_cap_takes_the_size_that_costs_least_per_plant():
    # a slower machine: 550 us for one plant, 700 for 4; within h/2 = 625 us only 2 fit, and 8
    # waiting plants at 2 a call take 4 x 600 = 2.4 ms: longer than the 1.25 ms until their next frames
    cost, budget, interval = BatchCost(256), 625e-6, 1.25e-3

    def slow(n):
        return 500e-6 + 50e-6 * n

    sizes = []
    for i in range(12):
        n = min(cost.cap(budget, i * 1e-3, waiting=8, interval_s=interval), 8)
        sizes.append(n)
        cost.observe(n, slow(n), i * 1e-3)
    assert set(sizes[-5:]) == {8} and slow(8) < interval  # one call of 8: 900 us, the round keeps up
    # not behind (2 plants waiting): the latency cap holds
    assert cost.cap(budget, 0.02, waiting=2, interval_s=interval) == 2
    # keeping up at the latency cap: it holds too (4 waiting at 2 a call: 1.2 ms)
    assert cost.cap(budget, 0.02, waiting=4, interval_s=interval) == 2
