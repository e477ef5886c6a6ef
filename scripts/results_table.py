#!/usr/bin/env python
"""Markdown tables of the runs ``scripts/sweep.py --results DIR`` recorded (the tables in docs/RESULTS.md).

    python scripts/results_table.py results/test_lift_clean results/test_lift_mixed        # one row per variant
    python scripts/results_table.py results/critic2_lift_scripted --per-seed                 # one row per run
    python scripts/results_table.py results/critic2_lift_scripted --keys success q_bias_mean
    python scripts/results_table.py results/test_lift_clean --variants std_floor_0.01         # some variants only
    python scripts/results_table.py results/critic_lift_clean results/critic2_lift_scripted --settings  # + "run"
    python scripts/results_table.py --summary docs/results_summary.json   # the README's one table: data x method
    python scripts/results_table.py --summary docs/results_summary.json --train-minutes   # its training times

Per variant (the default), each column is the mean +- std over the variant's training seeds followed by the
per-seed values in brackets; success is in percent of the evaluated episodes, with their split (validation or
test) and count in the ``episodes`` column. ``--per-seed`` prints one row per (variant, seed) instead.

Every generated table of a document is preceded by a marker line holding this script's arguments,
``<!-- results_table: results/test_lift_clean --keys success mean_len -->``:

    python scripts/results_table.py --check docs/RESULTS.md   # exit 1 (and a diff) if a table and results/ disagree
    python scripts/results_table.py --write docs/RESULTS.md   # regenerate every marked table in place

``--check`` needs no training (CI runs it, ``tests/test_results_doc.py``).
"""

from __future__ import annotations

import argparse
import difflib
import json
import re
import shlex
import sys
from pathlib import Path

import numpy as np

DEFAULT_KEYS = ("success", "q_data_mean", "q_data_max", "mc_return_max", "q_bias_mean", "q_mc_spearman",
                "q_offsupport_minus_data", "decode_mse_posterior", "decode_mse_shuffled")
PERCENT = {"success", "validation_success"}
#: steps and seconds
WHOLE = {"mean_len", "train_s_stage1", "train_s_stage2", "eval_s", "train_s", "chosen_step", "steps_to_goal"}
MIN_SEEDS = 3  # training seeds a headline number needs (docs/method.md, "Evaluation protocol")


def load_rows(folders: list[str]) -> list[dict]:
    rows = []
    for folder in folders:
        for path in sorted(Path(folder).glob("*.json")):
            record = json.loads(path.read_text())
            for row in record["rows"]:
                rows.append({**row, "_data": record.get("repo_id", ""), "_folder": Path(folder).name,
                             "_settings": settings_cell(row)})
    return rows


def settings_cell(row: dict) -> str:
    """The critic settings of a run: estimator, alpha, temperature, what V regresses on, Polyak rate, clip."""
    c = row.get("config")
    if c is None:
        return ", ".join(f"{k}={v}" for k, v in {**row.get("overrides", {}), **row.get("acting", {})}.items())
    cql = f"{c['cql_estimator']} a={c['cql_alpha']:g} T={c['cql_temperature']:g}" if c["use_cql"] else "no CQL"
    extra = [f"expectile {c['expectile']:g}"] if c["expectile"] != 0.7 else []
    extra += [f"{c['decode_starts']} starts"] if c["decode_starts"] != 1 else []
    extra += ["no CEM"] if not c["use_cem"] else []
    clip = f"{row.get('clip', '?')} clip"
    return ", ".join([cql, f"V on {c['value_target']}", f"tau={c['target_update_tau']:g}", clip, *extra])


def fmt(key: str, value: float) -> str:
    if key in PERCENT:
        return f"{100 * value:.0f}%"
    return f"{value:.0f}" if key in WHOLE else f"{value:.2f}"


def episodes_cell(rows: list[dict]) -> str:
    splits = {r.get("eval_split") for r in rows if "success" in r}
    if not splits:
        return "-"
    n = sorted({len(r.get("successes", [])) for r in rows if "success" in r})
    return f"{'/'.join(sorted(s for s in splits if s))} x {'/'.join(map(str, n))}"


