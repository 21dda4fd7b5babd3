"""Check that a test run leaves the checkout's tracked files as it found them.

``python tests/tracked_files.py snapshot STATE`` records, for every tracked file
that differs from ``HEAD`` (a user's own edits are allowed), the hash of its
contents; ``python tests/tracked_files.py check STATE`` compares the checkout
with that record and exits 1 naming each tracked file the run created, changed
or deleted. ``make test`` runs the two around pytest and ``.ci/run`` checks a
clean clone the same way. Outside a git checkout both say so and pass.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=REPO, check=True, capture_output=True, text=True).stdout


def tracked_changes() -> dict[str, str]:
    """Path -> content hash (or ``"deleted"``) of each tracked file that differs from HEAD."""
    paths = [p for p in _git("diff", "HEAD", "--name-only", "-z").split("\0") if p]
    out = {}
    for path in paths:
        file = REPO / path
        out[path] = _git("hash-object", "--", path).strip() if file.is_file() else "deleted"
    return out


def main(argv: list[str]) -> int:
    if len(argv) != 2 or argv[0] not in ("snapshot", "check"):
        print("usage: tracked_files.py snapshot|check STATE_FILE", file=sys.stderr)
        return 2
    mode, state = argv[0], Path(argv[1])
    try:
        _git("rev-parse", "--verify", "HEAD")
    except (OSError, subprocess.CalledProcessError):
        print("tracked_files: not a git checkout; tracked files not checked")
        return 0
    now = tracked_changes()
    if mode == "snapshot":
        state.write_text(json.dumps(now, indent=1, sort_keys=True))
        return 0
    before = json.loads(state.read_text()) if state.exists() else {}
    changed = sorted(p for p in set(before) | set(now) if before.get(p) != now.get(p))
    if changed:
        print(f"tracked_files: the test run changed {len(changed)} tracked file(s); a test must work on copies:",
              file=sys.stderr)
        for path in changed:
            print(f"  {path}", file=sys.stderr)
        return 1
    print("tracked_files: the test run left every tracked file as it found it")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
