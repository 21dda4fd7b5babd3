"""Self-checks for the course's exercises: a student's answer in, one clear line out.

Each exercise of a notebook has a starter cell, which sets a variable to ``None`` (the
student replaces it with an answer), and a check cell that calls :func:`self_check`. The
check prints ``pass`` or ``not yet`` with what to look at, so a student knows where they
stand without opening the solutions; a starter left as it is says so, and never raises,
so the notebook still runs top to bottom (and under nbval) unanswered.
"""

from __future__ import annotations

from typing import Any, Callable

__all__ = ["self_check"]

#: What ``check`` may return: a true boolean (pass; NumPy's and torch's count), a false one (not
#: yet, the hint says why), or a string (not yet, and the string says what is off, which a fixed
#: hint cannot).
Verdict = bool | str


def self_check(exercise: str, answer: Any, check: Callable[[Any], Verdict], hint: str = "") -> bool:
    """Print ``"<exercise> · pass"`` or ``"<exercise> · not yet: <why>"``; return whether it passed.

    ``answer`` is what the starter cell set: ``None`` (or ``...``) means unanswered. ``check``
    takes the answer and returns True, False, or a string saying what is off. A check that
    raises (an answer of the wrong type or shape, say) is reported as "not yet" with the
    error, not raised: a self-check is advice, and the notebook must still run.
    """
    if not exercise or not isinstance(exercise, str):
        raise ValueError("self_check needs the exercise's name, for example 'exercise 1'")
    if not callable(check):
        raise TypeError(f"{exercise}: check must be a function of the answer, got {type(check).__name__}")
    if answer is None or answer is Ellipsis:
        print(f"{exercise} · not yet: fill in the starter cell above" + (f" ({hint})" if hint else ""))
        return False
    try:
        verdict = check(answer)
    except Exception as exc:  # noqa: BLE001 - any failure of a student's answer is advice, not a crash
        print(f"{exercise} · not yet: checking the answer raised {type(exc).__name__}: {exc}")
        return False
    if not isinstance(verdict, str) and bool(verdict):  # True, or NumPy's and torch's booleans
        print(f"{exercise} · pass")
        return True
    why = verdict if isinstance(verdict, str) and verdict else (hint or "the answer does not meet the check")
    print(f"{exercise} · not yet: {why}")
    return False
