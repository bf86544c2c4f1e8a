"""The claimant's forgery after the fact: imprint keys drawn against innocent models until one calls them a copy
(p <= alpha), and what verify says of the forged key with no commitment, with the forger's own commitment made
after the suspect, and with the owner's commitment copied in; beside it the owner's committed key on the released
watermarked model. Writes benchmarks/results/forgery.json with the machine record.

    python benchmarks/forgery.py [--preset default] [--set KEY=VALUE ...] [--suspects heldout-clean-1,noise-1]
        [--budget 4000000]
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from guardvla.config import apply_overrides
from guardvla.experiments import forgery
from guardvla.guard.report import fmt_p
from guardvla.io import atomic_write_json
from guardvla.run.presets import get_preset

RESULTS = Path(__file__).parent / "results"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="default")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--suspects", default="heldout-clean-1,noise-1", help="innocent models of the run")
    p.add_argument("--budget", type=int, default=4_000_000, help="the most imprint keys drawn per suspect")
    p.add_argument("--out", default=str(RESULTS / "forgery.json"))
    args = p.parse_args()
    if args.budget < 1:
        raise SystemExit(f"--budget must be >= 1, got {args.budget}")
    cfg = apply_overrides(get_preset(args.preset), args.overrides)
    command = ("python benchmarks/forgery.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])).strip()
    rec = forgery.run(cfg, [s for s in args.suspects.split(",") if s], args.budget, command)
    atomic_write_json(Path(args.out), rec)
    for r in rec["rows"]:
        s, v = r["search"], r["verify"]
        print(f"{r['suspect']}: {s['draws']} draws in {s['seconds']:.0f} s ({s['us_per_draw']:.0f} us each), "
              f"p {fmt_p(s['p_value'])}; verify: " + ", ".join(f"{k} {x['decision']}" for k, x in v.items()))
    o = rec["owner"]
    print(f"owner's committed key on the watermarked model: {o['decision']} p {fmt_p(o['p_value'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
