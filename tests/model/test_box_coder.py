"""model.box_coder: anchors, six-term stereo coder, matcher, sampler on hand-made boxes."""

from __future__ import annotations

import torch

from model.box_coder import AnchorGenerator, BalancedPositiveNegativeSampler, Matcher, StereoBoxCoder


def test_anchor_layout_sizes_and_centres():
    gen = AnchorGenerator((32, 64), (0.5, 1.0, 2.0), (4, 8))
    a2, a3 = gen([(2, 3), (1, 2)])
    assert a2.shape == (2 * 3 * 3, 4) and a3.shape == (1 * 2 * 3, 4)
    w = a2[:, 2] - a2[:, 0]
    h = a2[:, 3] - a2[:, 1]
    torch.testing.assert_close(torch.sqrt(w * h), torch.full_like(w, 32.0))
    torch.testing.assert_close((h / w)[:3], torch.tensor([0.5, 1.0, 2.0]))
    # order (y, x, a): anchor 3 is cell (0, 1), centred at x = 1.5 * stride
    centre = (a2[3, :2] + a2[3, 2:]) / 2
    torch.testing.assert_close(centre, torch.tensor([6.0, 2.0]))


def test_stereo_coder_round_trip_and_meaning():
    coder = StereoBoxCoder((10.0, 10.0, 5.0, 5.0))
    ref_l = torch.tensor([[10.0, 20.0, 50.0, 60.0]])
    ref_r = torch.tensor([[0.0, 20.0, 40.0, 60.0]])
    gt_l = torch.tensor([[14.0, 22.0, 58.0, 66.0]])
    gt_r = torch.tensor([[2.0, 22.0, 38.0, 66.0]])
    d = coder.encode(ref_l, ref_r, gt_l, gt_r)
    # du = 10 * (36 - 30) / 40, dw = 5 log(44/40), du' = 10 * (20 - 20) / 40, dw' = 5 log(36/40),
    # dv = 10 * (44 - 40) / 40, dh = 5 log(44/40)
    expected = torch.tensor([[1.5, 5 * torch.log(torch.tensor(1.1)), 0.0, 5 * torch.log(torch.tensor(0.9)),
                              1.0, 5 * torch.log(torch.tensor(1.1))]])
    torch.testing.assert_close(d, expected)
    left, right = coder.decode(ref_l, ref_r, d)
    torch.testing.assert_close(left, gt_l)
    torch.testing.assert_close(right, gt_r)


def test_matcher_thresholds_and_low_quality_matches():
    q = torch.tensor([[0.9, 0.5, 0.1, 0.2],
                      [0.0, 0.6, 0.05, 0.25]])
    m = Matcher(0.7, 0.3)(q)
    assert m.tolist() == [0, Matcher.BETWEEN, Matcher.BELOW_LOW, Matcher.BELOW_LOW]
    m = Matcher(0.7, 0.3, allow_low_quality_matches=True)(q)
    assert m.tolist() == [0, 1, Matcher.BELOW_LOW, Matcher.BELOW_LOW]


def test_sampler_respects_fraction_and_ignores():
    labels = torch.tensor([1] * 10 + [0] * 100 + [-1] * 50)
    pos, neg = BalancedPositiveNegativeSampler(16, 0.25)(labels, torch.Generator().manual_seed(0))
    assert int(pos.sum()) == 4 and int(neg.sum()) == 12
    assert bool((labels[pos] == 1).all()) and bool((labels[neg] == 0).all())
