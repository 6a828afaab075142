"""model.losses: the uncertainty weighting is sum L_i exp(-s_i) + s_i and learns s_i."""

from __future__ import annotations

import math

import torch

from model.losses import UncertaintyWeighting


def test_uncertainty_weighting_formula_and_gradient():
    w = UncertaintyWeighting(("a", "b"))
    with torch.no_grad():
        w.log_vars[:] = torch.tensor([0.5, -1.0])
    total, weights = w({"a": torch.tensor(2.0), "b": torch.tensor(3.0)})
    expected = 2.0 * math.exp(-0.5) + 0.5 + 3.0 * math.exp(1.0) - 1.0
    assert abs(float(total.detach()) - expected) < 1e-5
    assert abs(float(weights["b"]) - math.exp(1.0)) < 1e-5
    total.backward()
    # d/ds (L e^-s + s) = 1 - L e^-s
    torch.testing.assert_close(w.log_vars.grad, torch.tensor([1 - 2.0 * math.exp(-0.5), 1 - 3.0 * math.exp(1.0)]))
    assert set(w.as_dict()) == {"a", "b"}
