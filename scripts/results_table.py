#!/usr/bin/env python
"""Markdown tables of the runs ``scripts/sweep.py --results DIR`` recorded (the tables in docs/RESULTS.md).

    python scripts/results_table.py results/test_lift_clean results/test_lift_mixed        # one row per variant
    python scripts/results_table.py results/critic2_lift_scripted --per-seed                 # one row per run
    python scripts/results_table.py results/critic2_lift_scripted --keys success q_bias_mean
    python scripts/results_table.py results/critic_lift_clean results/critic2_lift_scripted --settings  # + "run"

Per variant (the default), each column is the mean +- std over the variant's training seeds followed by the
per-seed values in brackets; success is in percent of the evaluated episodes, with their split (validation or
test) and count in the ``episodes`` column. ``--per-seed`` prints one row per (variant, seed) instead.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

DEFAULT_KEYS = ("success", "q_data_mean", "q_data_max", "mc_return_max", "q_bias_mean", "q_mc_spearman",
                "q_offsupport_minus_data", "decode_mse_posterior", "decode_mse_shuffled")
PERCENT = {"success"}
WHOLE = {"mean_len", "train_s_stage1", "train_s_stage2", "eval_s"}  # steps and seconds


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="+")
    parser.add_argument("--keys", nargs="+", default=list(DEFAULT_KEYS))
    parser.add_argument("--per-seed", action="store_true")
    parser.add_argument("--settings", action="store_true",
                        help="add a column with each run's critic settings (estimator, alpha, T, V target, tau, clip)")
    args = parser.parse_args()
    rows = load_rows(args.folders)
    if not rows:
        raise SystemExit(f"no runs in {args.folders}")
    keys = [k for k in args.keys if any(isinstance(r.get(k), float) for r in rows)]
    by_folder = len(args.folders) > 1  # several folders: say which one each row comes from
    head = [*(["run"] if by_folder else []), "data", "variant", *(["settings"] if args.settings else []),
            "seeds", "episodes", *keys]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    groups: dict[tuple[str, str], list[dict]] = {}
    for row in rows:
        key = (row["_folder"], row["_data"], row["variant"], row["_settings"])
        if args.per_seed:
            groups[(*key, row["seed"])] = [row]
        else:
            groups.setdefault(key, []).append(row)
    for key, group in groups.items():
        cells = [*([key[0]] if by_folder else []), key[1], key[2], *([key[3]] if args.settings else []),
                 ",".join(str(r["seed"]) for r in group), episodes_cell(group)]
        for k in keys:
            vals = [r[k] for r in group if isinstance(r.get(k), float) and r[k] == r[k]]
            if not vals:
                cells.append("-")
            elif len(vals) == 1:
                cells.append(fmt(k, vals[0]))
            else:
                per_seed = ", ".join(fmt(k, v) for v in vals)
                cells.append(f"{fmt(k, float(np.mean(vals)))} +- {fmt(k, float(np.std(vals)))} ({per_seed})")
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
