"""An experiment's outputs: `<name>.md` (the table), `<name>.csv`, `<name>.json` and PNG plots.

Every value is `mean ± std` over the seeds (sample std; the mean alone for one seed). The
Markdown states the command, the hardware, the budget and the seeds, so a pasted table says
where it came from.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

import numpy as np

from ltfed.experiments.presets import (BUDGETS, CLOSED_LOOP_METRICS, DECOMPOSITION_CAPTION, HONESTY,
                                       METRICS, Table)
from ltfed.experiments.runner import ExperimentResult, aggregate
from ltfed.io import write_json, write_text
from ltfed.plots import save_png, subplots
from ltfed.run.pipeline import hardware


def format_stat(stat: dict[str, Any], digits: int) -> str:
    """'0.0181 ± 0.0012' (several seeds), '0.0181' (one), '-' (none); digits 0: an integer with commas,
    its ± only where the seeds differ."""
    mean, std = stat.get("mean"), stat.get("std")
    if mean is None:
        return "-"
    if digits == 0:
        text = f"{mean:,.0f}"
        return text + (f" ± {std:,.0f}" if std else "")
    text = f"{mean:.{digits}f}"
    return text + (f" ± {std:.{digits}f}" if std is not None else "")


def cell_text(row: dict[str, Any], key: str) -> str:
    if key in CLOSED_LOOP_METRICS and not row["reads_steering"]:
        return "="  # reads no previous steering: closed loop is the ground-truth-history number
    return format_stat(row[key], METRICS[key][2])


def markdown_table(table: Table, rows: list[dict[str, Any]]) -> str:
    header = [table.row_header, table.column_header, "model", "federation", *(METRICS[k][0] for k in table.metrics)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        values = [row["row"], row["column"], f"`{row['model']}`", row["federation"],
                  *(cell_text(row, k) for k in table.metrics)]
        lines.append("| " + " | ".join(values) + " |")
    return "\n".join(lines)


OURS = "LTTD (ours)"
PAIRED_METRICS = ("rmse_gt", "rmse_cl")


def paired_differences(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """For every row beside `OURS`'s in the same column: per seed, (its RMSE - LTTD's RMSE), with the mean
    and sample std of those differences and how many seeds LTTD is at or below it (positive = LTTD better).

    Pairing seed by seed removes what the seeds share (the world, the split), so a difference smaller than
    either row's own std can still be consistent."""
    ours = {row["column"]: row for row in rows if row["row"] == OURS}
    out = []
    for row in rows:
        mine = ours.get(row["column"])
        if mine is None or row is mine:
            continue
        entry = {"row": row["row"], "column": row["column"]}
        for key in PAIRED_METRICS:
            theirs = key
            if key in CLOSED_LOOP_METRICS and not row["reads_steering"]:
                theirs = CLOSED_LOOP_METRICS[key]  # reads no steering: its closed loop is its gt-history error
            # one table's rows come from one plan, so their values are listed in the same seed order
            differences = [t - o for t, o in zip(row[theirs]["values"], mine[key]["values"])]
            entry[key] = {**aggregate(differences), "lttd_wins": sum(d >= 0 for d in differences)}
        out.append(entry)
    return out


