"""report.md of a run folder (or of several runs side by side), with its PNG figures: the outcome
breakdown, success versus how occluded the picked object was, and decision frames (the image with
each instance outlined and named, the occlusion graph's edges, the chosen suction point and the
cup's approach)."""
from __future__ import annotations

import base64
import html
import json
import re
from collections import Counter
from pathlib import Path
from typing import Mapping

import numpy as np

from picker.outcomes import OUTCOMES
from picker.strategies import CARDBOARD_BOX, DESTINATION_BIN
from picker.trials import HEADLINE_PILES, SUMMARY_FILE, load_run
from scenes.files import replaced_atomically, write_text_atomic

OCCLUSION_BINS = (0.0, 0.1, 0.3, 0.5, 0.7, 1.0001)  # occluded ratio bins of the success figure


def _plt():
    import matplotlib
    matplotlib.use("Agg")  # files only, never a window
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path: Path) -> None:
    """Writes a figure atomically (a reader never sees half a PNG)."""
    with replaced_atomically(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    _plt().close(fig)


# -- frames -------------------------------------------------------------------------------------

def pack_frame(rgb: np.ndarray, instances, graph, chosen: int | None, title: str,
               suction: tuple[tuple[int, int], tuple[int, int]] | None = None) -> dict:
    """The arrays of a decision frame, small enough to pass between processes. `suction`: the
    chosen suction point's pixel (row, column) and the pixel of a point back along its approach,
    where the cup comes from."""
    n = len(instances)
    h, w = rgb.shape[:2]
    vis = np.stack([i.visible for i in instances]) if n else np.zeros((0, h, w), bool)
    occ = np.stack([i.occluded for i in instances]) if n else np.zeros((0, h, w), bool)
    edges = np.array([[e.occluder, e.occluded] for e in graph.edges], int).reshape(-1, 2)
    at = np.full(4, -1, np.int64) if suction is None else np.array([*suction[0], *suction[1]],
                                                                    np.int64)
    return {"rgb": rgb, "visible": np.packbits(vis, axis=-1), "occluded": np.packbits(occ, axis=-1),
            "width": np.int64(w), "edges": edges, "chosen": np.int64(-1 if chosen is None else chosen),
            "names": np.array([i.name for i in instances]), "title": np.array(title),
            "suction": at}


# Outline colours that stand out from the catalog's red, green and pink textures
OUTLINE_RGB = ("#00e5ff", "#ffd400", "#ffffff", "#ff8c00", "#b388ff", "#76ff03")
CHOSEN_RGB = "#00e5ff"


def frame_figure(frame: Mapping):
    """The decision frame drawn: each instance's seen part outlined and its hidden part dashed,
    its number and name; the occlusion graph's edges (occluder → occluded); the chosen instance
    outlined thick, its suction point marked and the cup's approach drawn to it."""
    plt = _plt()
    w = int(frame["width"])
    vis = np.unpackbits(frame["visible"], axis=-1, count=w).astype(bool)
    occ = np.unpackbits(frame["occluded"], axis=-1, count=w).astype(bool)
    chosen = int(frame["chosen"])
    fig, ax = plt.subplots(figsize=(7, 5.4))
    ax.imshow(np.asarray(frame["rgb"]))
    for k, (v, o) in enumerate(zip(vis, occ)):
        colour = CHOSEN_RGB if k == chosen else OUTLINE_RGB[k % len(OUTLINE_RGB)]
        width = 3.0 if k == chosen else 1.4
        if v.any():
            ax.contour(v.astype(float), levels=[0.5], colors=[colour], linewidths=width)
        if o.any():
            ax.contour(o.astype(float), levels=[0.5], colors=[colour], linewidths=1.0,
                       linestyles="dashed")
    centres = [np.argwhere(v).mean(axis=0) if v.any() else
               (np.argwhere(o).mean(axis=0) if o.any() else np.zeros(2))
               for v, o in zip(vis, occ)]
    for a, b in np.asarray(frame["edges"]).reshape(-1, 2):
        (ya, xa), (yb, xb) = centres[a], centres[b]
        ax.annotate("", xy=(xb, yb), xytext=(xa, ya),
                    arrowprops=dict(arrowstyle="->", color="white", lw=1.4, alpha=0.8))
    for k, (c, name) in enumerate(zip(centres, frame["names"])):
        ax.text(c[1], c[0], f"{k} {name}", color="white", fontsize=7, ha="center", va="center",
                fontweight="bold" if k == chosen else "normal",
                bbox=dict(boxstyle="round,pad=0.2", fc="#0057b8" if k == chosen else "black",
                          alpha=0.75, lw=0))
    at = np.asarray(frame.get("suction", np.full(4, -1)))
    if at[0] >= 0:
        (r, c), (rb, cb) = at[:2], at[2:]
        ax.annotate("", xy=(c, r), xytext=(cb, rb),
                    arrowprops=dict(arrowstyle="-|>", color=CHOSEN_RGB, lw=2.0))
        ax.plot([c], [r], marker="x", markersize=10, mew=2.5, color="#ff1744",
                label="suction point")
    ax.set_title(str(frame["title"]), fontsize=9)
    ax.axis("off")
    return fig


def draw_frame(frame: Mapping, path: Path) -> None:
    fig = frame_figure(frame)
    _save(fig, path)


FRAMES_LARGE = 4  # failed attempts of a run drawn one by one; the rest go on a contact sheet


def contact_sheet(frames: list[tuple[Mapping, str]], path: Path, columns: int = 4) -> None:
    """Several decision frames, small, in a grid, each with its caption."""
    plt = _plt()
    rows = -(-len(frames) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.2 * columns, 2.7 * rows), squeeze=False)
    for ax, (frame, caption) in zip(axes.flat, frames):
        small = frame_figure(frame)  # drawn once at full size, then copied in as an image
        small.canvas.draw()
        ax.imshow(np.asarray(small.canvas.buffer_rgba()))
        plt.close(small)
        ax.set_title(caption.replace("**", "").replace("`", ""), fontsize=6)
    for ax in axes.flat:
        ax.axis("off")
    _save(fig, path)


