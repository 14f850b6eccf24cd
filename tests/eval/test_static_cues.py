from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from conla.eval.static_cues import ProbeData, main, run, score


class _Fixed(nn.Module):
    """Returns the given outputs, whatever the frames."""

    def __init__(self, out: torch.Tensor) -> None:
        super().__init__()
        self.out = out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out[: len(x)]


def _data(n: int = 12) -> ProbeData:
    g = torch.Generator().manual_seed(0)
    return ProbeData(
        frames=torch.zeros(n, 3, 16, 16),
        class_id=torch.arange(n) % 3,
        motion=torch.randn(n, 3, generator=g),
        role=np.array(["base", "other_motion", "other_scene"] * (n // 3)),
    )


def test_a_perfect_probe_scores_1_and_the_mean_scores_r2_0():
    data = _data()
    mean, std = torch.zeros(3), torch.ones(3)
    perfect = torch.cat([nn.functional.one_hot(data.class_id, 3).float(), data.motion], 1)
    s = score(_Fixed(perfect), data, 3, mean, std)
    assert s["class_accuracy"] == 1.0 and s["class_accuracy.other_motion"] == 1.0
    assert s["r2.dx"] == pytest.approx(1.0) and s["r2.log_scale"] == pytest.approx(1.0)
    # class 0 everywhere, motion = the evaluated mean: a third right, no variance explained
    constant = torch.cat([torch.tensor([[1.0, 0, 0]]).expand(12, 3), data.motion.mean(0).expand(12, 3)], 1)
    s = score(_Fixed(constant), data, 3, mean, std)
    assert s["class_accuracy"] == pytest.approx(1 / 3)
    assert s["r2.dx"] == pytest.approx(0.0, abs=1e-6) and s["r2.dy"] == pytest.approx(0.0, abs=1e-6)


def test_the_probe_trains_on_one_prepared_set_and_scores_the_counterfactual_roles(
    prepared, counterfactual_prepared, capsys
):
    history = run(str(prepared), str(counterfactual_prepared), epochs=2, max_pairs=64)
    assert [h["epoch"] for h in history] == [1, 2]
    last = history[-1]
    assert {"class_accuracy.base", "class_accuracy.other_motion", "class_accuracy.other_scene"} <= set(last)
    assert 0.0 <= last["class_accuracy"] <= 1.0 and last["r2.dx"] <= 1.0
    main([str(prepared), str(counterfactual_prepared), "--epochs", "1", "--max-pairs", "32"])
    out = capsys.readouterr().out
    assert out.startswith("| epoch | class accuracy | class, base |")
