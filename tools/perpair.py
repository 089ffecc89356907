"""Per-pair records of an `imp eval --json` report: pose error, correct matches, blocks run.

    python tools/perpair.py eval.json --set strecha_wide [--grep herzjesu] [--methods imp,eimp]

The model card's per-pair figures (the Herz-Jesus pairs of strecha_wide) are these lines: one
per pair and method, `name0 name1 method error correct/matches blocks`, the error in degrees
(pose sets) or pixels (homography sets), `fail` for a failure. Reads the report only; needs
nothing beyond the standard library.
"""

from __future__ import annotations

import argparse
import json
import sys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("report", help="an imp eval --json (or imp validate --json) report")
    parser.add_argument("--set", dest="set_name", required=True, help="the set to list")
    parser.add_argument("--grep", default="", help="only pairs whose image names contain this text")
    parser.add_argument("--methods", default="", help="comma-separated methods (default: all)")
    args = parser.parse_args(argv)
    with open(args.report, encoding="utf-8") as f:
        report = json.load(f)
    sets = {s["name"]: s for s in report["sets"]}
    if args.set_name not in sets:
        print(f"error: no set {args.set_name!r}; the report has {', '.join(sets)}", file=sys.stderr)
        return 1
    methods = {m for m in args.methods.split(",") if m}
    for r in sets[args.set_name]["pairs"]:
        if methods and r["method"] not in methods:
            continue
        if args.grep not in r["name0"] and args.grep not in r["name1"]:
            continue
        error = "fail" if r["error"] is None else f"{r['error']:.1f}"
        print(f"{r['name0']} {r['name1']} {r['method']} {error} {r['num_correct']}/{r['num_matches']} {r['blocks']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
