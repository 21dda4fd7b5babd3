"""lego.exercises.self_check: the line a student reads under each exercise."""

from __future__ import annotations

import pytest

from lego.exercises import self_check


def test_unanswered_starter_says_not_yet_with_the_hint(capsys) -> None:
    assert self_check("exercise 1", None, lambda a: a > 0, hint="a positive number") is False
    assert capsys.readouterr().out == "exercise 1 · not yet: fill in the starter cell above (a positive number)\n"
    assert self_check("exercise 1", ..., lambda a: True) is False


def test_a_right_answer_passes(capsys) -> None:
    assert self_check("exercise 2", 3, lambda a: a == 3) is True
    assert capsys.readouterr().out == "exercise 2 · pass\n"


def test_numpy_and_torch_booleans_count(capsys) -> None:
    import numpy as np
    import torch

    assert self_check("exercise 5", 1.0, lambda a: np.float64(a) > 0) is True
    assert self_check("exercise 5", 1.0, lambda a: torch.tensor(a) < 0) is False
    assert capsys.readouterr().out == "exercise 5 · pass\nexercise 5 · not yet: the answer does not meet the check\n"


def test_a_wrong_answer_gives_the_hint_or_the_checks_own_reason(capsys) -> None:
    assert self_check("exercise 3", 2, lambda a: a == 3, hint="count the regions again") is False
    assert capsys.readouterr().out == "exercise 3 · not yet: count the regions again\n"
    assert self_check("exercise 3", 2, lambda a: True if a == 3 else f"{a} is one short") is False
    assert capsys.readouterr().out == "exercise 3 · not yet: 2 is one short\n"


def test_a_check_that_raises_is_reported_not_raised(capsys) -> None:
    assert self_check("exercise 4", "text", lambda a: a.shape == (3,)) is False
    assert "not yet: checking the answer raised AttributeError" in capsys.readouterr().out


def test_bad_calls_are_refused() -> None:
    with pytest.raises(ValueError, match="exercise's name"):
        self_check("", 1, lambda a: True)
    with pytest.raises(TypeError, match="check must be a function"):
        self_check("exercise 1", 1, True)
