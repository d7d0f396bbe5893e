"""The model card's ablation table: what each change to the network or its training bought,
every row measured on the same held-out set (the one of ``rt-config/dataset.toml``).

    python -m hvs_tools.ablation --out ../models/dlbvs-ablation.json \
        --row "NAME|CHANGE|COMMAND|REPORT.json" [--row ...] [--append] [--card ../models/dlbvs.md]

REPORT is a training run's ``metrics.json`` or an ``evaluate --json`` report of an exported
model. The rows' figures are copied from the reports, never typed in; ``export`` renders the
file into the model card. ``--append`` keeps the file's rows (a row of the same name is
replaced); ``--card`` also rewrites that card's ablation section in place (without a re-export,
which needs the committed model's training folder).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

#: The columns: (header, subset, band or None for the subset's RMS, or "bias").
COLUMNS = [
    ("all, RMS", "all", None),
    ("fixed target, 0-2 mm", "fixed_target", "0-2 mm"),
    ("held-out targets, 0-2 mm", "conditioned", "0-2 mm"),
    ("held-out targets, 0-0.5 mm", "conditioned", "0-0.5 mm"),
    ("held-out targets, mean bias", "conditioned", "bias"),
]


def figures(report: dict) -> list[float | None]:
    """The table's numbers (mm) from a held-out report (``evaluate.heldout_report``)."""
    out = []
    for _, subset, band in COLUMNS:
        r = report.get(subset, {})
        if band is None:
            out.append(r.get("rms_mm"))
        elif band == "bias":
            out.append(r.get("bias_at_target", {}).get("mean_abs_mm"))
        else:
            out.append(r.get("bands", {}).get(band, {}).get("rms_mm"))
    return out


def load_report(path: Path) -> dict:
    value = json.loads(path.read_text())
    return value["heldout"] if "heldout" in value else value


def render(rows: list[dict]) -> list[str]:
    """Markdown lines of the table (figures in mm)."""
    head = "| change | " + " | ".join(h for h, _, _ in COLUMNS) + " | made by |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    for r in rows:
        cells = ["-" if v is None else f"{v:.3f}" for v in r["figures_mm"]]
        lines.append(f"| **{r['name']}**: {r['change']} | " + " | ".join(cells) + f" | `{r['command']}` |")
    return lines


TITLE = "## Ablation (held-out tendon error, mm; every row on the same held-out set)"


def section(rows: list[dict]) -> list[str]:
    """The model card's ablation section."""
    return [TITLE, *render(rows), ""]


def replace_section(card: str, rows: list[dict]) -> str:
    """``card`` (markdown) with its ablation section replaced by the table of ``rows``."""
    lines = card.split("\n")
    if TITLE not in lines:
        raise ValueError(f"no line {TITLE!r} in the card")
    start = lines.index(TITLE)
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
    return "\n".join(lines[:start] + section(rows) + lines[end:])


def merge(old: list[dict], new: list[dict]) -> list[dict]:
    """``old`` with each row of ``new`` replacing the row of its name, or appended."""
    rows = list(old)
    for r in new:
        names = [o["name"] for o in rows]
        if r["name"] in names:
            rows[names.index(r["name"])] = r
        else:
            rows.append(r)
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="the ablation file (JSON)")
    p.add_argument("--row", action="append", required=True, help="NAME|CHANGE|COMMAND|REPORT.json")
    p.add_argument("--append", action="store_true", help="keep the rows already in --out")
    p.add_argument("--card", type=Path, help="rewrite this model card's ablation section too")
    args = p.parse_args(argv)
    rows = []
    for spec in args.row:
        parts = spec.split("|")
        if len(parts) != 4:
            raise SystemExit(f"--row {spec!r}: expected NAME|CHANGE|COMMAND|REPORT.json")
        name, change, command, report = parts
        rows.append({"name": name, "change": change, "command": command,
                     "columns": [h for h, _, _ in COLUMNS],
                     "figures_mm": figures(load_report(Path(report)))})
    out = Path(args.out)
    if args.append and out.is_file():
        rows = merge(json.loads(out.read_text())["rows"], rows)
    if args.card is not None:
        try:
            card = replace_section(args.card.read_text(), rows)
        except (OSError, ValueError) as e:
            raise SystemExit(f"{args.card}: {e}") from e
    out.write_text(json.dumps({"rows": rows}, indent=2) + "\n")
    if args.card is not None:
        args.card.write_text(card)
    print("\n".join(render(rows)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
