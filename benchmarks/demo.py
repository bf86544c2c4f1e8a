"""The README's main job, timed as a new user meets it: a fresh clone, the install, ``guardvla demo``, then quick.

    python benchmarks/demo.py [--workdir /tmp/guardvla-fresh] [--skip-quick] [--skip-tests]
                              [--out benchmarks/results/demo.json]

Clones the committed HEAD of this repository into ``--workdir`` (nothing of this checkout's .venv, runs or cache
goes along), runs the README's first command there (``bash scripts/install.sh`` and ``.venv/bin/guardvla demo``,
the default preset), then ``.venv/bin/guardvla demo --preset quick`` and the README's second command (the tests:
``bash scripts/install.sh --dev && .venv/bin/python -m pytest -q``), each timed by the wall clock, and writes
``preset``, ``imprint_method``, ``demo_minutes``, ``quick_minutes``, ``test_minutes`` (with pytest's closing
line), ``install_minutes``, every model's decision
(``models``, ``other_owner_key``, ``quick_models``), the thresholds, the commit and the machine record (``cpu``)
to ``--out``. A stopped run is continued with ``--resume`` (the clone and its caches are kept; the minutes are
then the demo's own summed stage minutes, ``resumed`` says so). ``--quick-only`` measures the quick preset again
in the kept clone, brought to this repository's HEAD (its run and dataset removed first), and replaces only the
quick fields of the report (``quick_commit`` names the commit they were measured at).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def main() -> int:
    from guardvla.config import GuardVLAError
    from guardvla.experiments import fresh_clone as F

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", default="/tmp/guardvla-fresh")
    p.add_argument("--resume", action="store_true", help="keep an existing clone and continue its runs")
    p.add_argument("--skip-quick", action="store_true")
    p.add_argument("--skip-tests", action="store_true")
    p.add_argument("--quick-only", action="store_true", help="measure quick again in the kept clone (see above)")
    p.add_argument("--out", default=str(RESULTS / "demo.json"))
    args = p.parse_args()
    command, work, out = "python benchmarks/demo.py " + " ".join(sys.argv[1:]), Path(args.workdir), Path(args.out)
    try:
        if args.quick_only:
            report = F.quick_again(work / "guardvla", work / "demo.log", out, command)
            print(f"quick {report['quick_minutes']:.1f} min -> {out}")
            return 0
        report = F.run(ROOT, work, out, args.resume, args.skip_quick, args.skip_tests, command)
    except GuardVLAError as e:
        raise SystemExit(str(e)) from None
    wrong = [m["name"] for m in report["models"] + report.get("quick_models", [])
             if (m["role"] == "watermarked") != (m["decision"] == "COPY")]
    print(f"demo {report['demo_minutes']:.1f} min, quick {report.get('quick_minutes', float('nan')):.1f} min on "
          f"{report['cpu']['cpu']}; {'every decision right' if not wrong else 'wrong: ' + ', '.join(wrong)} -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