def _frame_caption(run: str, a: dict) -> str:
    return (f"**{run}**, episode {a['episode']}, attempt {a['attempt']}: `{a.get('object')}` "
            f"(occluded {_fmt(a.get('occluded_ratio'), True)}) → {a['outcome']}"
            + (f" ({a['detail']})" if a.get("detail") else ""))


# -- figures over attempts ----------------------------------------------------------------------

def _grouped_bars(ax, series: Mapping[str, list[float]], horizontal: bool = False) -> list:
    """One bar per run at each position 0, 1, ..., the runs' bars side by side in each group
    (horizontal: along the y axis); the bars of each run, in the runs' order."""
    width = 0.8 / max(len(series), 1)
    draw = ax.barh if horizontal else ax.bar
    return [draw(np.arange(len(values)) + (k - (len(series) - 1) / 2) * width, values, width,
                 label=name) for k, (name, values) in enumerate(series.items())]


def outcome_figure(runs: Mapping[str, dict], path: Path) -> None:
    """Attempts per outcome, one bar per run in each group."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 3.6))
    counts = {name: [summary["successes"]] + [summary["failures"][o] for o in OUTCOMES[1:]]
              for name, summary in runs.items()}
    for bars in _grouped_bars(ax, counts):
        ax.bar_label(bars, fontsize=7)
    ax.set_xticks(np.arange(len(OUTCOMES)), OUTCOMES, rotation=25, fontsize=8)
    ax.set_ylabel("attempts")
    ax.set_yscale("symlog", linthresh=10)
    ax.legend(fontsize=8)
    ax.set_title("outcomes of all attempts", fontsize=9)
    _save(fig, path)


def success_by_occlusion(attempts: list[dict]) -> list[dict]:
    """Success rate per bin of the picked object's true occluded ratio at the decision."""
    rows = []
    for lo, hi in zip(OCCLUSION_BINS[:-1], OCCLUSION_BINS[1:]):
        sel = [a for a in attempts if a.get("true_occluded_ratio") is not None
               and lo <= a["true_occluded_ratio"] < hi]
        n_ok = sum(a["outcome"] == "success" for a in sel)
        rows.append({"lo": lo, "hi": min(hi, 1.0), "attempts": len(sel), "successes": n_ok,
                     "success_rate": n_ok / len(sel) if sel else None})
    return rows


