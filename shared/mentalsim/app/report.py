"""The report of ``mentalsim reproduce``: Markdown beside PNG figures (matplotlib, Agg backend).

Draws the results of :func:`mentalsim.app.reproduction.run` as the paper shows them: Table 2
(Section 6.2.3) beside the paper's values, Figs. 11-12 (first-ranked sequences, tau and tau_w,
preference weights; Sections 6.2.3-6.2.5), Fig. 13 (tau_w over random 2:1 splits, Section
6.2.6), Fig. 14 (the self-supervised loop, Section 6.2.7) and the damage of the learned strategy
against the planner and simple baselines. Reads nothing but the results dict.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mentalsim.app.reproduction import RUN_CAP, summarise_damage  # noqa: E402
from mentalsim.factory.overview import best_fit_line  # noqa: E402
from mentalsim.planner import PRUNE_CATEGORIES, PRUNE_RULES  # noqa: E402

# Table 2's pruned columns: the total, then one per rule, titled as in ``PRUNE_RULES``
_PRUNED_KEYS = ("total", *PRUNE_CATEGORIES)
_PRUNED_TITLES = ("pruned", *(rule.title for rule in PRUNE_RULES))
_PAPER_SCENES = {"logistics": ("1", "2"), "supermarket": ("3", "4")}
_CONFIGS = (("soft", False), ("soft", True), ("binary", False), ("binary", True))
_COLOURS = ("tab:blue", "tab:cyan", "tab:red", "tab:orange")
_STRATEGY_TITLES = {
    "learned": "learned strategy (RPC)",
    "planner": "full planner (first-ranked)",
    "random": "random order",
    "highest_first": "highest object first",
    "nearest_first": "nearest to robot first",
}


def _mean_std(entry: dict[str, Any]) -> str:
    if entry.get("mean") is None:
        return "-"
    return f"{entry['mean']:.3f} ± {entry['std']:.3f}"


def _share(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}%"


def _table2_row(name: str, column: dict[str, Any]) -> str:
    cells = [name, _mean_std(column["first_cost_per_node"]),
             _mean_std(column["second_cost_per_node"])]  # fmt: skip
    # .get: results.json written before a rule was added has no share for it ("-")
    cells += [_share(column["pruned"].get(k)) for k in _PRUNED_KEYS]
    cells.append(_share(column["significant"]))
    return "| " + " | ".join(cells) + " |"


def table2_markdown(table2: dict[str, Any], scenario: str) -> str:
    """Table 2 transposed: one row per scene of ours, our total and the paper's columns."""
    head = ["scene", "first-ranked cost/node", "second-ranked cost/node"]
    head += [*_PRUNED_TITLES, "significant (> 2.0)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    ours = table2["scenarios"][scenario]
    for column in ours["scenes"]:
        lines.append(_table2_row(str(column["scene"]), column))
    lines.append(_table2_row(f"**{scenario} total (ours)**", ours["total"]))
    for number in _PAPER_SCENES.get(scenario, ()):
        lines.append(_table2_row(f"paper scene {number}", table2["paper"][number]))
    return "\n".join(lines)


def draw_scene(ax_top, ax_front, entry: dict[str, Any], letters: dict[str, str]) -> None:
    """Top (x, y) and front (y, z) outlines of a scene's objects (``entry["views"]`` of
    :func:`mentalsim.factory.preference_patterns.campaign_patterns`)."""
    for ax, view, title in ((ax_top, "top", "top (x, y)"), (ax_front, "front", "front (y, z)")):
        everything = []
        for k, (object_id, views) in enumerate(entry["views"].items()):
            outline = np.array(views[view], dtype=float)
            everything.append(outline)
            ax.fill(outline[:, 0], outline[:, 1], alpha=0.5, color=f"C{k}")
            centre = outline.mean(axis=0)
            ax.text(centre[0], centre[1], letters[object_id], ha="center", va="center",
                    fontsize=9)  # fmt: skip
        points = np.concatenate(everything)
        pad = 0.08
        ax.set_xlim(points[:, 0].min() - pad, points[:, 0].max() + pad)
        ax.set_ylim(points[:, 1].min() - pad, points[:, 1].max() + pad)
        if view == "front":  # seen from the robot, which looks along +x: its left is +y
            ax.invert_xaxis()
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=9)
        ax.tick_params(labelsize=7)


