"""physiopose.service.fairness on its own: a stream's pace, the tenants' turns, admission (issue 22 item 3).

Every time here is a :class:`FakeClock`'s and every order is the event loop's, so nothing depends on the speed of
the machine; the end-to-end tests (real streams on a real server) are in ``test_hostile.py``.
"""

from __future__ import annotations

import asyncio
from collections import Counter

import pytest
from fake_clock import FakeClock

from physiopose.service.fairness import AHEAD_S, FULL_WAIT_S, PACE_HEADROOM, FairShare, Pace

# --- a stream's pace -----------------------------------------------------------------------------------------
BURST_S = 2.0  # the service's rate_burst_s


def test_a_stream_at_its_declared_rate_never_waits():
    clock = FakeClock()
    pace = Pace(30.0, BURST_S, clock.monotonic)
    for _ in range(300):  # ten seconds of a 30 frames/s stream
        assert pace.wait_s() == 0.0
        pace.spend(1)
        clock.advance(1 / 30)


def test_a_stream_sending_faster_than_it_declared_waits_for_its_pace_from_its_first_frame():
    clock = FakeClock()
    pace = Pace(30.0, BURST_S, clock.monotonic)
    rate = 30.0 * (1 + PACE_HEADROOM)
    assert pace.wait_s() == 0.0
    pace.spend(1)  # the first frame at once; no burst for a new stream, which has nothing to catch up with
    for _ in range(5):  # then one message per 1 / rate, the clock standing still in between
        assert pace.wait_s() == pytest.approx(1 / rate)
        clock.advance(1 / rate)
        assert pace.wait_s() == 0.0
        pace.spend(1)


def test_a_stream_its_pace_held_back_is_ahead_of_its_rate_for_a_while():
    clock = FakeClock()
    flood, steady = Pace(30.0, BURST_S, clock.monotonic), Pace(30.0, BURST_S, clock.monotonic)
    for _ in range(150):  # five seconds: the flooder reads whenever its pace lets it, the other at 30 frames/s
        while flood.wait_s() == 0.0:
            flood.spend(1)
        assert flood.ahead()
        assert steady.wait_s() == 0.0
        steady.spend(1)
        assert not steady.ahead()
        clock.advance(1 / 30)
    clock.advance(AHEAD_S / 2)  # a long wait for its turn let its tokens accrue: still ahead
    assert flood.wait_s() == 0.0 and flood.ahead()
    clock.advance(AHEAD_S / 2)  # not held back for AHEAD_S: within its rate again
    assert not flood.ahead()


def test_a_batch_spends_its_frames_and_a_message_without_frames_one():
    clock = FakeClock()
    pace = Pace(30.0, BURST_S, clock.monotonic)
    clock.advance(10.0)  # its burst saved up
    pace.spend(8)
    pace.spend(8)
    pace.spend(0)  # e.g. an invalid message: it costs a parse and a reply all the same
    assert pace.tokens == pytest.approx(30.0 * (1 + PACE_HEADROOM) * BURST_S - 17)


def test_a_stream_that_fell_behind_catches_up_at_once_within_its_burst():
    """A client whose frames were held up (its network, a stall of the server) sends them together: within the
    burst it saved by sending at its declared rate, they are read without waiting."""
    clock = FakeClock()
    pace = Pace(30.0, BURST_S, clock.monotonic)
    for _ in range(300):
        pace.spend(1)
        clock.advance(1 / 30)
    clock.advance(1.5)  # 45 frames' time without a message, then all of them
    for _ in range(45):
        assert pace.wait_s() == 0.0
        pace.spend(1)


# --- the tenants' turns --------------------------------------------------------------------------------------
def _fair(clock: FakeClock, streams: dict[int, int], busy_share: float = 0.8) -> FairShare:
    fair = FairShare(busy_share, clock.monotonic)
    for tenant, n in streams.items():
        for _ in range(n):
            fair.opened(tenant)
    return fair


async def _stream(fair: FairShare, tenant: int, order: list[int], cost: float, turns: int) -> None:
    """A stream with a backlog of ``turns`` messages, each taking ``cost`` seconds of the worker's CPU."""
    for _ in range(turns):
        await fair.turn(tenant)
        order.append(tenant)
        fair.charge(tenant, cost)