def success_figure(runs: Mapping[str, list[dict]], path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    for name, attempts in runs.items():
        rows = success_by_occlusion(attempts)
        xs = [(r["lo"] + r["hi"]) / 2 for r in rows if r["attempts"]]
        ys = [r["success_rate"] for r in rows if r["attempts"]]
        ax.plot(xs, ys, "o-", label=name)
        for r in rows:
            if r["attempts"]:
                ax.annotate(str(r["attempts"]), ((r["lo"] + r["hi"]) / 2, r["success_rate"]),
                            textcoords="offset points", xytext=(0, 5), fontsize=7, ha="center")
    ax.set_xlabel("occluded ratio of the picked object (truth, at the decision)")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.05, 1.1)
    ax.set_xlim(0, 1)
    ax.legend(fontsize=8)
    ax.set_title("success versus occlusion (labels: attempts per bin)", fontsize=9)
    _save(fig, path)


DESTINATIONS = (DESTINATION_BIN, CARDBOARD_BOX)


def cleared_by_burial(episodes: list[dict]) -> list[dict]:
    """Objects cleared (ended in a destination) per bin of how buried they were when their
    episode began (the truth's occluded ratio; objects out of the camera's view left out)."""
    pairs = [(r, end) for e in episodes if "start_occluded" in e and "ended_in" in e
             for r, end in zip(e["start_occluded"], e["ended_in"]) if r is not None]
    rows = []
    for lo, hi in zip(OCCLUSION_BINS[:-1], OCCLUSION_BINS[1:]):
        ends = [end for r, end in pairs if lo <= r < hi]
        n_ok = sum(end in DESTINATIONS for end in ends)
        rows.append({"lo": lo, "hi": min(hi, 1.0), "objects": len(ends), "cleared": n_ok,
                     "cleared_rate": n_ok / len(ends) if ends else None})
    return rows


