"""Markdown table of `python -m sim ope --json` files: bias, RMSE and coverage per target and estimator.

    python docs/scripts/ope_table.py RESULT.json [RESULT.json ...]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ESTIMATORS = ("ips", "snips", "dr")


def _cell(s: dict[str, object]) -> str:
    if not s["identifiable"]:
        return "not identifiable"
    return f"{s['bias']:+.1f} ({s['bias_se']:.1f}) / {s['rmse']:.1f} / {s['coverage']:.3f}"


def table(paths: list[str]) -> str:
    head = ("| simulator | logging | target | truth | ESS | unsupported | "
            + " | ".join(f"{e.upper()}: bias (SE) / RMSE / coverage" for e in ESTIMATORS) + " | DR RMSE <= IPS (DR / IPS) |")
    rows = [head, "|" + " --- |" * (7 + len(ESTIMATORS))]
    for path in paths:
        doc = json.loads(Path(path).read_text())
        for t in doc["targets"]:
            est = t["estimators"]
            ok = "-"
            if est["ips"]["identifiable"] and est["dr"]["identifiable"]:
                ratio = est["dr"]["rmse"] / est["ips"]["rmse"]
                ok = ("yes" if est["dr"]["rmse"] <= est["ips"]["rmse"] else "**no**") + f" ({ratio:.3f})"
            rows.append(
                f"| {doc['simulator']} | {doc['logging']['name']} | {t['name']} | {t['truth']:.1f} | {t['ess']:.0f} | "
                f"{t['unsupported_share']:.3f} | " + " | ".join(_cell(est[e]) for e in ESTIMATORS) + f" | {ok} |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(table(sys.argv[1:]))