def showcase_figure(entry: dict[str, Any], scenario: str, path: Path, *, top: int = 12) -> None:
    """Figs. 11-12 for one scene: the scene, the first-ranked sequence histogram with tau and
    tau_w against the most frequent sequence, and the preference weights w_ij."""
    labels = entry["labels"]
    letters = {label: chr(ord("A") + k) for k, label in enumerate(labels)}
    fig = plt.figure(figsize=(13, 4.2))
    grid = fig.add_gridspec(2, 3, width_ratios=[1.1, 1.8, 1.1])
    draw_scene(fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[1, 0]), entry, letters)
    ax = fig.add_subplot(grid[:, 1])
    shown = entry["histogram"][:top]
    names = [" → ".join(letters[o] for o in s["sequence"]) for s in shown]
    y = np.arange(len(shown))[::-1]
    ax.barh(y, [s["count"] for s in shown], color="tab:blue")
    for yy, s in zip(y, shown, strict=True):
        ax.text(s["count"], yy, f"  τ {s['tau']:+.3f}  τ_w {s['tau_w']:+.3f}", va="center",
                fontsize=7)  # fmt: skip
    ax.set_yticks(y, names, fontsize=8)
    ax.set_xlabel(f"first-ranked count (of {entry['repetitions']} samples)")
    ax.set_xlim(0, max([s["count"] for s in shown] + [1]) * 1.7)
    ax.set_title(f"{scenario} scene {entry['scene']}: first-ranked sequences", fontsize=10)
    ax = fig.add_subplot(grid[:, 2])
    w = np.array(entry["weights"], dtype=float)
    image = ax.imshow(w, vmin=0, vmax=1, cmap="viridis")
    for i in range(len(labels)):
        for j in range(len(labels)):
            if i != j:
                ax.text(j, i, f"{w[i, j]:.2f}", ha="center", va="center", fontsize=8,
                        color="white" if w[i, j] < 0.6 else "black")  # fmt: skip
    ticks = [letters[label] for label in labels]
    ax.set_xticks(range(len(labels)), ticks)
    ax.set_yticks(range(len(labels)), ticks)
    ax.set_title("w_ij: row removed before column", fontsize=10)
    fig.colorbar(image, ax=ax, fraction=0.046)
    legend = ", ".join(f"{letters[label]} = {label}" for label in labels)
    fig.text(0.01, 0.01, legend, fontsize=8)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig13_figure(rows: list[dict[str, Any]], scenario: str, path: Path) -> None:
    """Fig. 13: box plots of tau_w over the random splits, per number of scenes, samples per
    variant and voting/weights configuration (whiskers at 1.5 IQR, as in the paper)."""
    levels = sorted({r["samples"] for r in rows})
    sizes = sorted({r["scenes"] for r in rows})
    fig, axes = plt.subplots(1, len(levels), figsize=(5.5 * len(levels), 4), squeeze=False)
    for ax, samples in zip(axes[0], levels, strict=True):
        for c, (voting, weights) in enumerate(_CONFIGS):
            data = [
                [r["tau_w"] for r in rows if r["scenes"] == n and r["samples"] == samples
                 and r["voting"] == voting and r["weights"] == weights
                 and r["tau_w"] is not None]
                for n in sizes
            ]  # fmt: skip
            positions = np.arange(len(sizes)) + (c - 1.5) * 0.18
            ax.boxplot(data, positions=positions, widths=0.15, whis=1.5, patch_artist=True,
                       boxprops={"facecolor": _COLOURS[c]}, medianprops={"color": "black"},
                       flierprops={"markersize": 2})  # fmt: skip
            ax.plot([], [], color=_COLOURS[c], lw=6,
                    label=f"{voting}{', weights' if weights else ''}")  # fmt: skip
        ax.set_xticks(range(len(sizes)), [str(n) for n in sizes])
        ax.set_xlabel("scenes (2:1 train/test)")
        ax.set_ylabel("τ_w (median over test scenes)")
        ax.set_ylim(-1.05, 1.05)
        ax.axhline(0, color="grey", lw=0.5)
        ax.set_title(f"{scenario}: {samples} samples per variant", fontsize=10)
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def scenes_planned(params: dict[str, Any], batch: int) -> int:
    """Base scenes (training and test) planned when ``batch`` was evaluated: the x of Fig. 14."""
    initial, size, top = int(params["initial"]), int(params["batch"]), int(params["max_scenes"])
    return min(initial + batch * size, top)


