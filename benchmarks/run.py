"""Run the benchmarks and print a table (``--json`` for machines).

Each ``benchmarks/bench_*.py`` module defines ``run(quick: bool) -> list[dict]``;
every row has at least ``benchmark``, ``metric``, ``value`` and ``unit``, and,
where the figure is a comparison, ``baseline`` (what it is compared with, run
in the same process) and ``ratio``. Timings are never asserted in tests; they
are measured here.

    python benchmarks/run.py                 # all, printed as a table
    python benchmarks/run.py reader --json   # one module, as JSON
    python benchmarks/run.py --quick         # smaller inputs (a smoke run)
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _modules(names: list[str]) -> list[Path]:
    found = sorted(HERE.glob("bench_*.py"))
    if not names:
        return found
    out = []
    for n in names:
        match = [p for p in found if p.stem == f"bench_{n}" or p.stem == n]
        if not match:
            sys.exit(f"no benchmark '{n}'; have: {', '.join(p.stem[6:] for p in found)}")
        out.extend(match)
    return out


def _load(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "" if v is None else str(v)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", help="benchmark modules (default: all)")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ap.add_argument("--quick", action="store_true", help="small inputs, for a smoke run")
    args = ap.parse_args(argv)
    rows: list[dict] = []
    for path in _modules(args.names):
        for row in _load(path).run(quick=args.quick):
            rows.append({"module": path.stem[6:], **row})
    if args.json:
        print(json.dumps({"machine": platform.machine(), "python": platform.python_version(), "rows": rows}, indent=2))
        return 0
    cols = ["module", "benchmark", "metric", "value", "unit", "baseline", "ratio"]
    table = [[_fmt(r.get(c)) for c in cols] for r in rows]
    widths = [max(len(c), *(len(t[i]) for t in table)) if table else len(c) for i, c in enumerate(cols)]
    print("  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)))
    print("  ".join("-" * w for w in widths))
    for t in table:
        print("  ".join(x.ljust(w) for x, w in zip(t, widths, strict=True)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
