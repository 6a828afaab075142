"""The Ray Serve options without Ray (normal suite): what the deployment asks of Ray, and bad input."""

from __future__ import annotations

import argparse

import pytest

from service.ray_serve import PROBE_HEADROOM, RayServeOptions, check_cluster_cpus, deployment_options
from stereo_rcnn.commands.ray_serve import add_arguments, options_from_args
from service.settings import ServiceSettings


def _parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_arguments(p)
    return p.parse_args(list(argv))


def test_each_replica_reserves_its_threads_and_the_app_sheds_load_first() -> None:
    settings = ServiceSettings(threads=3, max_concurrent=2, max_queue=5, retry_after_s=4)
    opts = deployment_options(settings, RayServeOptions(replicas=3, max_queued_requests=7))
    assert opts["num_replicas"] == 3 and "autoscaling_config" not in opts
    assert opts["ray_actor_options"]["num_cpus"] == 3
    env = opts["ray_actor_options"]["runtime_env"]["env_vars"]  # OpenCV's decoder limits, on every node
    assert env["OPENCV_IO_MAX_IMAGE_PIXELS"] == str(settings.max_pixels)
    assert env["OPENCV_IO_MAX_IMAGE_WIDTH"] == env["OPENCV_IO_MAX_IMAGE_HEIGHT"] == str(settings.max_side)
    # Ray lets the app's full capacity (and probes) in, so the app's JSON 503 answers first
    assert opts["max_ongoing_requests"] == 2 + 5 + PROBE_HEADROOM
    assert opts["max_queued_requests"] == 7
    assert opts["backpressure_config"] == {"status_code": 503, "retry_after_s": 4}


def test_autoscaling_bounds() -> None:
    opts = deployment_options(ServiceSettings(), RayServeOptions(replicas=2, min_replicas=1, max_replicas=4,
                                                                 target_ongoing_requests=3))
    assert "num_replicas" not in opts
    assert opts["autoscaling_config"] == {"min_replicas": 1, "initial_replicas": 2, "max_replicas": 4,
                                          "target_ongoing_requests": 3}


@pytest.mark.parametrize("kwargs, word", [
    ({"replicas": 0}, "--replicas"),
    ({"min_replicas": 1}, "--max-replicas"),
    ({"replicas": 5, "min_replicas": 1, "max_replicas": 4}, "--min-replicas"),
    ({"min_replicas": 1, "max_replicas": 4, "target_ongoing_requests": 0}, "--target-ongoing-requests"),
    ({"max_queued_requests": -1}, "--max-queued-requests"),
])
def test_bad_options_name_the_option(kwargs, word) -> None:
    with pytest.raises(ValueError, match=word):
        RayServeOptions(**kwargs)


def test_cli_defaults_to_one_thread_per_replica_unless_told(monkeypatch) -> None:
    monkeypatch.delenv("STEREO_RCNN_THREADS", raising=False)
    assert options_from_args(_parse())[0].threads == 1
    assert options_from_args(_parse("--threads", "2"))[0].threads == 2
    monkeypatch.setenv("STEREO_RCNN_THREADS", "3")
    assert options_from_args(_parse())[0].threads == 3


@pytest.mark.parametrize("argv, word", [(("--workers", "2"), "--replicas"), (("--port", "0"), "--port"),
                                        (("--threads", "0"), "--threads")])
def test_cli_bad_input(argv, word) -> None:
    with pytest.raises(ValueError, match=word):
        options_from_args(_parse(*argv))


def test_a_deployment_that_cannot_be_placed_is_refused() -> None:
    settings = ServiceSettings(threads=2)
    check_cluster_cpus(4.0, settings, RayServeOptions(replicas=2))
    with pytest.raises(ValueError, match="4 CPUs needed"):
        check_cluster_cpus(2.0, settings, RayServeOptions(replicas=2))
    check_cluster_cpus(2.0, settings, RayServeOptions(replicas=3, min_replicas=1, max_replicas=3))


def test_a_model_that_cannot_load_exits_2_before_any_ray(tmp_path, capsys) -> None:
    from stereo_rcnn.cli import main

    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    assert main(["ray-serve", "--model", str(bad), "--port", "8123"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.onnx" in err[0], err
    assert main(["ray-serve", "--model", str(tmp_path / "missing.onnx"), "--port", "8123"]) == 2
