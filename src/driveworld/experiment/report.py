"""The report of an experiment: JSON, markdown tables in the paper's layouts (mean +- std over seeds), a PNG.

* main: one summary table (a headline metric or two per task and the pre-training cost), then every task's
  table in the layout of paper Tabs. 3-8 (``eval.downstream.TABLES``) with one row per initialisation.
* ablation: paper Tab. 1 (check marks for RSSM / SSP / DMB / MLN / Task Prompt; detection mAP, NDS; tracking
  AMOTA, AMOTP; mapping IoU-lane, IoU-road = our "lanes" and "drivable" layers).
* scale: paper Tab. 2 (pre-training %, fine-tuning %; detection and tracking) plus mapping and planning.
* probe: the frozen-encoder probe (``experiment.probe``): main's summary table, then per task family whether
  pre-training beats the random encoder, and DriveWorld single-frame occupancy, by more than 2 std (``verdicts``).
* probe_ablation: Tab. 1's rows through the probe: the ablation table, main's summary table, then per task family
  whether each component beats the row above it, and the full model the random encoder (``ablation_verdicts``).
* detection: main's initialisations fine-tuned on detection alone, on a world where a detector generalises: mAP, NDS,
  the true-positive errors and the AP of each class, then whether pre-training beats scratch, and DriveWorld
  single-frame occupancy, by more than 2 std (``verdicts``).
* temporal: single-frame against temporal fine-tuning, on what the earlier frames can inform: box velocity (mAVE),
  detection, tracking, motion forecasting and planning.
Every table also lists each pre-training run's occupancy scores (mIoU / IoU now and at the last imagined step).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import pairwise
from pathlib import Path

import numpy as np

from driveworld.classes import NUSC_DETECTION_CLASSES
from driveworld.eval.downstream import TABLES
from driveworld.experiment.plan import PROBES
from driveworld.train.checkpoint import atomic_write, atomic_write_json

# (metric, header, higher is better, scale)
SUMMARY = (("mAP", "mAP↑", True, 1), ("NDS", "NDS↑", True, 1), ("AMOTA", "AMOTA↑", True, 1),
           ("AMOTP", "AMOTP↓", False, 1), ("IoU_lanes", "IoU-lane %↑", True, 100),
           ("IoU_drivable", "IoU-road %↑", True, 100), ("minADE", "minADE↓", False, 1),
           ("minFDE", "minFDE↓", False, 1), ("EPA", "EPA↑", True, 1), ("IoU_n", "IoU-n %↑", True, 100),
           ("VPQ_n", "VPQ-n %↑", True, 100), ("L2_avg", "L2 avg↓", False, 1), ("col_avg", "Col. avg %↓", False, 100))
ABLATION = ("mAP", "NDS", "AMOTA", "AMOTP", "IoU_lanes", "IoU_drivable")
SCALE = ("mAP", "NDS", "AMOTA", "AMOTP", "IoU_drivable", "L2_avg")
TEMPORAL = ("mAP", "NDS", "mAVE", "AMOTA", "minADE", "minFDE", "EPA", "L2_avg", "col_avg")
DETECTION = ("mAP", "NDS", "mATE", "mASE", "mAOE", "mAVE", "mAAE")
PLOTTED = ("mAP", "NDS", "AMOTA", "IoU_drivable", "minADE", "L2_avg")
_SCALE = {key: scale for key, _, _, scale in SUMMARY}
_HEADER = {key: header for key, header, _, _ in SUMMARY} | {f"mA{e}E": f"mA{e}E↓" for e in "TSOVA"} | {
    f"AP_{c}": f"{c} AP↑" for c in NUSC_DETECTION_CLASSES}


def seed_values(row: dict, key: str) -> list[float]:
    """The finite values of ``key`` over a row's seeds."""
    values = [r.get(key) for r in row["finetune"]]
    return [float(v) for v in values if isinstance(v, (int, float)) and math.isfinite(v)]


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for one seed); NaN, NaN for none."""
    if not values:
        return math.nan, math.nan
    arr = np.asarray(values, dtype=np.float64)
    return float(arr.mean()), float(arr.std(ddof=1)) if len(arr) > 1 else 0.0


def cell(values: Sequence[float], scale: float = 1.0, digits: int = 3, expected: int | None = None) -> str:
    """"mean ± std", with "(n/expected)" appended when fewer seeds than ``expected`` have a value."""
    mean, std = mean_std(values)
    if math.isnan(mean):
        return "-"
    count = f" ({len(values)}/{expected})" if expected is not None and len(values) < expected else ""
    return f"{mean * scale:.{digits}f} ± {std * scale:.{digits}f}{count}"


def row_cell(row: dict, key: str) -> str:
    scale = _SCALE.get(key, 1)
    return cell(seed_values(row, key), scale, _digits(scale), expected=len(row["finetune"]))


def _digits(scale: float) -> int:
    return 1 if scale == 100 else 3


def _pretrain_cost(row: dict) -> str:
    pre = row.get("pretrain")
    if not pre or "wall_s" not in pre:
        return "-"
    return f"{pre['steps']} steps, {pre['wall_s'] / 60:.1f} min"


def _table(header: Sequence[str], lines: Sequence[Sequence[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(line) + " |" for line in lines]
    return "\n".join(out)


def summary_table(result: dict) -> str:
    header = ["Initialisation", "pre-training cost", *(_HEADER[k] for k, *_ in SUMMARY)]
    lines = [[r["label"], _pretrain_cost(r), *(row_cell(r, k) for k, *_ in SUMMARY)] for r in result["rows"]]
    return _table(header, lines)


def _f3(value: float) -> str:
    return f"{value:.3f}"


# `main`'s closed-loop column: the fine-tuned planners driving (``driveworld drive``; runner.ensure_drive)
CLOSED_LOOP = ("Closed loop: the planner drives the fine-tuning world's val scenes (`driveworld drive`, non-reactive)",
               [("closed_pdm_score", "PDMS↑", _f3), ("closed_driving_score", "DS↑", _f3),
                ("closed_route_completion", "RC↑", _f3), ("closed_collision_rate", "collision rate↓", _f3)])


def task_tables(result: dict) -> str:
    """Every task table of paper Tabs. 3-8, one row per initialisation (mean ± std over seeds), and the closed-loop
    table where the planners drove."""
    blocks = []
    for title, columns in (*TABLES, CLOSED_LOOP):
        if not any(seed_values(r, key) for r in result["rows"] for key, _, _ in columns):
            continue
        header = ["Method", *(h for _, h, _ in columns)]
        lines = []
        for r in result["rows"]:
            cells = []
            for key, _, fmt in columns:
                values = seed_values(r, key)
                mean, std = mean_std(values)
                count = f" ({len(values)}/{len(r['finetune'])})" if len(values) < len(r["finetune"]) else ""
                cells.append("-" if math.isnan(mean) else f"{fmt(mean)} ± {fmt(std)}{count}")
            lines.append([r["label"], *cells])
        blocks.append(f"**{title}**\n\n" + _table(header, lines))
    return "\n\n".join(blocks)


def ablation_table(result: dict) -> str:
    header = ["RSSM", "SSP", "DMB", "MLN", "Task Prompt", *(_HEADER[k] for k in ABLATION)]
    lines = [[*("✓" if f else "" for f in r["flags"]),
              *(row_cell(r, k) for k in ABLATION)] for r in result["rows"]]
    return _table(header, lines)


def scale_table(result: dict) -> str:
    """Tab. 2's two data axes, as shares and as the scenes they keep of each world's train split
    (``finetune.kept_scenes``; "?" where the report has no size of that world)."""
    from driveworld.finetune import kept_scenes

    sizes = result.get("sizes", {})

    def share(fraction: float, world: str) -> str:
        n = sizes.get(world, {}).get("scenes")
        scenes = 0 if fraction == 0 else kept_scenes(fraction, n) if isinstance(n, int) else "?"
        return f"{fraction:.0%} ({scenes} scenes)"

    header = ["Pre-train", "Fine-tune", *(_HEADER[k] for k in SCALE)]
    lines = [[share(r["pretrain_fraction"], "pretrain"), share(r["finetune_fraction"], "finetune"),
              *(row_cell(r, k) for k in SCALE)] for r in result["rows"]]
    return _table(header, lines)


def _fmt(value: object) -> str:
    return "-" if not isinstance(value, (int, float)) or math.isnan(value) else f"{value:.3f}"


def _last_future(ev: dict, prefix: str = "") -> str | None:
    futures = [k for k in ev if k.startswith(f"{prefix}occ_miou_t+")]
    return max(futures, key=lambda k: int(k.rsplit("+", 1)[1])) if futures else None


def _pretrain_runs(result: dict) -> list[dict]:
    seen, runs = set(), []
    for r in result["rows"]:
        pre = r.get("pretrain")
        if pre and pre["run"] not in seen:
            seen.add(pre["run"])
            runs.append(pre)
    return runs


def pretrain_table(result: dict) -> str:
    """Each distinct pre-training run once, its cost and occupancy scores on the pre-training world's val clips,
    under the label-only baselines scored on the same clips."""
    lines = []
    for pre in _pretrain_runs(result):
        ev = pre.get("eval", {})
        last = _last_future(ev)
        lines.append([Path(pre["run"]).name, str(pre.get("steps", "-")),
                      f"{pre['wall_s'] / 60:.1f}" if "wall_s" in pre else "-", ev.get("split", "-"),
                      _fmt(ev.get("occ_miou_t0")), _fmt(ev.get("occ_iou_t0")), _fmt(ev.get(last) if last else None),
                      _fmt(ev.get(last.replace("miou", "iou")) if last else None)])
    if not lines:
        return ""
    base = result.get("baselines", {})
    for name, label in (("majority", "label prior: per-voxel majority of train"), ("all_free", "all free")):
        last = _last_future(base, f"{name}_")
        lines.append([label, "-", "-", base.get("split", "-"), _fmt(base.get(f"{name}_occ_miou_t0")),
                      _fmt(base.get(f"{name}_occ_iou_t0")), _fmt(base.get(last) if last else None),
                      _fmt(base.get(last.replace("miou", "iou")) if last else None)])
    return _table(["pre-training run", "steps", "wall min", "scored on", "mIoU t0", "IoU t0", "mIoU last future",
                   "IoU last future"], lines)


def per_class_table(result: dict) -> str:
    """Current-frame IoU per class (%), each pre-training run against the per-voxel majority prior."""
    runs = [(Path(p["run"]).name, p.get("eval", {})) for p in _pretrain_runs(result)]
    base = result.get("baselines", {})
    classes = sorted({k[len("occ_IoU_"):-len("_t0")] for _, ev in runs for k in ev if k.startswith("occ_IoU_")})
    if not classes:
        return ""
    columns = [*runs, ("per-voxel majority", {k[len("majority_"):]: v for k, v in base.items()
                                              if k.startswith("majority_")})]

    def pct(v: object) -> str:
        return "-" if not isinstance(v, (int, float)) or math.isnan(v) else f"{100 * v:.1f}"

    lines = [[c, *(pct(ev.get(f"occ_IoU_{c}_t0")) for _, ev in columns)] for c in classes]
    return _table(["class (IoU % at t0)", *(name for name, _ in columns)], lines)


def sizes_text(result: dict) -> str:
    parts = []
    for key, s in result["sizes"].items():
        if "error" in s:
            parts.append(f"- {key}: {s['split']} split unavailable ({s['error']})")
        else:
            parts.append(f"- {key}: `{s['world']}` world, {s['split']} split, {s['scenes']} scenes, {s['clips']} clips")
    return "\n".join(parts)


def _where(m: dict) -> str:
    bf16 = "native bf16" if m.get("native_bf16") else "no native bf16"
    gpu = f", {m['gpu']}" if m.get("gpu") else ""
    return f"{m.get('cpu', 'unknown CPU')}{gpu} ({m.get('device', '?')}, {m.get('threads')} threads of " \
        f"{m.get('cpus')} CPUs, {bf16})"


def machines_text(result: dict) -> str:
    """Where each pre-training run's wall time was measured: machine and 1-minute load average at the start and
    end of each segment (a load above the thread count means other jobs shared the cores). Runs timed before
    cost.json recorded segments say so."""
    lines = []
    for pre in _pretrain_runs(result):
        name = Path(pre["run"]).name
        segments = pre.get("segments")
        if not segments:
            if "wall_s" in pre:
                lines.append(f"- {name}: machine not recorded")
            continue
        parts = [f"to step {s['steps']}: {s['wall_s'] / 60:.1f} min, machine not recorded" if not s["machine"] else
                 f"{s['steps']} steps at {s['wall_s'] / 60:.1f} min on {_where(s['machine'])}, load "
                 f"{s['machine'].get('load_avg_1m', '?')} -> {s['machine'].get('load_avg_1m_end', '?')}"
                 for s in segments]
        lines.append(f"- {name}: " + "; then ".join(parts))
    return "Pre-training wall times were measured as follows:\n\n" + "\n".join(lines) + "\n" if lines else ""


# A headline metric per task family, the verdicts of ``verdicts`` compare rows on.
FAMILIES = (("detection", "mAP"), ("detection", "NDS"), ("tracking", "AMOTA"), ("mapping", "IoU_drivable"),
            ("motion forecasting", "minADE"), ("occupancy prediction", "IoU_n"), ("occupancy prediction", "VPQ_n"),
            ("planning", "L2_avg"))
_HIGHER = {key: higher for key, _, higher, _ in SUMMARY}


def separated(better: Sequence[float], worse: Sequence[float], higher: bool) -> tuple[bool, float, float]:
    """Whether ``better``'s mean beats ``worse``'s (in the metric's direction) by more than 2 std, the larger of the
    two rows' sample std: (verdict, the difference in the good direction, 2 std). Fewer than 2 values a row:
    never separated."""
    (m1, s1), (m2, s2) = mean_std(better), mean_std(worse)
    if len(better) < 2 or len(worse) < 2:
        return False, math.nan, math.nan
    gain = (m1 - m2) if higher else (m2 - m1)
    bar = 2 * max(s1, s2)
    return gain > bar, gain, bar


def verdicts(result: dict) -> str:
    """Per task family: does the best pre-trained row beat the random / scratch row, and DriveWorld the single-frame
    occupancy row, by more than 2 std? One line per metric with learning in some row (a metric at 0 in every seed of
    every row says nothing)."""
    rows = {r["name"]: r for r in result["rows"]}
    scratch, occ, dw = rows.get("scratch"), rows.get("occ_single_frame"), rows.get("driveworld")
    lines = []
    for family, key in FAMILIES:
        values = {n: seed_values(r, key) for n, r in rows.items()}
        if not any(v and any(x != 0 for x in v) for v in values.values()):
            continue
        higher, parts = _HIGHER.get(key, True), []
        for a, b, label in ((dw, scratch, "DriveWorld vs scratch"), (occ, scratch, "single-frame occupancy vs scratch"),
                            (dw, occ, "DriveWorld vs single-frame occupancy")):
            if a is None or b is None:
                continue
            ok, gain, bar = separated(values[a["name"]], values[b["name"]], higher)
            word = "yes" if ok else "no"
            scale = _SCALE.get(key, 1)  # in the table's units (points for the % columns)
            parts.append(f"{label}: {word} ({gain * scale:.{_digits(scale)}f} against 2 std = "
                         f"{bar * scale:.{_digits(scale)}f})" if not math.isnan(gain) else f"{label}: too few seeds")
        lines.append(f"- {family}, {_HEADER.get(key, key)}: " + "; ".join(parts))
    if not lines:
        return ""
    return ("Does a row beat another by more than 2 std (the larger row std; gain in the metric's good direction, in "
            "the table's units)?\n\n"
            + "\n".join(lines))


def ablation_verdicts(result: dict) -> str:
    """Tab. 1's reading, per task family: does each component, added in the table's order, beat the row above it by
    more than 2 std, and the full model the random (scratch) row? One line per metric with learning in some row."""
    rows = result["rows"]
    pairs = [(b, a) for a, b in pairwise(rows[1:])]  # (row, the row above it) among the pre-trained rows
    if rows and rows[0]["name"] == "scratch" and len(rows) > 1:
        pairs.append((rows[-1], rows[0]))
    lines = []
    for family, key in FAMILIES:
        values = {r["name"]: seed_values(r, key) for r in rows}
        if not any(v and any(x != 0 for x in v) for v in values.values()):
            continue
        higher, scale, parts = _HIGHER.get(key, True), _SCALE.get(key, 1), []
        for a, b in pairs:
            ok, gain, bar = separated(values[a["name"]], values[b["name"]], higher)
            label = f"{a['label']} vs {b['label']}"
            parts.append(f"{label}: too few seeds" if math.isnan(gain) else
                         f"{label}: {'yes' if ok else 'no'} ({gain * scale:.{_digits(scale)}f} against 2 std = "
                         f"{bar * scale:.{_digits(scale)}f})")
        lines.append(f"- {family}, {_HEADER.get(key, key)}: " + "; ".join(parts))
    if not lines:
        return ""
    return ("Does each row beat the row above it, and the full model the random encoder, by more than 2 std (the "
            "larger row std; gain in the metric's good direction, in the table's units)?\n\n" + "\n".join(lines))


def temporal_table(result: dict) -> str:
    header = ["Fine-tuning", *(_HEADER[k] for k in TEMPORAL)]
    return _table(header, [[r["label"], *(row_cell(r, k) for k in TEMPORAL)] for r in result["rows"]])


def detection_table(result: dict) -> str:
    """mAP, NDS, the true-positive errors, then the AP of every class that some row scored."""
    classes = [f"AP_{c}" for c in NUSC_DETECTION_CLASSES if any(seed_values(r, f"AP_{c}") for r in result["rows"])]
    keys = (*DETECTION, *classes)
    header = ["Initialisation", "pre-training cost", *(_HEADER[k] for k in keys)]
    return _table(header, [[r["label"], _pretrain_cost(r), *(row_cell(r, k) for k in keys)] for r in result["rows"]])


def markdown(result: dict, command: str) -> str:
    b, name = result["budget"], result["experiment"]
    seeds = result["rows"][0]["seeds"] if result["rows"] else []
    heads = f"{b['probe_steps']} probe steps" if name in PROBES else f"{b['finetune_steps']} fine-tuning steps"
    dry = " (DRY RUN)" if b.get("dry_run") else ""
    head = (f"# Experiment `{name}`{dry}, budget: `{b['model_preset']}` model preset, {b['pretrain_steps']} "
            f"pre-training and {heads}, fine-tuning seeds {seeds}\n\n"
            + ("**Dry run** (`--dry-run`): the budget's code path at smoke sizes, a check of the machinery; its "
               "numbers are no results.\n\n" if dry else "")
            + f"```bash\n{command}\n```\n\nData (pre-training runs use seed 0; each fine-tuning seed also picks "
            f"the kept scenes of a fraction < 1):\n\n{sizes_text(result)}\n")
    where = machines_text(result)
    head += f"\n{where}" if where else ""
    body = {"main": lambda: summary_table(result) + "\n\n" + task_tables(result)
            + ("\n\n" + verdicts(result) if verdicts(result) else ""),
            "ablation": lambda: ablation_table(result), "scale": lambda: scale_table(result),
            "probe": lambda: summary_table(result) + ("\n\n" + verdicts(result) if verdicts(result) else ""),
            "probe_ablation": lambda: ablation_table(result) + "\n\n" + summary_table(result)
            + ("\n\n" + ablation_verdicts(result) if ablation_verdicts(result) else ""),
            "detection": lambda: detection_table(result)
            + ("\n\n" + verdicts(result) if verdicts(result) else ""),
            "temporal": lambda: temporal_table(result)}[name]()
    pre = pretrain_table(result)
    if pre:
        pre += "\n\n" + per_class_table(result)
    return head + "\n## Fine-tuned on the fine-tuning world, scored on its val split (mean ± std over seeds)\n\n" + \
        body + ("\n\n## Pre-training runs (occupancy on the pre-training world)\n\n" + pre if pre else "") + "\n"


def plot(result: dict, out_png: Path) -> Path:
    """Bars (mean) with error bars (std) and the seeds as dots, one panel per headline metric."""
    from matplotlib.figure import Figure

    keys = [k for k in PLOTTED if any(seed_values(r, k) for r in result["rows"])] or ["mAP"]
    fig = Figure(figsize=(3.2 * len(keys), 3.4), dpi=100, layout="constrained")
    labels = [r["name"] for r in result["rows"]]
    for i, key in enumerate(keys):
        ax = fig.add_subplot(1, len(keys), i + 1)
        for j, r in enumerate(result["rows"]):
            values = np.asarray(seed_values(r, key)) * _SCALE.get(key, 1)
            mean, std = mean_std(values.tolist())
            ax.bar(j, 0 if math.isnan(mean) else mean, yerr=0 if math.isnan(std) else std, color=f"C{j}",
                   alpha=0.7, capsize=3)
            ax.plot(np.full(len(values), j), values, "k.", markersize=4)
        ax.set_xticks(range(len(labels)), labels, rotation=35, ha="right", fontsize=7)
        ax.set_title(_HEADER.get(key, key), fontsize=9)
    dry = " (DRY RUN: no results)" if result["budget"].get("dry_run") else ""
    fig.suptitle(f"experiment {result['experiment']}{dry}: mean ± std over seeds", fontsize=10)
    atomic_write(out_png, _png_bytes(fig))
    return out_png


def _png_bytes(fig) -> bytes:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def write_report(result: dict, out: Path, command: str) -> dict[str, Path]:
    """``<experiment>.json``, ``.md`` and ``.png`` under ``out``; returns their paths."""
    name = result["experiment"]
    paths = {"json": out / f"{name}.json", "md": out / f"{name}.md", "png": out / f"{name}.png"}
    atomic_write_json(paths["json"], {**result, "command": command})
    atomic_write(paths["md"], markdown(result, command).encode())
    plot(result, paths["png"])
    return paths
