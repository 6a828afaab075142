"""Units of the service: the input policy, image headers, the concurrency limiter."""

from __future__ import annotations

import asyncio

import cv2
import numpy as np
import pytest

from service.inference.detector import InputPolicy, ModelError
from service.errors import ServiceError
from service.request.images import check_limits, decode_pair, decode_rgb8, read_header
from service.request.limits import InferenceLimiter


def test_policy_fixed_scale_and_padding() -> None:
    p = InputPolicy(scale=0.6, pad_multiple=32)
    assert p.resized_size(1242, 375) == (745, 225)
    assert p.padded_size(745, 225) == (768, 256)


def test_policy_short_side_with_cap() -> None:
    p = InputPolicy(short_side=600, max_side=1000, pad_multiple=32)
    assert p.resize_factor(1242, 375) == pytest.approx(1000 / 1242)  # capped by the long side
    assert InputPolicy(short_side=600).resize_factor(800, 400) == pytest.approx(1.5)
    assert InputPolicy().resize_factor(640, 480) == 1.0


def test_policy_tensor_layout_colour_and_range() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    t = InputPolicy(scale=1.0, pad_multiple=32).to_tensor(img)
    assert t.shape == (1, 3, 64, 64) and t.dtype == np.float32
    np.testing.assert_array_equal(t[0, :, :37, :53], np.moveaxis(img, 2, 0).astype(np.float32))
    assert not t[0, :, 37:].any() and not t[0, :, :, 53:].any()  # zero padding bottom/right
    bgr01 = InputPolicy(scale=1.0, pad_multiple=1, color="BGR", value_range=(0.0, 1.0)).to_tensor(img)
    np.testing.assert_allclose(bgr01[0], np.moveaxis(img[:, :, ::-1], 2, 0) / 255.0, rtol=1e-6)


def test_policy_resize_matches_opencv_linear() -> None:
    img = np.random.default_rng(1).integers(0, 256, (100, 160, 3), dtype=np.uint8)
    t = InputPolicy(scale=0.5, pad_multiple=1).to_tensor(img)
    ref = cv2.resize(img, (80, 50), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_array_equal(t[0], np.moveaxis(ref, 2, 0).astype(np.float32))


@pytest.mark.parametrize("meta", [{"scale": -1}, {"scale": "x"}, {"color": "HSV"}, {"pad_multiple": 0},
                                  {"range": [0]}])
def test_policy_metadata_errors(meta) -> None:
    with pytest.raises(ModelError):
        InputPolicy.from_metadata({"scale": 0.5, "pad_multiple": 32, **meta})


@pytest.mark.parametrize("kind", ["png8", "png16", "gray", "rgba", "jpeg", "jpeg_gray", "jpeg_progressive"])
def test_header_agrees_with_the_decoder(kind) -> None:
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (45, 70, 3), dtype=np.uint8)
    if kind == "png8":
        data, depth, ch = cv2.imencode(".png", img)[1].tobytes(), 8, 3
    elif kind == "png16":
        data, depth, ch = cv2.imencode(".png", img.astype(np.uint16) * 257)[1].tobytes(), 16, 3
    elif kind == "gray":
        data, depth, ch = cv2.imencode(".png", img[:, :, 0])[1].tobytes(), 8, 1
    elif kind == "rgba":
        data, depth, ch = cv2.imencode(".png", np.dstack([img, img[:, :, :1]]))[1].tobytes(), 8, 4
    elif kind == "jpeg":
        data, depth, ch = cv2.imencode(".jpg", img)[1].tobytes(), 8, 3
    elif kind == "jpeg_gray":
        data, depth, ch = cv2.imencode(".jpg", img[:, :, 0])[1].tobytes(), 8, 1
    else:
        data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
        depth, ch = 8, 3
    h = read_header(data, "left")
    assert (h.width, h.height, h.bit_depth, h.channels) == (70, 45, depth, ch)
    rgb = decode_rgb8(data, h, "left")
    assert rgb.shape == (45, 70, 3) and rgb.dtype == np.uint8
    if kind in ("png8", "png16"):
        np.testing.assert_array_equal(rgb, img[:, :, ::-1])  # BGR file -> RGB, 16 bit scaled back


def test_header_rejects_non_images_and_limits() -> None:
    with pytest.raises(ServiceError) as e:
        read_header(b"GIF89a....", "left")
    assert e.value.status == 400 and e.value.field == "left"
    with pytest.raises(ServiceError) as e:
        read_header(b"\xff\xd8\xff\xd9", "right")  # JPEG with no frame header
    assert e.value.status == 400 and e.value.field == "right"
    h = read_header(cv2.imencode(".png", np.zeros((10, 20, 3), np.uint8))[1].tobytes(), "left")
    check_limits(h, "left", max_pixels=200, max_side=20)
    with pytest.raises(ServiceError) as e:
        check_limits(h, "left", max_pixels=199, max_side=20)
    assert e.value.status == 413
    with pytest.raises(ServiceError):
        check_limits(h, "left", max_pixels=200, max_side=19)


def test_decode_pair_reports_the_bad_side() -> None:
    good = cv2.imencode(".png", np.zeros((10, 20, 3), np.uint8))[1].tobytes()
    hg = read_header(good, "left")
    with pytest.raises(ServiceError) as e:
        decode_pair(good, hg, good[:40], hg)
    assert e.value.field == "right"


def test_limiter_admits_capacity_then_refuses() -> None:
    async def go():
        lim = InferenceLimiter(max_concurrent=1, max_queue=1, retry_after_s=7)
        async with lim.admit():
            async with lim.admit():
                assert lim.admitted == 2
                with pytest.raises(ServiceError) as e:
                    async with lim.admit():
                        pass
                assert e.value.status == 503 and e.value.headers == {"Retry-After": "7"}
        assert lim.admitted == 0
        # the slot limit: two runs of a blocking function never overlap
        import threading
        import time
        active, peak, lock = [0], [0], threading.Lock()

        def work():
            with lock:
                active[0] += 1
                peak[0] = max(peak[0], active[0])
            time.sleep(0.02)
            with lock:
                active[0] -= 1
            return 1

        async def one():
            async with lim.admit():
                return await lim.run(work)

        assert await asyncio.gather(one(), one()) == [1, 1]
        assert peak[0] == 1

    asyncio.run(go())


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