def fig14_figure(curve: dict[str, Any], scenario: str, path: Path) -> dict[str, float] | None:
    """Fig. 14: the loop's median tau_w over the training scenes, the Q1-Q3 envelope (over the
    test scenes) and the least-squares line; promoted and rejected models marked."""
    points = [e for e in curve["evaluations"] if e["tau_w_median"] is not None]
    fig, ax = plt.subplots(figsize=(7, 4))
    line = None
    if points:
        x = [scenes_planned(curve["params"], e["batch"]) for e in points]
        median = [e["tau_w_median"] for e in points]
        q1, q3 = [e["tau_w_q1"] for e in points], [e["tau_w_q3"] for e in points]
        ax.fill_between(x, q1, q3, alpha=0.25, color="tab:blue", label="Q1-Q3 over the test scenes")
        ax.plot(x, median, color="tab:blue", label="median τ_w of the new model")
        kept = [(xx, m) for xx, m, e in zip(x, median, points, strict=True) if e["promoted"]]
        dropped = [(xx, m) for xx, m, e in zip(x, median, points, strict=True) if not e["promoted"]]
        if kept:
            ax.scatter(*zip(*kept, strict=True), color="tab:green", zorder=3, s=18,
                       label="promoted")  # fmt: skip
        if dropped:
            ax.scatter(*zip(*dropped, strict=True), color="tab:red", marker="x", zorder=3,
                       label="rejected (τ_w dropped)")  # fmt: skip
        champion = [m if e["promoted"] else e["champion_tau_w_median"]
                    for m, e in zip(median, points, strict=True)]  # fmt: skip
        ax.step(x, [np.nan if c is None else c for c in champion], where="post",
                color="tab:green", lw=1, alpha=0.7, label="champion after the gate")  # fmt: skip
        line = best_fit_line(x, median)
        if line is not None:
            ax.plot([line["x0"], line["x1"]], [line["y0"], line["y1"]], "k--", lw=1,
                    label=f"least squares, slope {line['slope']:+.4f}/scene")  # fmt: skip
    ax.set_xlabel("scenes planned (2:1 training/test)")
    ax.set_ylabel("τ_w")
    ax.set_ylim(-1.05, 1.05)
    ax.set_title(f"{scenario}: self-supervised loop (Algorithm 4)", fontsize=10)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return line