MARKER = re.compile(r"^<!-- results_table: (.*) -->$")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folders", nargs="*")
    p.add_argument("--keys", nargs="+", default=list(DEFAULT_KEYS))
    p.add_argument("--per-seed", action="store_true")
    p.add_argument("--variants", nargs="+", metavar="NAME", help="only the rows of these variants")
    p.add_argument("--settings", action="store_true",
                   help="add a column with each run's critic settings (estimator, alpha, T, V target, tau, clip)")
    p.add_argument("--check", metavar="DOC",
                   help="compare every marked table of DOC with results/; exit 1 on a difference")
    p.add_argument("--write", metavar="DOC", help="regenerate every marked table of DOC in place")
    p.add_argument("--summary", metavar="SPEC",
                   help="one row per dataset and one column per method, as the JSON file SPEC picks the runs")
    p.add_argument("--train-minutes", action="store_true",
                   help="with --summary: per method, the range of training minutes of the runs it shows")
    return p


def table(args: argparse.Namespace) -> list[str]:
    """The markdown table (lines) of the runs in ``args.folders``."""
    rows = [r for r in load_rows(args.folders) if not args.variants or r["variant"] in args.variants]
    if not rows:
        raise SystemExit(f"no runs in {args.folders}" + (f" of variants {args.variants}" if args.variants else ""))
    keys = [k for k in args.keys if any(isinstance(r.get(k), float) for r in rows)]
    by_folder = len(args.folders) > 1  # several folders: say which one each row comes from
    head = [*(["run"] if by_folder else []), "data", "variant", *(["settings"] if args.settings else []),
            "seeds", "episodes", *keys]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        key = (row["_folder"], row["_data"], row["variant"], row["_settings"])
        if args.per_seed:
            groups[(*key, row["seed"])] = [row]
        else:
            groups.setdefault(key, []).append(row)
    for key, group in groups.items():
        cells = [*([key[0]] if by_folder else []), key[1], key[2], *([key[3]] if args.settings else []),
                 ",".join(str(r["seed"]) for r in group), episodes_cell(group)]
        cells += [seeds_cell(k, group) for k in keys]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def seeds_cell(key: str, group: list[dict]) -> str:
    """``key`` over a group of runs: mean +- std over the seeds with the per-seed values, one value, or "-"."""
    vals = [r[key] for r in group if isinstance(r.get(key), float) and r[key] == r[key]]
    if not vals:
        return "-"
    if len(vals) == 1:
        return fmt(key, vals[0])
    per_seed = ", ".join(fmt(key, v) for v in vals)
    return f"{fmt(key, float(np.mean(vals)))} +- {fmt(key, float(np.std(vals)))} ({per_seed})"


def summary_rows(spec: dict, spec_path: str):
    """Each row of a summary spec (:func:`summary` has the spec's format) with its cells' test runs, a dict
    column -> runs (None for a column the row leaves out), the runs checked as the summary shows them: one per
    training seed, each with the spec's test episodes."""
    for row in spec["rows"]:
        where = f"{spec_path}: row {row['data']!r}"
        unknown = set(row["cells"]) - set(spec["columns"])
        if unknown:
            raise SystemExit(f"{where} names columns {sorted(unknown)} not in {spec['columns']}")
        groups: dict[str, list[dict] | None] = {}
        for column in spec["columns"]:
            cell = row["cells"].get(column)
            if cell is None:
                groups[column] = None
                continue
            group = [r for r in load_rows([cell["runs"]])
                     if r["variant"] == cell["variant"] and r.get("eval_split") == "test"]
            if not group:
                raise SystemExit(f"{where}, column {column!r}: no test runs of variant {cell['variant']!r} in "
                                 f"{cell['runs']}")
            counts = sorted({len(r.get("successes", [])) for r in group})
            if "episodes" in spec and counts != [spec["episodes"]]:
                raise SystemExit(f"{where}, column {column!r}: the runs of {cell['runs']} evaluated {counts} test "
                                 f"episodes, the summary says {spec['episodes']}")
            seeds = [r["seed"] for r in group]
            if len(set(seeds)) != len(seeds):
                raise SystemExit(f"{where}, column {column!r}: {cell['runs']} holds several test runs of variant "
                                 f"{cell['variant']!r} for one seed (seeds {sorted(seeds)}): which one to show?")
            groups[column] = group
        yield row, groups


