#!/usr/bin/env python
"""docs/results.png: test success per method and benchmark dataset, mean +- std over training seeds with each
seed's value as a point, from the records ``scripts/benchmark_tasks.py`` and ``scripts/bc_baseline.py`` write.

    python scripts/results_figure.py                     # results/bench_* -> docs/results.png
    python scripts/results_figure.py --out /tmp/r.png results/bench_lift-clean

Prints the numbers it plots (one line per dataset and method).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
METHOD_ORDER = ("gralp", "act", "diffusion", "bc")


def load(folders: list[Path]) -> dict[str, dict[str, list[float]]]:
    """{dataset: {method: [test success of each seed]}} (test records only)."""
    out: dict[str, dict[str, list[float]]] = {}
    for folder in folders:
        for path in sorted(folder.glob("*.json")):
            record = json.loads(path.read_text())
            for row in record["rows"]:
                if row.get("eval_split") == "test":
                    out.setdefault(record["data"], {}).setdefault(row["variant"], []).append(100 * row["success"])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="*", type=Path)
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "results.png")
    args = parser.parse_args()
    folders = args.folders or sorted((REPO / "results").glob("bench_*"))
    data = load(folders)
    if not data:
        raise SystemExit(f"no test records in {[str(f) for f in folders]}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    datasets = sorted(data)
    methods = [m for m in METHOD_ORDER if any(m in data[d] for d in datasets)]
    methods += sorted({m for d in datasets for m in data[d]} - set(methods))
    width = 0.8 / len(methods)
    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(datasets) * len(methods) / 3, 3.6))
    rng = np.random.default_rng(0)  # horizontal jitter of the per-seed points
    labelled: set[str] = set()  # one legend entry per method
    for j, method in enumerate(methods):
        for i, dataset in enumerate(datasets):
            values = data[dataset].get(method)
            if not values:
                continue
            x = i + (j - (len(methods) - 1) / 2) * width
            ax.bar(x, np.mean(values), width * 0.9, yerr=np.std(values) if len(values) > 1 else None, capsize=3,
                   color=f"C{j}", alpha=0.6, label=None if method in labelled else method)
            labelled.add(method)
            ax.scatter(x + rng.uniform(-width / 5, width / 5, len(values)), values, s=12, color="k", zorder=3)
            print(f"{dataset:22s} {method:10s} {np.mean(values):5.1f} +- {np.std(values):4.1f} "
                  f"({', '.join(f'{v:.0f}' for v in values)})")
    ax.set_xticks(range(len(datasets)), datasets)
    ax.set_ylabel("test success (%)")
    ax.set_ylim(0, 118)
    ax.set_yticks(range(0, 101, 20))
    ax.set_title("RoboSuite benchmark: mean +- std over training seeds, points = seeds")
    ax.legend(loc="upper right", fontsize=8, ncols=len(methods))
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
