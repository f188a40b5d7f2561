"""Two evaluations of one dataset, paired by pile:
python -m tools.compare BASE.json OTHER.json [--metrics mpq,msq_occ] [--json]

BASE and OTHER are records of `python -m perception.evaluate --json` on the same frames (two
checkpoints, or two decodings of one). For each metric: both means over piles, and OTHER minus
BASE pile by pile, with the standard error of that mean difference and the piles where OTHER is
higher and lower. The piles of one dataset differ far more among themselves than two models
differ, so the paired difference is what tells a change from chance; a difference within two
standard errors of zero is not one.

Records of different frames cannot be paired: the same pile generated on two machines is not
the same pile (records/RESULTS.md, Data), so the piles and the frame counts must agree.
Exit status 2 on a usage error or records that cannot be paired.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict
from pathlib import Path

from perception.evaluate import METRIC_KEYS, json_safe
from perception.metrics import nanmean, paired_difference
from scenes.cli import Parser


class RecordError(ValueError):
    """A record that is not an evaluation, or two that do not score the same frames."""


def read_record(path: Path) -> dict:
    try:
        record = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise RecordError(f"cannot read {path}: {e}") from e
    piles = record.get("piles") if isinstance(record, dict) else None
    if not isinstance(piles, dict) or not piles or not all(
            isinstance(v, dict) and "mpq" in v for v in piles.values()):
        raise RecordError(f"{path} holds no per-pile figures (expected the output of "
                          "python -m perception.evaluate --json)")
    return record


def compare(base: dict, other: dict, metrics: tuple[str, ...] = METRIC_KEYS) -> dict:
    """Per metric: the two means over piles and the paired difference (fractions, as the
    records hold them). Raises RecordError when the two do not score the same frames."""
    if set(base["piles"]) != set(other["piles"]):
        only = sorted(set(base["piles"]) ^ set(other["piles"]))
        raise RecordError(f"the records score different piles ({len(only)} in one only, "
                          f"e.g. {only[0]})")
    if base.get("n_frames") != other.get("n_frames"):
        raise RecordError(f"the records score different frames ({base.get('n_frames')} against "
                          f"{other.get('n_frames')}): evaluate both on the same dataset")
    rows = {}
    for m in metrics:
        b = {p: r.get(m) for p, r in base["piles"].items()}
        o = {p: r.get(m) for p, r in other["piles"].items()}
        if all(v is None for v in b.values()) or all(v is None for v in o.values()):
            continue  # e.g. the semantic mIoUs of a record made without them
        d = paired_difference(b, o)
        rows[m] = {"base": nanmean([v for v in b.values() if v is not None]),
                   "other": nanmean([v for v in o.values() if v is not None]),
                   "difference": asdict(d)}
    return {"piles": len(base["piles"]), "n_frames": base.get("n_frames"), "metrics": rows}


def _report(result: dict, base_name: str, other_name: str) -> str:
    def pct(x: float) -> str:
        return "-" if math.isnan(x) else f"{100 * x:.2f}"

    lines = [f"other: {other_name}", f"base:  {base_name}", "",
             "| metric | base | other | other - base, paired by pile | higher | lower |",
             "|---|---|---|---|---|---|"]
    for m, r in result["metrics"].items():
        d = r["difference"]
        diff = ("-" if math.isnan(d["mean"]) else
                f"{100 * d['mean']:+.2f} ± {pct(d['standard_error'])}")
        lines.append(f"| {m} | {pct(r['base'])} | {pct(r['other'])} | {diff} | {d['higher']} | "
                     f"{d['lower']} |")
    lines.append(f"{result['piles']} piles, {result['n_frames']} frames; figures in %, "
                 "± the standard error of the mean difference")
    return "\n".join(lines)


def _metrics(text: str) -> tuple[str, ...]:
    names = tuple(dict.fromkeys(m.strip() for m in text.split(",") if m.strip()))
    unknown = [m for m in names if m not in METRIC_KEYS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown metric {','.join(unknown) or repr(text)}; "
                                         f"valid: {', '.join(METRIC_KEYS)}, comma-separated")
    return names


def main(argv=None) -> int:
    p = Parser(prog="python -m tools.compare",
               description="Two evaluations of one dataset, paired by pile.")
    p.add_argument("base", type=Path, help="perception.evaluate --json record to compare against")
    p.add_argument("other", type=Path, help="perception.evaluate --json record of the change")
    p.add_argument("--metrics", type=_metrics, default=METRIC_KEYS, metavar="M[,M...]",
                   help=f"which figures (default: all of {', '.join(METRIC_KEYS)})")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    args = p.parse_args(argv)
    try:
        base, other = read_record(args.base), read_record(args.other)
        result = compare(base, other, args.metrics)
    except RecordError as e:
        print(f"tools.compare: error: {e}", file=sys.stderr)
        return 2
    if base.get("decoding") != other.get("decoding"):
        print("tools.compare: note: the records decode the detections differently",
              file=sys.stderr)
    result["base"], result["other"] = str(args.base), str(args.other)
    print(json.dumps(json_safe(result)) if args.json else
          _report(result, str(args.base), str(args.other)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