def summary(spec_path: str) -> list[str]:
    """The one-table summary a spec file describes: one row per dataset, one column per method, test runs only.

    The spec (JSON) holds ``columns`` (the method names), ``rows`` (each a ``data`` label, an optional
    ``setting`` and ``goal`` and ``cells``: per column the ``runs`` folder, the ``variant`` in it and an optional
    ``mark``, a footnote sign set after the value), an optional ``setting_column`` (the heading of the rows'
    ``setting`` texts, shown after ``data``), an optional ``episodes`` (the test episodes every run must have
    evaluated) and an optional ``key`` (default ``success``). A cell counts the
    variant's test runs (``eval_split`` test), one per training seed; a cell without such runs, or with two
    runs of one seed, is an error: the summary never shows a value it cannot regenerate or one it would have
    to pick. A column a row leaves out reads "not run".
    """
    spec = json.loads(Path(spec_path).read_text())
    key, columns, setting = spec.get("key", "success"), spec["columns"], spec.get("setting_column")
    goals = any("goal" in row for row in spec["rows"])
    head = ["data", *([setting] if setting else []), *columns, *(["goal"] if goals else [])]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row, groups in summary_rows(spec, spec_path):
        cells = [row["data"], *([row.get("setting", "")] if setting else [])]
        for column, group in groups.items():
            if group is None:
                cells.append("not run")
                continue
            # the protocol's headline needs three seeds: a cell with fewer says how many it has
            seeds = len(group)
            few = f" ({seeds} seed{'s' if seeds > 1 else ''})" if seeds < MIN_SEEDS else ""
            cells.append(seeds_cell(key, group) + few + row["cells"][column].get("mark", ""))
        lines.append("| " + " | ".join(cells + ([row.get("goal", "")] if goals else [])) + " |")
    return lines


def summary_train_minutes(spec_path: str) -> list[str]:
    """Per column of the summary, the range of its runs' training wall-clock in minutes (``train_s``, or the two
    stages' ``train_s_stage1 + train_s_stage2`` of in-process runs), over every run its cells show."""
    spec = json.loads(Path(spec_path).read_text())
    minutes: dict[str, list[float]] = {column: [] for column in spec["columns"]}
    untimed: dict[str, int] = dict.fromkeys(spec["columns"], 0)
    runs = [(column, r) for _, groups in summary_rows(spec, spec_path) for column, group in groups.items()
            for r in group or []]
    for column, r in runs:
        seconds = r.get("train_s")
        if not isinstance(seconds, (int, float)):
            seconds = r.get("train_s_stage1", float("nan")) + r.get("train_s_stage2", float("nan"))
        if seconds == seconds:
            minutes[column].append(seconds / 60)
        else:  # evaluated a model it loaded (sweep.py --load): its training time is in another record
            untimed[column] += 1
    lines = []
    for column, m in minutes.items():
        n = untimed[column]
        loaded = f"{n} run{'s' * (n != 1)} evaluated loaded models, their training recorded elsewhere"
        if m:
            lines.append(f"{column}: {min(m):.0f}-{max(m):.0f} minutes of training per run ({len(m)} "
                         f"run{'s' * (len(m) != 1)}" + (f"; {loaded})" if n else ")"))
        elif n:
            lines.append(f"{column}: no training time ({loaded})")
    return lines


def regenerate(doc: Path) -> tuple[list[str], list[str]]:
    """(the document's lines, the lines with every marked table regenerated from results/)."""
    old = doc.read_text().splitlines()
    new, i = [], 0
    while i < len(old):
        new.append(old[i])
        if match := MARKER.match(old[i]):
            i += 1
            while i < len(old) and old[i].startswith("|"):  # the table below the marker
                i += 1
            args = parser().parse_args(shlex.split(match.group(1)))
            new.extend(summary(args.summary) if args.summary else table(args))
            continue
        i += 1
    return old, new


def main() -> None:
    args = parser().parse_args()
    doc = args.check or args.write
    if doc:
        old, new = regenerate(Path(doc))
        markers = sum(bool(MARKER.match(line)) for line in old)
        if args.write:
            Path(doc).write_text("\n".join(new) + "\n")
            print(f"{doc}: {markers} tables regenerated")
            return
        diff = list(difflib.unified_diff(old, new, f"{doc}", "from results/", lineterm=""))
        if diff:
            print("\n".join(diff))
            sys.exit(f"{doc}: tables disagree with results/ (regenerate: scripts/results_table.py --write {doc})")
        print(f"{doc}: {markers} tables agree with results/")
        return
    if args.train_minutes and not args.summary:
        parser().error("--train-minutes needs --summary SPEC")
    if args.summary:
        print("\n".join(summary_train_minutes(args.summary) if args.train_minutes else summary(args.summary)))
        return
    if not args.folders:
        parser().error("give result folders, --summary SPEC, --check DOC or --write DOC")
    print("\n".join(table(args)))


if __name__ == "__main__":
    main()
