"""model.freeze_norm: a GroupNorm network frozen into per-channel affines, and `train --freeze-norm`."""

from __future__ import annotations

import shutil

import pytest
import torch

from model.backbone import ChannelAffine
from model.config import get_preset
from model.freeze_norm import freeze_norms
from model.stereo_rcnn import build_model


def test_frozen_on_one_image_gives_that_image_the_same_features() -> None:
    """Frozen on a single image (as both views), the averaged statistics are that image's own: the
    same features for it, other ones for another image."""
    torch.manual_seed(0)
    cfg = get_preset("tiny")
    model = build_model(cfg).eval()
    for m in model.modules():  # trained-looking affine parameters, not the init's ones and zeros
        if isinstance(m, torch.nn.GroupNorm):
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    image = torch.rand(1, 3, 96, 160) * 255
    frozen, frozen_cfg = freeze_norms(model, cfg, [(image, image)])
    assert frozen_cfg.norm == "affine"
    assert not any(isinstance(m, torch.nn.GroupNorm) for m in frozen.modules())
    assert sum(isinstance(m, ChannelAffine) for m in frozen.modules()) == sum(
        isinstance(m, torch.nn.GroupNorm) for m in model.modules())
    other = torch.rand(1, 3, 96, 160) * 255 * torch.linspace(0.2, 1.0, 160)  # other statistics
    frozen.eval()
    with torch.no_grad():
        ref, got = model.backbone(model.transform(image)), frozen.backbone(frozen.transform(image))
        other_ref, other_got = model.backbone(model.transform(other)), frozen.backbone(frozen.transform(other))
    for a, b in zip(ref, got):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-4)
    # another image: GroupNorm normalises it by its own statistics, the frozen network does not
    assert any(not torch.allclose(a, b, rtol=1e-3, atol=1e-3) for a, b in zip(other_ref, other_got))


def test_only_group_norm_models_are_frozen() -> None:
    cfg = get_preset("paper")
    with pytest.raises(ValueError, match="only GroupNorm"):
        freeze_norms(build_model(get_preset("tiny")), cfg, [])


def test_train_freeze_norm_resumes_a_group_norm_run(tmp_path) -> None:
    """`train --resume --freeze-norm` converts the checkpoint, records the change and trains on."""
    import json

    from geometry.synth.dataset import generate_dataset
    from geometry.synth.settings import SynthSettings
    from stereo_rcnn.cli import main

    data = tmp_path / "data"
    generate_dataset(data, 3, seed=5, val_fraction=0.0, progress=False,
                     settings=SynthSettings(image_scale=0.3, max_objects=5, z_range_m=(5.0, 25.0)))
    run = tmp_path / "run"
    args = ["train", "--data", str(data), "--preset", "tiny", "--out", str(run), "--train-split", "all",
            "--device", "cpu", "--log-every", "1", "--threads", "1", "--val-every", "0"]
    assert main(args + ["--iters", "2"]) == 0
    assert main(args + ["--iters", "4", "--resume", "--freeze-norm"]) == 0
    ckpt = torch.load(run / "last.pt", map_location="cpu", weights_only=False)
    assert ckpt["config"]["norm"] == "affine" and ckpt["step"] == 4
    resume = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines() if '"resume"' in x]
    assert resume and resume[-1]["changes"]["norm"] == ["gn", "affine"]
    # a frozen checkpoint cannot be frozen again
    assert main(args + ["--iters", "5", "--resume", "--freeze-norm"]) == 2
    shutil.rmtree(run)
