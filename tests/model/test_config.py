"""model.config: presets, asdict/JSON round trip, validation."""

from __future__ import annotations

import dataclasses
import json

import pytest

from model.config import PRESETS, config_from_dict, config_to_dict, get_preset, replace


@pytest.mark.parametrize("name", ["tiny", "lite", "paper"])
def test_preset_round_trips_through_json(name):
    cfg = get_preset(name)
    d = json.loads(json.dumps(config_to_dict(cfg)))
    assert d["preset"] == name
    back = config_from_dict(d)
    assert back == cfg
    assert dataclasses.asdict(back) == dataclasses.asdict(cfg)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.lr = 1.0  # type: ignore[misc]


def test_paper_preset_is_the_published_network():
    cfg = get_preset("paper")
    assert (cfg.backbone_depth, cfg.width_multiplier, cfg.short_side, cfg.fpn_channels, cfg.fc_dim) == \
        (101, 1.0, 600, 256, 2048)
    assert cfg.anchor_sizes == (32, 64, 128, 256, 512) and cfg.anchor_ratios == (0.5, 1.0, 2.0)
    assert (cfg.rpn_post_nms_top_n_train, cfg.rpn_post_nms_top_n_test) == (2000, 300)
    assert cfg.optimizer == "sgd" and cfg.lr == 1e-3 and cfg.box_batch_per_image == 512


def test_input_policy_and_resize_factor():
    lite = get_preset("lite")
    assert lite.input_policy == {"scale": 0.6, "short_side": None, "max_side": None, "pad_multiple": 32,
                                 "color": "RGB", "range": [0, 255]}
    assert lite.resize_factor(1242, 375) == pytest.approx(0.6)
    paper = get_preset("paper")
    assert paper.resize_factor(1242, 375) == pytest.approx(600 / 375)
    capped = replace(paper, max_side=1000)
    assert capped.resize_factor(1242, 375) == pytest.approx(1000 / 1242)


def test_bad_configs_raise_value_errors():
    with pytest.raises(ValueError, match="unknown preset"):
        get_preset("huge")
    with pytest.raises(ValueError, match="unknown config keys"):
        config_from_dict({**config_to_dict(PRESETS["tiny"]), "bogus": 1})
    with pytest.raises(ValueError, match="backbone_depth"):
        replace(PRESETS["tiny"], backbone_depth=19)
    with pytest.raises(ValueError, match="dimension_priors"):
        replace(PRESETS["tiny"], classes=("Car", "Van"))
