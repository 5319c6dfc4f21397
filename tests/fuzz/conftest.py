"""Fuzzing support: the per-loader case counter and the closing note that reports it."""

from __future__ import annotations

from collections import Counter

#: Fuzz cases run per loader in this session (filled by ``test_fuzz_loaders.run_case``).
CASES: Counter = Counter()


def pytest_terminal_summary(terminalreporter):
    if not CASES:
        return
    total = sum(CASES.values())
    terminalreporter.write_sep("-", f"fuzz: {total} malformed-input cases run against {len(CASES)} loaders")
    for name, n in sorted(CASES.items()):
        terminalreporter.write_line(f"  {name:<22} {n:>7} cases")