def burial_figure(runs: Mapping[str, list[dict]], path: Path) -> None:
    """Objects cleared per bin of burial at the start, one bar per run, labelled with the
    number of objects."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 3.4))
    labels = [f"{lo:.1f}–{min(hi, 1.0):.1f}" for lo, hi in zip(OCCLUSION_BINS[:-1],
                                                             OCCLUSION_BINS[1:])]
    rates = {name: [r["cleared_rate"] or 0.0 for r in rows] for name, rows in runs.items()}
    for bars, rows in zip(_grouped_bars(ax, rates), runs.values()):
        ax.bar_label(bars, [str(r["objects"]) for r in rows], fontsize=7)
    ax.set_xticks(np.arange(len(labels)), labels, fontsize=8)
    ax.set_xlabel("occluded ratio of the object when its episode began (truth)")
    ax.set_ylabel("objects cleared")
    ax.set_ylim(0, 1.15)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.set_title("objects cleared by how buried they began (labels: objects)", fontsize=9)
    _save(fig, path)


def by_object(attempts: list[dict], episodes: list[dict]) -> list[dict]:
    """Per catalog object of a run: the piles it was dropped in, its attempts and successes,
    its failures by outcome, and the episodes that ended with it in the source bin; the
    objects that fared worst first (lowest success, then most often left)."""
    rows: dict[str, dict] = {}

    def row(name: str) -> dict:
        return rows.setdefault(name, {"object": name, "piles": 0, "attempts": 0, "successes": 0,
                                      "failures": Counter(), "left": 0})
    for e in episodes:
        for name in set(e.get("objects", [])):
            row(name)["piles"] += 1
        for name in set(e.get("left_objects", [])):
            row(name)["left"] += 1
    for a in attempts:
        r = row(a["object"])
        r["attempts"] += 1
        if a["outcome"] == "success":
            r["successes"] += 1
        else:
            r["failures"][a["outcome"]] += 1
    for r in rows.values():
        r["success_rate"] = r["successes"] / r["attempts"] if r["attempts"] else None
    return sorted(rows.values(), key=lambda r: (1.0 if r["success_rate"] is None
                                                else r["success_rate"], -r["left"], r["object"]))


def by_object_figure(runs: Mapping[str, list[dict]], path: Path) -> None:
    """Attempt success per object, one bar per run, the objects of the first run's table in
    its order (worst at the top)."""
    plt = _plt()
    first = next(iter(runs.values()))
    names = [r["object"] for r in first if r["attempts"]]
    fig, ax = plt.subplots(figsize=(6.5, 0.22 * len(names) + 1.2))
    rates = {run: {r["object"]: r["success_rate"] for r in rows} for run, rows in runs.items()}
    values = {run: [rate.get(n) or 0.0 for n in names] for run, rate in rates.items()}
    lowest = min([1.0, *(v for vs in values.values() for v in vs)])
    _grouped_bars(ax, values, horizontal=True)
    ax.set_yticks(np.arange(len(names)), names, fontsize=7)
    ax.invert_yaxis()
    # most objects lie near 1: the axis starts a little below the worst
    ax.set_xlim(max(0.0, min(0.8, lowest - 0.05)), 1.0)
    ax.set_xlabel("attempt success")
    ax.legend(fontsize=8, loc="lower left")
    ax.set_title("attempt success by object", fontsize=9)
    _save(fig, path)


def _by_object(names: list[str], tables: Mapping[str, list[dict]]) -> list[str]:
    """Per run, the objects that failed an attempt or were left in the bin; the others in one
    line."""
    lines = ["## By object", "", "![attempt success by object](by_object.png)", ""]
    for n in names:
        worse = [r for r in tables[n] if r["failures"] or r["left"]]
        lines += [f"**{n}**", "", "| object | piles | attempts | success | failures | left in the bin |",
                  "|---|---|---|---|---|---|"]
        for r in worse:
            failed = ", ".join(f"{o} {c}" for o, c in r["failures"].most_common()) or "–"
            lines.append(f"| {r['object']} | {r['piles']} | {r['attempts']} | "
                         f"{_fmt(r['success_rate'], pct=True)} | {failed} | {r['left']} |")
        fine = len(tables[n]) - len(worse)
        lines += ["", f"{fine} other objects: every attempt succeeded, none left in the bin.", ""]
    return lines


# -- the report ---------------------------------------------------------------------------------

def _fmt(v, pct=False, digits=1) -> str:
    if v is None:
        return "–"
    if pct:
        return f"{100 * v:.{digits}f}%"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


AT_MOST = ("mean_plan_cpu_ms", "mean_plan_ms", "double_pick_rate", "mean_picks_to_target")


def _judged(summary: dict) -> bool:
    """Whether the run is big enough for its floors to be judged: the issues' floors hold over
    HEADLINE_PILES piles or more."""
    return summary["episodes"] >= HEADLINE_PILES


def _floor_cell(summary: dict, key: str) -> str:
    f = summary["floors"].get(key)
    if f is None or f["met"] is None or not _judged(summary):
        return ""
    return " ✓" if f["met"] else " ✗"


TABLE_ROWS = (  # (label, summary key, as percentage, digits)
    ("episodes", "episodes", False, 0), ("attempts", "attempts", False, 0),
    ("successes", "successes", False, 0), ("attempt success rate", "success_rate", True, 1),
    ("double-pick rate", "double_pick_rate", True, 2),
    ("collisions", "collisions", False, 0),
    ("objects cleared (in a destination)", "objects_cleared_rate", True, 1),
    ("bins cleared (source bin empty)", "bins_cleared_rate", True, 1),
    ("episodes completed", "completion_rate", True, 1),
    ("objects left in the source bin", "left_rate", True, 1),
    ("objects lost (outside every container)", "lost_rate", True, 1),
    ("pushes", "pushes", False, 0),
    ("attempts on the wider cone", "steep_cone_attempts", False, 0),
    ("suction points on the object (truth)", "suction_on_object_rate", True, 1),
    ("target in the box", "target_success_rate", True, 1),
    ("mean picks to target", "mean_picks_to_target", False, 2),
    ("mean minimal obstacles (truth)", "mean_min_obstacles", False, 2),
    ("picks per hour", "picks_per_hour", False, 0),
    ("… with compute as CPU time", "picks_per_hour_cpu", False, 0),
    ("mean cycle (s)", "mean_cycle_s", False, 2),
    ("mean plan time (ms)", "mean_plan_ms", False, 2), ("p95 plan time (ms)", "p95_plan_ms", False, 2),
    ("… as CPU time (ms)", "mean_plan_cpu_ms", False, 2),
    ("… of which decision + suction point", "mean_decide_ms", False, 2),
    ("… of which the arm's planner (IK, trajectories)", "mean_motion_plan_ms", False, 2),
    ("errors", "errors", False, 0),
)


def _unfinished(summaries: Mapping[str, dict]) -> list[str]:
    """Why each bin left with objects in it stopped, per run: the episodes' statuses and what
    they left."""
    lines = ["## Unfinished episodes", ""]
    for name, s in summaries.items():
        left = s.get("unfinished", [])
        undone = ("did not box the target" if s["task"] == "target"
                  else "ended with objects in the source bin")
        lines.append(f"**{name}**: {len(left)} of {s['episodes']} episodes {undone}"
                     + (":" if left else "."))
        lines += [""] if left else []  # a list only after a blank line, for report.html
        lines += [f"- episode {u['episode']}: {u['status']}, left {', '.join(u['left']) or '–'}"
                  for u in left]
        lines.append("")
    return lines


def _share(part: int | None, whole: int | None) -> float | None:
    return None if not part or not whole else part / whole


def _time(summaries: Mapping[str, dict]) -> list[str]:
    """Where a cycle's time goes: the mean per attempt of each stage of the arm's motion, its
    pushes and the compute it waited for."""
    names = [n for n, s in summaries.items() if s.get("mean_stage_s")]
    if not names:
        return []
    stages = list(dict.fromkeys(k for n in names for k in summaries[n]["mean_stage_s"]))
    lines = ["## Where the time goes", "",
             "Mean seconds per attempt: the arm's stages (simulated), its pushes, and the "
             "compute it waited for (CPU time).", "",
             "| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    rows = [(k, [summaries[n]["mean_stage_s"].get(k) for n in names]) for k in stages]
    rows += [("pushes", [summaries[n].get("mean_push_s") for n in names]),
             ("compute", [summaries[n].get("mean_compute_cpu_s") for n in names]),
             ("compute the arm waited for (pipelined looks)",
              [summaries[n].get("mean_wait_cpu_s") for n in names]),
             ("looks on a frame taken as the arm left, of attempts",
              [_share(summaries[n].get("pipelined_looks"), summaries[n].get("attempts"))
               for n in names])]
    rows += [("moving (stages less the dwells)", [summaries[n].get("mean_moving_s")
                                                  for n in names]),
             ("lower bound through the same configurations",
              [summaries[n].get("mean_bound_through_s") for n in names])]
    for label, values in rows:
        lines.append(f"| {label} | " + " | ".join(_fmt(v, digits=3) for v in values) + " |")
    ratios = [(summaries[n].get("moving_over_bound_through"),
               summaries[n].get("moving_over_bound_rest_to_rest")) for n in names]
    lines += ["| moving / bound through them, / bound stopping at each | " + " | ".join(
        f"{_fmt(a, digits=2)}, {_fmt(b, digits=2)}" for a, b in ratios) + " |", ""]
    return lines


def write_report(runs: Mapping[str, Path], out: Path, title: str | None = None) -> Path:
    """report.md in `out` over one or more run folders (name -> folder), side by side."""
    out = Path(out)
    loaded = {name: load_run(Path(d)) for name, d in runs.items()}
    summaries = {name: json.loads((Path(d) / SUMMARY_FILE).read_text())
                 for name, d in runs.items()}
    task = next(iter(summaries.values()))["task"]
    lines = _headline(summaries, title)
    lines += _unfinished(summaries)
    lines += _time(summaries)
    lines += _by_occlusion(loaded, summaries, out)
    lines += _by_burial(loaded, out)
    tables = {n: by_object(loaded[n][1], loaded[n][2]) for n in loaded}
    by_object_figure(tables, out / "by_object.png")
    lines += _by_object(list(loaded), tables)
    lines += _decision_frames(runs, loaded, out)
    path = out / "report.md"
    write_text_atomic(path, "\n".join(lines))
    write_text_atomic(out / "report.html", html_page(lines, out, title or f"{task} picking"))
    return path


def _headline(summaries: Mapping[str, dict], title: str | None) -> list[str]:
    """The title, the runs' settings, the table of figures side by side and the floors."""
    first = next(iter(summaries.values()))
    task = first["task"]
    lines = [f"# {title or f'{task} picking'}", ""]
    cfg_line = (f"task `{task}`" + (f", target `{first['target']}`" if first.get("target") else "")
                + f", perception `{first['perception']}`, {first['n_objects']} objects per pile, "
                f"seed {first['seed']} ({first.get('seed_set', 'other')} seeds), cups "
                f"{', '.join(first.get('cups', ['large']))}"
                + (f", faults {first['faults']}" if first.get("faults", "none") != "none" else ""))
    lines += [cfg_line, ""]
    names = list(summaries)
    lines.append("| | " + " | ".join(f"{n} (`{summaries[n]['strategy']}`)" for n in names) + " |")
    lines.append("|---|" + "---|" * len(names))
    for label, key, pct, digits in TABLE_ROWS:
        if not any(key in s and s[key] is not None for s in summaries.values()):
            continue
        cells = [_fmt(summaries[n].get(key), pct, digits) + _floor_cell(summaries[n], key)
                 for n in names]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    for outcome in OUTCOMES[1:]:
        if any(s["failures"][outcome] for s in summaries.values()):
            lines.append(f"| {outcome} | " + " | ".join(str(summaries[n]["failures"][outcome])
                                                     for n in names) + " |")
    small = [n for n in names if not _judged(summaries[n])]
    lines += ["", (f"Floors are judged on runs of {HEADLINE_PILES} piles or more; not on "
                   f"{', '.join(small)} ({summaries[small[0]]['episodes']} piles). The floors: "
                   if small else "Floors (✓ met, ✗ not): ") + "; ".join(
        f"{k} {'≤' if k in AT_MOST else '≥'} "
        f"{_fmt(v['bound'], digits=3)}" for k, v in first["floors"].items() if v["bound"] is not None), ""]
    return lines


