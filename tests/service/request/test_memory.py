"""Giving the heap back after a request (service.request.memory)."""

from __future__ import annotations


def test_the_heap_is_trimmed_after_a_request_in_the_background(monkeypatch) -> None:
    """release_memory_soon returns at once; the trim runs on the trimmer thread, and asks coalesce."""
    import threading

    from service.request import memory

    calls: list[str] = []
    done = threading.Event()

    def fake_trim(pad: int) -> int:
        calls.append(threading.current_thread().name)
        done.set()
        return 1

    monkeypatch.setattr(memory, "_malloc_trim", lambda: fake_trim)
    monkeypatch.setattr(memory, "_TRIMMER", memory._Trimmer())
    memory.release_memory_soon()
    assert done.wait(5.0)
    assert calls and all(name == "malloc-trim" for name in calls)
