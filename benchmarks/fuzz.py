"""Bad inputs at every boundary (checkpoints, data sets, keys, configs, tokens, registries, server frames, hostile
servers), each with what must happen, and hypothesis-drawn cases on eight surfaces (guardvla_fuzz.generated): the
harness guardvla_fuzz.harness (a test tool beside the library, which never imports it; its cases also run as
tests/test_fuzz.py).

    python benchmarks/fuzz.py [--kinds checkpoint,key,...] [--seed 0] [--generated 300]
        [--out benchmarks/results/fuzz.json]

Writes ``cases[kind, input, expected, observed, ok]`` and the totals ``tracebacks``, ``accepted_bad``,
``server_errors``, ``lost`` and ``server_answering_after``, with the machine record. Its scratch files go to a
temporary folder (``--work`` to keep them).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

RESULTS = Path(__file__).parent / "results"


def main() -> int:
    from guardvla_fuzz import harness as Z

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kinds", default=",".join(Z.KINDS), help=f"comma-separated, of {', '.join(Z.KINDS)}")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--generated", type=int, default=300,
                   help="hypothesis-drawn cases per surface of guardvla_fuzz.generated (eight surfaces)")
    p.add_argument("--work", default=None, help="scratch folder (default: a temporary one, removed)")
    p.add_argument("--out", default=str(RESULTS / "fuzz.json"))
    args = p.parse_args()
    kinds = tuple(k for k in args.kinds.split(",") if k)
    bad = [k for k in kinds if k not in Z.KINDS]
    if bad:
        raise SystemExit(f"unknown kind(s) {bad} (kinds: {', '.join(Z.KINDS)})")
    command = "python benchmarks/fuzz.py " + " ".join(sys.argv[1:])

    def show(row: dict) -> None:
        if not row["ok"]:
            print(f"NOT AS EXPECTED {row['kind']:10s} {row['input'][:60]:60s} expected {row['expected']}, "
                  f"observed {row['observed']}: {row['message'][:120]}", flush=True)

    with tempfile.TemporaryDirectory(prefix="guardvla-fuzz-") as tmp:
        rec = Z.run(Path(args.work or tmp), Path(args.out), kinds, args.seed, command.strip(), on_case=show,
                    generated=args.generated)
    print(Z.table(rec))
    print({k: rec[k] for k in ("cases_total", "generated_cases", "tracebacks", "accepted_bad", "server_errors", "lost",
                               "undetected_tampers", "server_answering_after", "minutes")})
    return 0


if __name__ == "__main__":
    sys.exit(main())
