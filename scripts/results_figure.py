#!/usr/bin/env python
"""docs/results.png: test success per method and benchmark dataset, mean +- std over training seeds with each
seed's value as a point, from the records ``scripts/benchmark_tasks.py`` and ``scripts/bc_baseline.py`` write.

    python scripts/results_figure.py                     # results/bench_* (+ IN_PROCESS) -> docs/results.png
    python scripts/results_figure.py --out /tmp/r.png results/bench_lift-clean --in-process

GRALP's in-process test runs (``scripts/sweep.py --results`` records; the ``--in-process`` folders, by default
``IN_PROCESS`` when no folder is named) are plotted as the method ``gralp in-process`` (variant ``defaults``;
another variant as ``gralp in-process (<variant>)``), their dataset named by the record's repo id. Records
without rows (figure and diagnosis records) are skipped. Prints the numbers it plots (one line per dataset
and method).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
METHOD_ORDER = ("gralp", "gralp in-process", "act", "diffusion", "bc")
#: scripts/sweep.py test records of GRALP on the datasets where it has no lerobot-train row yet, at the defaults
#: and at the setting chosen on the dataset's validation episodes (docs/RESULTS.md, "PickPlaceCan and the varied
#: demos" and "Mixed PickPlaceCan")
IN_PROCESS = ("test_can_frame0", "test_lift_varied", "test_can_varied", "test_can_varied_ctx4", "test_can_mixed",
              "test_can_mixed_s1long", "test_can_varied_s1long", "test_can_varied_s1long_n8")
#: one colour per method: GRALP's rows in blues, the baselines in other hues (tab10, then tab20's light shades)
COLORS = {"gralp": "C0", "gralp in-process": "#9ecae1", "act": "C1", "diffusion": "C2", "bc": "C3"}


def load(folders: list[Path]) -> dict[str, dict[str, list[float]]]:
    """{dataset: {method: [test success of each seed]}} (test records only)."""
    out: dict[str, dict[str, list[float]]] = {}
    for folder in folders:
        for path in sorted(folder.glob("*.json")):
            record = json.loads(path.read_text())
            if "rows" not in record:
                continue
            in_process = "data" not in record  # a scripts/sweep.py record
            dataset = record["repo_id"].split("/")[-1] if in_process else record["data"]
            for row in record["rows"]:
                if row.get("eval_split") == "test":
                    method = row["variant"]
                    if in_process:
                        method = "gralp in-process" + ("" if method == "defaults" else f" ({method})")
                    out.setdefault(dataset, {}).setdefault(method, []).append(100 * row["success"])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="*", type=Path)
    parser.add_argument("--in-process", nargs="*", type=Path, metavar="FOLDER",
                        help="scripts/sweep.py test records of GRALP (default: IN_PROCESS when no folder is named; "
                             "no value: none)")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "results.png")
    args = parser.parse_args()
    if args.folders:
        folders = args.folders + (args.in_process or [])
    else:
        in_process = args.in_process if args.in_process is not None else [REPO / "results" / n for n in IN_PROCESS]
        folders = sorted((REPO / "results").glob("bench_*")) + [f for f in in_process if f.is_dir()]
    data = load(folders)
    if not data:
        raise SystemExit(f"no test records in {[str(f) for f in folders]}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    datasets = sorted(data)
    methods = [m for m in METHOD_ORDER if any(m in data[d] for d in datasets)]
    methods += sorted({m for d in datasets for m in data[d]} - set(methods))
    palette = [f"C{k}" for k in range(4, 10)] + [plt.get_cmap("tab20")(k) for k in range(3, 20, 2)]
    others = [m for m in methods if m not in COLORS]
    color = {**COLORS, **{m: palette[k % len(palette)] for k, m in enumerate(others)}}
    n_bars = sum(len(data[d]) for d in datasets)
    fig, ax = plt.subplots(figsize=(2.5 + 0.42 * n_bars + 0.4 * len(datasets), 4.2))
    rng = np.random.default_rng(0)  # horizontal jitter of the per-seed points
    labelled: set[str] = set()  # one legend entry per method
    x, ticks = 0.0, []
    for dataset in datasets:  # each dataset's methods side by side, in the order of `methods`
        present = [m for m in methods if data[dataset].get(m)]
        ticks.append(x + (len(present) - 1) / 2)
        for method in present:
            values = data[dataset][method]
            ax.bar(x, np.mean(values), 0.85, yerr=np.std(values) if len(values) > 1 else None, capsize=3,
                   color=color[method], label=None if method in labelled else method)
            labelled.add(method)
            ax.scatter(x + rng.uniform(-0.17, 0.17, len(values)), values, s=12, color="k", zorder=3)
            print(f"{dataset:24s} {method:18s} {np.mean(values):5.1f} +- {np.std(values):4.1f} "
                  f"({', '.join(f'{v:.0f}' for v in values)})")
            x += 1
        x += 0.8  # a gap between datasets
    ax.set_xticks(ticks, datasets, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("test success (%)")
    ax.set_ylim(0, 118)
    ax.set_yticks(range(0, 101, 20))
    ax.set_title("Benchmark (RoboSuite, PointMaze): test success, mean +- std over training seeds, points = seeds")
    handles, labels = ax.get_legend_handles_labels()
    order = sorted(range(len(labels)), key=lambda k: methods.index(labels[k]))
    ax.legend([handles[k] for k in order], [labels[k] for k in order], loc="upper left", bbox_to_anchor=(1.0, 1.0),
              fontsize=7)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
