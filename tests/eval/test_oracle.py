from __future__ import annotations

import pytest

from conla.eval.oracle import FACTORS, copy_error_budget, main


def test_the_copy_error_splits_into_the_scene_changes():
    budget = copy_error_budget(scenes=12, size=32)
    copy = budget["nothing (copy O_t)"]
    assert copy > 0.005  # the scenes change between t and t+k
    assert budget["+".join(FACTORS)] == 0.0  # every change undone: O_t+k is O_t again
    for name, value in budget.items():
        if name != "per-image mean colour of O_t+k":
            assert 0.0 <= value < copy or name.startswith("nothing"), name
    # undoing more never leaves more error
    assert budget["motion+gain+tint+drift+distractors"] < budget["motion+gain+tint"] < budget["motion"]


def test_the_command_prints_a_table_and_bad_factors_fail(capsys):
    main(["--scenes", "2", "--size", "32"])
    out = capsys.readouterr().out
    assert out.startswith("| undone |") and "| motion |" in out
    with pytest.raises(ValueError, match="unknown factors"):
        copy_error_budget(scenes=1, rows=[("wind",)])
