"""Service settings: more threads than cores is reported, and refused with --strict-threads."""

from __future__ import annotations

from service.settings import ServiceSettings, oversubscription


def test_oversubscription_is_reported() -> None:
    ok = ServiceSettings(workers=1, threads=2, max_concurrent=1)
    assert oversubscription(ok, cores=2) is None
    too_many = ServiceSettings(workers=2, threads=2, max_concurrent=2)
    assert "8 threads on 2 cores" in oversubscription(too_many, cores=2)


def test_strict_threads_refuses_to_start(capsys) -> None:
    from stereo_rcnn.cli import main

    rc = main(["serve", "--workers", "64", "--threads", "8", "--max-concurrent", "4", "--strict-threads"])
    assert rc == 2 and "cores" in capsys.readouterr().err