def test_a_worker_of_one_tenant_gives_turns_at_once():
    fair = _fair(FakeClock(), {1: 30})
    assert not fair.shared
    coro = fair.turn(1)
    with pytest.raises(StopIteration):  # returned without suspending: nobody to be fair to
        coro.send(None)


def test_the_victim_gets_the_next_turn_while_the_flooder_waits():
    """Five streams of tenant 1 with endless backlogs; tenant 2's stream asks for a turn now and then: each time
    it gets the next turn, whatever the flooder has waiting."""

    async def main() -> list[int]:
        clock = FakeClock()
        fair = _fair(clock, {1: 5, 2: 1})
        order: list[int] = []
        flood = [asyncio.create_task(_stream(fair, 1, order, 0.001, 1000)) for _ in range(5)]
        for _ in range(10):
            for _ in range(20):  # the flooder has the worker to itself for a while
                await asyncio.sleep(0)
            await fair.turn(2)
            order.append(2)
            fair.charge(2, 0.001)
        for t in flood:
            t.cancel()
        await asyncio.gather(*flood, return_exceptions=True)
        return order

    order = asyncio.run(main())
    victim = [i for i, t in enumerate(order) if t == 2]
    assert len(victim) == 10
    # asked right after the flooder's turn in flight: at most that one turn between asking and getting it
    for i in victim:
        assert order[i - 1] == 1 and (i < 2 or order[i - 2] == 1)
    assert len(order) > 100  # meanwhile the flooder had every turn nobody else wanted


def _counts(fair: FairShare, streams: dict[str, int], n: int, cost: float = 0.002) -> tuple[Counter, Counter]:
    """Streams named ``name`` of tenant ``streams[name]``, all with endless backlogs: who got the first ``n``
    turns, by tenant and by stream."""

    async def main() -> tuple[Counter, Counter]:
        tenants: list[int] = []
        names: list[str] = []

        async def one(name: str, tenant: int) -> None:
            for _ in range(100_000):
                await fair.turn(tenant)
                tenants.append(tenant)
                names.append(name)
                fair.charge(tenant, cost)

        tasks = [asyncio.create_task(one(name, tenant)) for name, tenant in streams.items()]
        while len(tenants) < n:
            await asyncio.sleep(0)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        return Counter(tenants[:n]), Counter(names[:n])

    return asyncio.run(main())


def test_backlogged_tenants_share_the_turns_in_proportion_to_their_streams():
    """Tenant 1 with one stream and tenant 2 with three, all within their rates and with endless backlogs (the
    worker does not keep up): a quarter and three quarters of the turns, tenant 2's streams in turn."""
    fair = _fair(FakeClock(), {1: 1, 2: 3})
    tenants, names = _counts(fair, {"1a": 1, "2a": 2, "2b": 2, "2c": 2}, 400)
    assert tenants[1] == pytest.approx(100, abs=2) and tenants[2] == pytest.approx(300, abs=2), tenants
    assert all(names[f"2{c}"] == pytest.approx(100, abs=2) for c in "abc"), names


def test_a_stream_its_pace_holds_back_adds_nothing_to_its_tenants_share():
    """Tenant 2's five streams send faster than they declared (their paces held them back just now), tenant 1's
    one does not: tenant 2 counts as one stream, and the two tenants get half the turns each."""
    clock = FakeClock()
    fair = _fair(clock, {1: 1, 2: 5})
    for _ in range(5):
        pace = Pace(30.0, BURST_S, clock.monotonic)
        pace.spend(2)
        assert pace.wait_s() > 0 and pace.ahead()
        fair.paced(2, pace)
    fair.paced(1, Pace(30.0, BURST_S, clock.monotonic))
    assert fair.weight(1) == 1 and fair.weight(2) == 1
    tenants, _ = _counts(fair, {"1a": 1, **{f"2{c}": 2 for c in "abcde"}}, 400)
    assert tenants[1] == pytest.approx(200, abs=2) and tenants[2] == pytest.approx(200, abs=2), tenants
    clock.advance(AHEAD_S)  # not held back for AHEAD_S: its streams count again
    assert fair.weight(2) == 5


