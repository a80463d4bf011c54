"""The in-process event bus: publishing never waits; a subscriber that falls behind is dropped, not waited for."""

from __future__ import annotations

from app.services.events.bus import EventBus


async def test_bus_drops_a_full_subscriber_without_blocking() -> None:
    bus = EventBus(queue_size=2)
    slow, fast = bus.subscribe(), bus.subscribe("s1")
    for seq in range(1, 6):
        bus.publish([{"seq": seq, "session_id": "s1", "type": "step.decided"}])
        if fast.queue.qsize():
            fast.queue.get_nowait()
    assert slow.overflowed and slow.closed.is_set() and bus.subscriber_count == 1
    assert not fast.overflowed and bus.dropped == 1


async def test_a_session_subscriber_sees_only_its_session_and_unsubscribe_wakes_it() -> None:
    bus = EventBus(queue_size=8)
    one, every = bus.subscribe("s1"), bus.subscribe()
    bus.publish([{"seq": 1, "session_id": "s1"}, {"seq": 1, "session_id": "s2"}])
    assert [one.queue.get_nowait()["session_id"]] == ["s1"] and one.queue.empty()
    assert [every.queue.get_nowait()["session_id"] for _ in range(2)] == ["s1", "s2"]
    bus.unsubscribe(one)
    assert one.closed.is_set() and one.queue.get_nowait() is None  # its sender wakes and ends
    bus.unsubscribe(one)  # twice is harmless
    assert bus.subscriber_count == 1