def _by_occlusion(loaded: Mapping[str, tuple], summaries: Mapping[str, dict], out: Path
                  ) -> list[str]:
    """The outcomes' figure, and attempt success by the object's occluded ratio."""
    names = list(loaded)
    outcome_figure(summaries, out / "outcomes.png")
    success_figure({n: loaded[n][1] for n in names}, out / "success_vs_occlusion.png")
    lines = ["## Outcomes", "", "![outcomes](outcomes.png)", "",
             "## Success versus occlusion", "", "![success versus occlusion](success_vs_occlusion.png)", ""]
    lines += ["| occluded ratio | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    by_bin = {n: success_by_occlusion(loaded[n][1]) for n in names}
    for k, (lo, hi) in enumerate(zip(OCCLUSION_BINS[:-1], OCCLUSION_BINS[1:])):
        cells = [f"{r['successes']}/{r['attempts']}" if (r := by_bin[n][k])["attempts"] else "–"
                 for n in names]
        lines.append(f"| {lo:.1f}–{min(hi, 1.0):.1f} | " + " | ".join(cells) + " |")
    return lines + [""]


def _by_burial(loaded: Mapping[str, tuple], out: Path) -> list[str]:
    """The objects cleared by how buried they began (nothing when no episode recorded it)."""
    names = list(loaded)
    burial = {n: cleared_by_burial(loaded[n][2]) for n in names}
    if not any(r["objects"] for rows in burial.values() for r in rows):
        return []
    burial_figure(burial, out / "cleared_by_burial.png")
    lines = ["## Objects cleared by how buried they began", "",
             "![objects cleared by burial](cleared_by_burial.png)", "",
             "| occluded ratio at the start | " + " | ".join(names) + " |",
             "|---|" + "---|" * len(names)]
    for k, (lo, hi) in enumerate(zip(OCCLUSION_BINS[:-1], OCCLUSION_BINS[1:])):
        cells = [f"{r['cleared']}/{r['objects']}" if (r := burial[n][k])["objects"] else "–"
                 for n in names]
        lines.append(f"| {lo:.1f}–{min(hi, 1.0):.1f} | " + " | ".join(cells) + " |")
    return lines + [""]


def _decision_frames(runs: Mapping[str, Path], loaded: Mapping[str, tuple], out: Path
                     ) -> list[str]:
    """Each run's first decision, and every failure whose frame the run kept: the first few
    drawn large, the rest on a contact sheet."""
    picked, sheets = [], []
    for n in loaded:
        mine = [(n, Path(runs[n]), a) for a in loaded[n][1] if a.get("frame")]
        failed = [f for f in mine if f[2]["outcome"] != "success"]
        picked += [f for f in mine if f[2]["outcome"] == "success"][:1] + failed[:FRAMES_LARGE]
        if failed[FRAMES_LARGE:]:
            sheets.append((n, failed[FRAMES_LARGE:]))
    if not picked:
        return []
    lines = ["## Decision frames", "",
             "Each instance's seen part outlined and its hidden part dashed, with its number "
             "and name; an arrow goes from an object to one it hides; the chosen object is "
             "outlined thick, its suction point marked ✕ and the cup's approach drawn to "
             "it.", ""]
    for n, run_dir, a in picked:
        data = dict(np.load(run_dir / a["frame"]))
        png = f"frame_{n}_ep{a['episode']:04d}_att{a['attempt']:02d}.png"
        draw_frame(data, out / png)
        lines += [_frame_caption(n, a), "", f"![{png}]({png})", ""]
    for n, rest in sheets:
        png = f"frames_{n}_more_failures.png"
        contact_sheet([(dict(np.load(run_dir / a["frame"])), _frame_caption(n, a))
                       for _, run_dir, a in rest], out / png)
        lines += [f"**{n}**: {len(rest)} more failed attempts", "", f"![{png}]({png})", ""]
    return lines


HTML_STYLE = """body{font-family:sans-serif;max-width:72em;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0}th,td{border:1px solid #bbb;padding:.25em .6em;
text-align:right}th:first-child,td:first-child{text-align:left}img{max-width:100%}
code{background:#f3f3f3;padding:0 .2em}"""


def html_page(lines: list[str], folder: Path, title: str) -> str:
    """report.md's text as one self-contained HTML page: its images (files in `folder`) are
    embedded, so that the page can be mailed or opened anywhere."""
    import markdown  # only where a report is written

    body = markdown.markdown("\n".join(lines), extensions=["tables"])

    def embed(match: re.Match) -> str:
        src = match.group(1)
        file = folder / src
        if "://" in src or src.startswith("data:") or not file.is_file():
            return match.group(0)
        data = base64.b64encode(file.read_bytes()).decode("ascii")
        return f'src="data:image/png;base64,{data}"'

    body = re.sub(r'src="([^"]+)"', embed, body)
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(title)}</title><style>{HTML_STYLE}</style></head>\n"
            f"<body>\n{body}\n</body></html>\n")
