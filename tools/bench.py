"""``python -m tools.bench <topic> --json FILE``: the project's benchmarks.

Each topic lives in ``tools/bench_<topic>.py`` with ``main(argv) -> int``; every benchmark
prints a table, writes JSON, and measures a straightforward baseline in the same run.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
from pathlib import Path


def topics() -> list[str]:
    """Benchmarks available in this checkout."""
    here = Path(__file__).parent
    return sorted(
        name[len("bench_"):] for _, name, _ in pkgutil.iter_modules([str(here)])
        if name.startswith("bench_")
    )


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(__doc__.strip())
        print("topics:", ", ".join(topics()))
        return 0 if args else 2
    topic, rest = args[0], args[1:]
    if topic not in topics():
        print(f"unknown benchmark {topic!r}; topics: {', '.join(topics())}", file=sys.stderr)
        return 2
    return int(importlib.import_module(f"tools.bench_{topic}").main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