def paired_markdown(differences: list[dict[str, Any]]) -> str:
    lines = [f"| method | column | RMSE (gt) minus {OURS}'s | LTTD at or below (seeds) | "
             f"RMSE (closed loop) minus {OURS}'s | LTTD at or below (seeds) |", "|---|---|---|---|---|---|"]
    for d in differences:
        cells = []
        for key in PAIRED_METRICS:
            stat = d[key]
            text = format_stat(stat, 4) if stat["mean"] is None else _signed(stat)
            cells += [text, f"{stat['lttd_wins']}/{stat['n']}"]
        lines.append(f"| {d['row']} | {d['column']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _signed(stat: dict[str, Any]) -> str:
    text = f"{stat['mean']:+.4f}"
    return text + (f" ± {stat['std']:.4f}" if stat["std"] is not None else "")


def _provenance(result: ExperimentResult, command: str, seeds: list[int]) -> str:
    budget = BUDGETS.get(result.budget)
    return (f"Command: `{command}`  \nHardware: {hardware()}  \n"
            f"Budget: {budget.note if budget else result.budget}  \n"
            f"Seeds: {len(seeds)} ({', '.join(map(str, seeds)) or '-'}); values are mean ± sample std over them.  \n"
            f"This invocation: {len(result.ran)} run(s) trained or resumed, {len(result.reused)} finished run(s) "
            f"read back, {result.seconds:.0f} s.\n")


def write_table(table: Table, result: ExperimentResult, *, command: str) -> str:
    """Write `<name>.md/.csv/.json` and `<name>_rmse.png`, `<name>_params.png`; returns the Markdown."""
    out = result.out_dir
    out.mkdir(parents=True, exist_ok=True)
    seeds = sorted({s for row in result.rows for s in row["seeds"]})
    differences = paired_differences(result.rows)
    paired = ""
    if differences:
        paired = (f"\nPaired per seed, each row against {OURS} in the same column (positive: LTTD's error is "
                  f"lower; `n/m`: the seeds where LTTD is at or below it):\n\n{paired_markdown(differences)}\n")
    text = (f"# {table.title}\n\n{_provenance(result, command, seeds)}\n{table.caption}\n\n"
            f"{markdown_table(table, result.rows)}\n{paired}\n{HONESTY} RMSE and MAE in radians, pooled over "
            f"every test frame of the held-out episodes. Each cell's runs: `cells/<cell>/seed<S>/` (config, "
            f"metrics, checkpoints, report, plots).\n")
    write_text(out / f"{table.name}.md", text)
    write_text(out / f"{table.name}.csv", table_csv(result.rows))
    write_json(out / f"{table.name}.json", {
        "experiment": table.name, "title": table.title, "caption": table.caption, "budget": result.budget,
        "seeds": seeds, "command": command, "hardware": hardware(), "wall_seconds": result.seconds,
        "ran": [str(p) for p in result.ran], "reused": [str(p) for p in result.reused], "rows": result.rows,
        "paired_differences": differences,
    })
    plot_rmse(table, result.rows, out / f"{table.name}_rmse.png")
    plot_params(table, result.rows, out / f"{table.name}_params.png")
    print(f"\n{text}\nwrote {out}/{table.name}.md, .csv, .json, _rmse.png, _params.png")
    return text


def table_csv(rows: list[dict[str, Any]]) -> str:
    """One line per cell: labels, then `<metric>_mean` and `<metric>_std` for every metric."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["row", "column", "cell", "model", "federation", "scenario", "reads_steering", "n_seeds",
                     *(f"{k}_{s}" for k in METRICS for s in ("mean", "std"))])
    for row in rows:
        stats = [row[k].get(s) for k in METRICS for s in ("mean", "std")]
        writer.writerow([row["row"], row["column"], row["cell"], row["model"], row["federation"], row["scenario"],
                         row["reads_steering"], len(row["seeds"]), *("" if v is None else v for v in stats)])
    return buffer.getvalue()


# ----------------------------------------------------------------------------- plots


def _label(row: dict[str, Any]) -> str:
    return f"{row['row']} / {row['column']}"


def plot_rmse(table: Table, rows: list[dict[str, Any]], out: Path) -> None:
    """Test RMSE per cell, ground-truth history and closed loop side by side (error bars: std over seeds)."""
    fig, ax = subplots(figsize=(8, 0.35 * len(rows) + 1.5))
    y = np.arange(len(rows))
    for offset, key, name in ((-0.2, "rmse_gt", "ground-truth history"), (0.2, "rmse_cl", "closed loop")):
        means = [r[key]["mean"] or 0.0 for r in rows]
        errors = [r[key]["std"] or 0.0 for r in rows]
        ax.barh(y + offset, means, height=0.4, xerr=errors, label=name)
    ax.set_yticks(y, [_label(r) for r in rows], fontsize=8)
    ax.invert_yaxis()
    ax.set(xlabel="test RMSE (rad)", title=table.title)
    ax.grid(axis="x", alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0))
    save_png(fig, out)


def plot_params(table: Table, rows: list[dict[str, Any]], out: Path) -> None:
    """Test RMSE (ground-truth history) against trainable parameters; models without any at x = 1."""
    fig, ax = subplots(figsize=(7, 4.5))
    for row in rows:
        x = max(row["params"]["mean"] or 0.0, 1.0)
        y = row["rmse_gt"]["mean"]
        if y is None:
            continue
        ax.errorbar([x], [y], yerr=[row["rmse_gt"]["std"] or 0.0], marker="o", capsize=3)
        ax.annotate(_label(row), (x, y), fontsize=7, xytext=(4, 2), textcoords="offset points")
    ax.set_xscale("log")
    ax.set(xlabel="trainable parameters (none: plotted at 1)", ylabel="test RMSE (rad)", title=table.title)
    ax.grid(alpha=0.3)
    save_png(fig, out)


# ----------------------------------------------------------------------------- decomposition


def decomposition_markdown(rows: list[dict[str, Any]]) -> str:
    lines = ["| R | d_z | h | trainable (whole model) | fusion (decomposed) | full interaction T "
             "| decomposition rate |", "|---|---|---|---|---|---|---|"]
    for row in rows:
        mark = " (paper)" if row["paper_setting"] else ""
        lines.append(f"| {row['R']}{mark} | {row['d_z']} | {row['h']} | {row['trainable']:,} | {row['fusion']:,} | "
                     f"{row['full_interaction']:,} | {row['decomposition_rate']:,.0f}× |")
    return "\n".join(lines)


def write_decomposition(result: ExperimentResult, *, command: str) -> str:
    out = result.out_dir
    out.mkdir(parents=True, exist_ok=True)
    rows = result.rows
    first = rows[0]
    setting = (f"Inputs `{first['inputs']}`, history {first['history_len']}, backbone tokens of width "
               f"{first['embed_dim']} at {first['image_size'][0]}×{first['image_size'][1]}.")
    text = (f"# Decomposition rate of LTTD\n\nCommand: `{command}`  \nHardware: {hardware()}\n\n"
            f"{DECOMPOSITION_CAPTION} {setting}\n\n{decomposition_markdown(rows)}\n")
    write_text(out / "decomposition.md", text)
    buffer = io.StringIO()
    keys = ["R", "d_z", "h", "paper_setting", "trainable", "fusion", "full_interaction", "decomposition_rate"]
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(keys)
    writer.writerows([[row[k] for k in keys] for row in rows])
    write_text(out / "decomposition.csv", buffer.getvalue())
    write_json(out / "decomposition.json", {"experiment": "decomposition", "caption": DECOMPOSITION_CAPTION,
                                            "command": command, "hardware": hardware(), "rows": rows})
    plot_decomposition(rows, out / "decomposition.png")
    print(f"{text}\nwrote {out}/decomposition.md, .csv, .json, .png")
    return text


def plot_decomposition(rows: list[dict[str, Any]], out: Path) -> None:
    """Decomposed fusion versus full interaction parameters (log scale), and the rate, per (R, d_z, h)."""
    labels = [f"R={r['R']}\nd_z={r['d_z']}\nh={r['h']}" for r in rows]
    x = np.arange(len(rows))
    fig, (ax_params, ax_rate) = subplots(1, 2, figsize=(16, 4.5))
    ax_params.bar(x - 0.2, [r["fusion"] for r in rows], width=0.4, label="LTTD fusion")
    ax_params.bar(x + 0.2, [r["full_interaction"] for r in rows], width=0.4, label="full interaction T")
    ax_params.set_yscale("log")
    ax_params.set(ylabel="parameters", title="parameters to learn")
    ax_rate.bar(x, [r["decomposition_rate"] for r in rows], color="tab:green")
    ax_rate.set(ylabel="full / fusion", title="decomposition rate")
    for ax in (ax_params, ax_rate):
        ax.set_xticks(x, labels, fontsize=7)
        ax.grid(axis="y", alpha=0.3)
    ax_params.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2)
    save_png(fig, out)