def test_turns_are_shared_by_cpu_time_not_by_messages():
    """Tenant 1's messages take four times the CPU of tenant 2's (say, batches of frames): each tenant gets the
    same share of the worker's time, so tenant 2 gets four times the turns."""

    async def main() -> Counter:
        fair = _fair(FakeClock(), {1: 1, 2: 1})
        order: list[int] = []
        tasks = [
            asyncio.create_task(_stream(fair, 1, order, 0.004, 10_000)),
            asyncio.create_task(_stream(fair, 2, order, 0.001, 10_000)),
        ]
        while len(order) < 500:
            await asyncio.sleep(0)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        return Counter(order[:500])

    counts = asyncio.run(main())
    assert counts[2] == pytest.approx(400, abs=2) and counts[1] == pytest.approx(100, abs=2), counts


def test_time_a_tenant_left_unused_is_not_saved_up():
    """Tenant 2 sent nothing while tenant 1 had 200 turns; when both have backlogs, they alternate (tenant 2 does
    not get 200 turns in a row for the time it did not use)."""

    async def main() -> list[int]:
        fair = _fair(FakeClock(), {1: 1, 2: 1})
        order: list[int] = []
        one = asyncio.create_task(_stream(fair, 1, order, 0.001, 10_000))
        while len(order) < 200:
            await asyncio.sleep(0)
        two = asyncio.create_task(_stream(fair, 2, order, 0.001, 10_000))
        while len(order) < 260:
            await asyncio.sleep(0)
        for t in (one, two):
            t.cancel()
        await asyncio.gather(one, two, return_exceptions=True)
        return order[200:260]

    after = asyncio.run(main())
    assert Counter(after)[2] == pytest.approx(30, abs=2), after


def test_a_stream_cancelled_while_waiting_gives_its_place_up():
    async def main() -> list[int]:
        fair = _fair(FakeClock(), {1: 1, 2: 1})
        order: list[int] = []
        gone = asyncio.create_task(fair.turn(1))
        await asyncio.sleep(0)  # it waits in the queue
        gone.cancel()
        await asyncio.gather(gone, return_exceptions=True)
        await asyncio.wait_for(_stream(fair, 2, order, 0.001, 3), 5)  # real seconds: a guard only
        return order

    assert asyncio.run(main()) == [2, 2, 2]


# --- admission -----------------------------------------------------------------------------------------------
def test_a_worker_whose_turns_wait_is_full_until_they_no_longer_do():
    async def main() -> None:
        clock = FakeClock()
        fair = _fair(clock, {1: 1, 2: 1})
        assert fair.admit()
        for _ in range(3):  # three turns that each waited twice the bound (the clock moved before they were given)
            waiter = asyncio.create_task(fair.turn(1))
            await asyncio.sleep(0)
            clock.advance(2 * FULL_WAIT_S)
            await waiter
        assert fair.turn_wait() == pytest.approx(2 * FULL_WAIT_S, rel=0.2)
        assert fair.full() and not fair.admit()
        clock.advance(5.0)  # no turn in the last five time constants: nothing recent waited
        assert fair.turn_wait() == 0.0 and fair.admit()
        for _ in range(5):  # turns given at once: what is left of the old waits is a trace
            await fair.turn(1)
        assert fair.turn_wait() < FULL_WAIT_S / 10 and fair.admit()

    asyncio.run(main())


def test_a_worker_at_its_cpu_budget_is_full():
    clock = FakeClock()
    fair = _fair(clock, {1: 3}, busy_share=0.5)
    fair.charge(1, 0.3)
    assert fair.cpu() == pytest.approx(0.3) and fair.admit()
    fair.charge(1, 0.3)  # 0.6 s of CPU within the last second: over 0.5 of a core
    assert not fair.admit()
    clock.advance(1.0)  # decays by e
    assert fair.cpu() == pytest.approx(0.6 / 2.718281828, rel=1e-6) and fair.admit()


def test_busy_share_zero_turns_it_all_off():
    fair = _fair(FakeClock(), {1: 3, 2: 3}, busy_share=0.0)
    fair.charge(1, 100.0)
    assert not fair.shared and fair.admit()
