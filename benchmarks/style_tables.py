"""The one summary line per method that the style benchmarks print (shared by the scripts beside it)."""

from __future__ import annotations


def print_mean_over_styles(table: dict[str, dict[str, dict[str, float]]], width: int = 22) -> None:
    """Mean over styles of each method's neutral / expressive error fractions.

    ``table[style][method]`` holds ``neutral_frac`` and ``expressive_frac``.
    """
    if len(table) < 2:
        return
    print("\nmean over styles (fraction of the style displacement, neutral / expressive):")
    for name in next(iter(table.values())):
        n = sum(t[name]["neutral_frac"] for t in table.values()) / len(table)
        e = sum(t[name]["expressive_frac"] for t in table.values()) / len(table)
        print(f"  {name:{width}s} {n:5.2f} / {e:5.2f}")
