"""End-to-end accuracy: the paper's protocol on the shipped models (or given ones) and RLS.

Simulates the tailored WLTC at 21 masses, cuts T1-T6, prints the headline figures and writes
out/evaluation/{evaluation.md,evaluation.json,evaluation.png}; by default on every road and wind
condition of `vlsd evaluate` (about 7 times the flat road's time), `--conditions flat` for the
paper's flat road only.

    .venv/bin/python bench/accuracy.py [MODEL.npz ...] [--mass-step-kg 200] [--conditions flat]
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from vlsd.cli import main

if __name__ == "__main__":
    t0 = time.perf_counter()
    args = sys.argv[1:]
    code = main(["evaluate", "-o", "out/evaluation", *args])
    result = json.loads(Path("out/evaluation/evaluation.json").read_text())
    print("\nheadline: max |error| % in T1-T3 (acceleration windows)")
    for condition, part in result["conditions"].items():
        print(f" {condition}")
        for name, row in part["table"].items():
            worst = max((row[t]["max_abs_error_pct"] or 0.0) for t in ("T1", "T2", "T3"))
            print(f"  {name:22s} {worst:6.2f}")
    print(f"wall {time.perf_counter() - t0:.0f} s")
    raise SystemExit(code)
