"""The rows a tracked pick keeps queued ahead of the bus (controller.conveyor.lookahead)."""
import pytest

from controller.conveyor.lookahead import Lookahead


def turns(la: Lookahead, times: list[float], resting_first: bool = True) -> list[int]:
    return [la.turn(now=t, resting=resting_first and k == 0) for k, t in enumerate(times)]


def test_on_time_it_keeps_the_base_rows():
    la = Lookahead(0.002, base=40, most=125)
    assert turns(la, [k * 0.003 for k in range(200)]) == [40] * 200


def test_a_stall_makes_room_for_twice_itself_then_is_forgotten():
    la = Lookahead(0.002, base=40, most=125, half_life_s=2.0)
    t = [k * 0.003 for k in range(10)]
    turns(la, t)
    after = la.turn(now=t[-1] + 0.100)  # a 100 ms stall: 50 rows
    assert after == pytest.approx(100, abs=1)
    # on time again: it shrinks with the half-life, back to the base within ~2.6 s
    later = [la.turn(now=t[-1] + 0.100 + k * 0.003) for k in range(1, 1200)]
    assert all(a >= b for a, b in zip(later, later[1:]))
    assert later[int(1.0 / 0.003)] == pytest.approx(100 * 0.5 ** 0.5, abs=2)
    assert later[-1] == 40


def test_it_never_queues_more_than_most():
    la = Lookahead(0.002, base=40, most=125)
    la.turn(now=0.0)
    assert la.turn(now=1.0) == 125  # a 1 s stall


def test_a_rest_between_picks_is_no_stall():
    la = Lookahead(0.002, base=40, most=125)
    la.turn(now=0.0)
    assert la.turn(now=5.0, resting=True) == 40