def damage_figure(damage: dict[str, Any], path: Path) -> None:
    """Capped mean sequence cost per strategy and scenario with 95 % intervals (bootstrapped
    over the test scenes)."""
    scenarios = list(damage)
    fig, axes = plt.subplots(1, len(scenarios), figsize=(6 * len(scenarios), 3.8), squeeze=False)
    for ax, scenario in zip(axes[0], scenarios, strict=True):
        summary = summarise_damage(damage[scenario]["runs"])
        names = [s for s in _STRATEGY_TITLES if s in summary]
        means = [summary[s]["capped_mean"] for s in names]
        low = [m - summary[s]["capped_ci95"][0] for s, m in zip(names, means, strict=True)]
        high = [summary[s]["capped_ci95"][1] - m for s, m in zip(names, means, strict=True)]
        ax.bar(range(len(names)), means, yerr=[low, high], capsize=4,
               color=[f"C{k}" for k in range(len(names))])  # fmt: skip
        ax.set_xticks(range(len(names)), [s.replace("_", "\n") for s in names], fontsize=8)
        ax.set_ylabel(f"mean cost, runs capped at {RUN_CAP:g}, 95% CI")
        ax.set_title(f"{scenario}: executed with fresh noise on test scenes", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fig13_medians(rows: list[dict[str, Any]]) -> list[str]:
    lines = ["| scenes | samples/variant | " + " | ".join(
        f"{v}{' + w' if w else ''}" for v, w in _CONFIGS) + " |"]  # fmt: skip
    lines.append("|" + "---|" * (2 + len(_CONFIGS)))
    keys = sorted({(r["scenes"], r["samples"]) for r in rows})
    for n, samples in keys:
        cells = []
        for voting, weights in _CONFIGS:
            values = [r["tau_w"] for r in rows if (r["scenes"], r["samples"]) == (n, samples)
                      and r["voting"] == voting and r["weights"] == weights
                      and r["tau_w"] is not None]  # fmt: skip
            if values:
                q1, q2, q3 = np.percentile(values, [25, 50, 75])
                cells.append(f"{q2:.3f} [{q1:.3f}, {q3:.3f}]")
            else:
                cells.append("-")
        lines.append(f"| {n} | {samples} | " + " | ".join(cells) + " |")
    return lines


def _clock(seconds: float) -> str:
    minutes, rest = divmod(round(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{rest:02d}"


@functools.cache
def _intros() -> dict[str, tuple[str, str]]:
    """``report_sections.md``'s sections by key (the heading up to its colon): the heading
    and its paragraph on one line."""
    intros = {}
    for block in (Path(__file__).parent / "report_sections.md").read_text().split("\n## ")[1:]:
        title, _, text = block.partition("\n")
        intros[title.split(":")[0]] = (title, " ".join(text.split()))
    return intros


def _section(key: str, text: str | None = None) -> list[str]:
    """The lines of a section's ``## title`` and its introductory paragraph: ``text`` under
    the heading ``key``, or by default the section ``key`` of ``report_sections.md``."""
    title = key
    if text is None:
        title, text = _intros()[key]
        text = text.format(run_cap=f"{RUN_CAP:g}")
    return [f"## {title}", "", text, ""]


def _figures(entries: dict[str, Any], title: str, draw, out: Path, below) -> list[str]:
    """Per scenario with data: its ``###`` heading, its figure ``draw(entry, scenario, path)``
    drawn into ``out`` beside the report, and ``below(entry, drawn)``'s lines under it."""
    lines = []
    for scenario, entry in entries.items():
        if not entry:
            continue
        name = f"{title.lower().replace('. ', '')}_{scenario}.png"  # "Fig. 13" -> fig13_...
        drawn = draw(entry, scenario, out / name)
        lines += [f"### {scenario}", "", f"![{title} {scenario}]({name})", "",
                  *below(entry, drawn), ""]  # fmt: skip
    return lines


def _intro_lines(results: dict[str, Any]) -> list[str]:
    """The title and the run's command, sizes, seed, processes and mode."""
    config = results["config"]
    return [
        "# Reproduction of the paper's experiments",
        "",
        f"`mentalsim reproduce{' --quick' if config['quick'] else ''}`: "
        f"{', '.join(config['scenarios'])}; {config['scenes']} base scenes × "
        f"{config['variants']} variants × {config['repetitions']} planning repetitions per "
        f"scenario (paper: 80 × 5 × 100), {config['initial']} initial scenes then "
        f"{config['batch']} per retrain, seed {config['seed']}, {config['processes']} "
        f"process(es), {results['mode']}. Fig. 13: {config['splits']} random 2:1 splits per box "
        f"(paper: 100); damage: {config['executions']} executions per test scene and strategy.",
        "",
    ]


def _time_lines(results: dict[str, Any]) -> list[str]:
    """## Time: planning time per plan, the estimates against the wall time, the phases, the
    load at the end and the jobs' states."""
    config, timing = results["config"], results["timing"]
    return [
        "## Time",
        "",
        "- measured planning time per plan: "
        + ", ".join(f"{s} {v:.3f} s" for s, v in timing["seconds_per_plan"].items()),
        f"- estimated before the run: {_clock(timing['estimated_seconds'])}; "
        f"**actual wall time: {_clock(timing['actual_seconds'])}**",
        f"- estimated full run (80 × 5 × 100, both scenarios, {config['processes']} processes): "
        f"{_clock(timing['estimated_full_run_seconds'])}",
        "- seconds per plan in this run's jobs (planning and features, per core): "
        + (
            ", ".join(
                f"{s} {v:.3f} s" for s, v in timing.get("seconds_per_plan_in_run", {}).items()
            )
            or "-"
        )
        + (
            ""
            if timing.get("estimated_full_run_seconds_from_this_run") is None
            else "; the full run estimated from them: "
            + _clock(timing["estimated_full_run_seconds_from_this_run"])
        ),
        "- phases (s): " + ", ".join(f"{k} {v:.1f}" for k, v in timing["phases"].items()),
        f"- load average at the end: {', '.join(f'{v:.2f}' for v in timing['load_average_at_end'])}"
        f" on {timing['cpu_count']} cores",
        "- jobs (one variant with all its repetitions): "
        + "; ".join(
            f"{s} "
            + ", ".join(f"{n} {state}" for state, n in sorted(j["counts"].items()))
            + "".join(f" ({e})" for e in j["failures"])
            for s, j in results.get("jobs", {}).items()
        ),
        "",
    ]


def _table2_lines(results: dict[str, Any]) -> list[str]:
    """## Table 2: one table per scenario beside the paper's scenes, then both scenarios."""
    lines = _section("Table 2")
    table2 = results["table2"]
    for scenario in table2["scenarios"]:
        lines += [f"### {scenario}", "", table2_markdown(table2, scenario), ""]
    lines += ["### both scenarios", "", "| | " + " | ".join(
        ["first-ranked cost/node", "second-ranked cost/node"]
        + [*_PRUNED_TITLES, "significant"]) + " |",
        "|" + "---|" * (4 + len(_PRUNED_TITLES)), _table2_row("**total (ours)**", table2["total"]),
        _table2_row("paper total", table2["paper"]["total"]), ""]  # fmt: skip
    return lines


def _showcase_lines(results: dict[str, Any], out: Path) -> list[str]:
    """## Figs. 11-12: one figure per showcase scene (drawn into ``out``) and its caption."""
    lines = _section("Figs. 11-12")
    for scenario, entries in results["showcase"].items():
        for entry in entries:
            if not entry["histogram"]:
                lines += [f"{scenario} scene {entry['scene']}: no feasible sequence.", ""]
                continue
            name = f"fig11_12_{scenario}_scene{entry['scene']}.png"
            showcase_figure(entry, scenario, out / name)
            best = entry["histogram"][0]
            lines += [f"![{scenario} scene {entry['scene']}]({name})", "",
                      f"{scenario} scene {entry['scene']}: {len(entry['histogram'])} distinct "
                      f"first-ranked sequences in {entry['repetitions']} samples; the most "
                      f"frequent, "
                      f"{' → '.join(best['sequence'])}, {best['count']} times.", ""]  # fmt: skip
    return lines


def _tendencies_lines(results: dict[str, Any]) -> list[str]:
    """Section 6.2.4's removal patterns per scenario (none if the results have none)."""
    if not results.get("tendencies"):
        return []
    lines = ["Section 6.2.4's patterns over all samples: of the object pairs more than 5 cm "
             "apart along an axis, the share in which the higher, the right (-y, the PR2's "
             "arm side) or the front (nearer the robot) object is removed first; 50 % is no "
             "preference.", "",
             "| scenario | higher first | right first | front first |",
             "|---|---|---|---|"]  # fmt: skip
    for scenario, t in results["tendencies"].items():
        cells = [f"{_share(t[k]['share_first'])} of {t[k]['pairs']}"
                 for k in ("higher", "right", "front")]  # fmt: skip
        lines.append(f"| {scenario} | " + " | ".join(cells) + " |")
    lines.append("")
    return lines


def _fig13_lines(results: dict[str, Any], out: Path) -> list[str]:
    """## Fig. 13: one figure per scenario (drawn into ``out``) and its table of medians."""
    lines = _section("Fig. 13")
    return lines + _figures(results["fig13"], "Fig. 13", fig13_figure, out,
                            lambda rows, _: _fig13_medians(rows))  # fmt: skip


def _fig14_lines(results: dict[str, Any], out: Path) -> list[str]:
    """## Fig. 14: one figure of the loop per scenario (drawn into ``out``) and its summary."""
    lines = _section("Fig. 14")
    return lines + _figures(results["fig14"], "Fig. 14", fig14_figure, out, _fig14_summary)


def _fig14_summary(curve: dict[str, Any], line: dict[str, float] | None) -> list[str]:
    """The line under a scenario's Fig. 14: evaluations, promotions, the fitted slope."""
    evaluations = curve["evaluations"]
    fitted = [e for e in evaluations if e.get("retrained", True)]  # older runs: all fitted
    promoted = sum(e["promoted"] for e in fitted)
    slope = "-" if line is None else f"{line['slope']:+.4f} per scene"
    last = next((e for e in reversed(evaluations) if e["tau_w_median"] is not None), None)
    final = "-" if last is None else f"{last['tau_w_median']:.3f}"
    return [f"{len(evaluations)} evaluations, {len(fitted)} models fitted, {promoted} of them "
            f"promoted (a batch of test scenes only scores the champion again); best-fit slope "
            f"{slope}; last median τ_w {final}."]  # fmt: skip


def _damage_lines(results: dict[str, Any], out: Path) -> list[str]:
    """## Damage: the figure (drawn into ``out``) and one table of strategies per scenario."""
    lines = _section("Damage")
    if results["damage"]:
        damage_figure(results["damage"], out / "damage.png")
        lines += ["![damage](damage.png)", ""]
    for scenario, entry in results["damage"].items():
        lines += [f"### {scenario}", "",
                  f"| strategy | test scenes | executions | mean cost, capped at {RUN_CAP:g} | "
                  "95% CI (scenes) | uncapped mean | − planner (per scene) | "
                  "scenes worse than planner | lost objects/run |",
                  "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for strategy, s in summarise_damage(entry["runs"]).items():
            diff = s["minus_planner_mean"]
            low, high = s["capped_ci95"]
            lines.append(
                f"| {_STRATEGY_TITLES[strategy]} | {s['scenes']} | {s['executions']} | "
                f"{s['capped_mean']:.3f} | {low:.3f}-{high:.3f} | {s['mean']:.3f} | "
                f"{'-' if diff is None else f'{diff:+.3f}'} | {s['worse_than_planner_scenes']} | "
                f"{s['lost_per_execution']:.2f} |"
            )
        lines.append("")
    return lines


def _discussion_lines(out: Path, discussion: str | None) -> list[str]:
    """## Discussion: ``discussion``, else ``out/discussion.md``, else a placeholder."""
    text = discussion
    if text is None and (out / "discussion.md").exists():
        text = (out / "discussion.md").read_text()
    return _section("Discussion", (text or "(to be written after looking at the numbers)").strip())


def write_report(results: dict[str, Any], out: Path, *, discussion: str | None = None) -> Path:
    """Write ``out/results.json``, the figures and ``out/report.md``; returns the report's path.

    ``discussion`` (Markdown) replaces the placeholder of the Discussion section; a
    ``discussion.md`` in ``out`` is used when it exists.
    """
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    lines = [
        *_intro_lines(results),
        *_time_lines(results),
        *_table2_lines(results),
        *_showcase_lines(results, out),
        *_tendencies_lines(results),
        *_fig13_lines(results, out),
        *_fig14_lines(results, out),
        *_damage_lines(results, out),
        *_discussion_lines(out, discussion),
    ]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
