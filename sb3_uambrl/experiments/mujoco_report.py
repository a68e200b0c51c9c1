"""The MuJoCo results page: UA-MBRL against SB3's SAC on Hopper-v5 and HalfCheetah-v5, from the result files.

Per task (the sides of :mod:`~sb3_uambrl.experiments.vector_tasks`: rl-zoo3's SAC, SAC at UA-MBRL's updates per
env step, UA-MBRL):

- the learning curves: the deterministic evaluations' mean return, the mean over seeds with its 95% interval (a
  seed bootstrap, :func:`~sb3_uambrl.experiments.paper.seed_interval`);
- the return at 25k, 50k and 100k env steps, the same way;
- the env steps each seed takes to reach a reference level: the zoo SAC's return at the budget (mean over its seeds),
  and the control's, and the median ratio of the reference side's steps over UA-MBRL's (a seed that never reaches a
  level counts as never: inf steps);
- CPU seconds per env step of each side (training only, evaluations out);
- MBPO's published values beside ours, each with its source.

``python -m sb3_uambrl.experiments.mujoco_report benchmarks/results/mujoco --out docs/results/mujoco`` writes
``results.md`` and one figure per task; a folder without MuJoCo result files gives a page that says so.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from sb3_uambrl.experiments import driving_jobs as runner
from sb3_uambrl.experiments.paper import seed_interval, seeds_label
from sb3_uambrl.experiments.vector_tasks import MUJOCO_TASKS

#: side name (:func:`~sb3_uambrl.experiments.driving_jobs.side_name`) -> its label, in the page's order
SIDES = {"sac-zoo": "SAC (rl-zoo3's settings)", "sac-matched": "SAC at UA-MBRL's updates per step", "uambrl_sac": "UA-MBRL"}
#: env steps of the return table
TABLE_STEPS = (25_000, 50_000, 100_000)
#: MBPO's published returns (Janner et al. 2019): task -> [(env steps, return, source)]. The paper gives them as
#: curves only (Fig. 2); the data behind the curves is in the folder its README's "Comparing to MBPO" links (pickles
#: with keys x, y, std), which this project's machines cannot reach: empty until someone adds them from there
MBPO_PUBLISHED: dict[str, list[tuple[int, float, str]]] = {task: [] for task in MUJOCO_TASKS}


def mujoco_runs(results: list[dict]) -> dict[str, dict[str, list[dict]]]:
    """task -> side -> its runs in seed order (result files of other tasks or sides are left out)."""
    runs: dict[str, dict[str, list[dict]]] = {}
    for task in MUJOCO_TASKS:
        by_side = runner.runs_by_side([r for r in results if r["job"]["env_id"] == task and r.get("evals")])
        sides = {side: by_side[side] for side in SIDES if side in by_side}
        if sides:
            runs[task] = sides
    return runs


def return_at(result: dict, step: int) -> float:
    """The mean evaluation return at ``step`` (NaN where the run has no evaluation there)."""
    return next((e["return_mean"] for e in result["evals"] if e["step"] == step), math.nan)


def final_return(result: dict) -> float:
    """The mean evaluation return at the run's budget."""
    return return_at(result, result["job"]["steps"])


def steps_to_reach(result: dict, level: float) -> float:
    """The first evaluation step whose mean return is at least ``level`` (inf: never)."""
    return next((float(e["step"]) for e in result["evals"] if e["return_mean"] >= level), math.inf)


def cpu_per_step(result: dict) -> float:
    """Training CPU seconds per env step."""
    return result["cpu_s"]["train_total"] / result["job"]["steps"]


def mean_and_interval(values: list[float]) -> str:
    """``mean [low, high]`` over seeds (one seed: the value alone; no finite value: -)."""
    finite = np.array([v for v in values if math.isfinite(v)])
    if len(finite) == 0:
        return "-"
    if len(finite) < 2:
        return f"{finite.mean():.0f}"
    low, high = seed_interval(finite[:, None])
    return f"{finite.mean():.0f} [{float(low[0]):.0f}, {float(high[0]):.0f}]"


def steps_ratio(reference: list[dict], runs: list[dict], level: float) -> float:
    """Median over ``runs``' seeds of the reference side's median steps to ``level`` / the seed's steps to it."""
    reference_steps = float(np.median([steps_to_reach(r, level) for r in reference]))
    ratios = [reference_steps / steps_to_reach(r, level) for r in runs]
    return float(np.median(ratios))


def draw_curves(task: str, sides: dict[str, list[dict]], path: Path) -> None:
    """Mean evaluation return over seeds with its 95% interval, per side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, ax = plt.subplots(figsize=(7, 4.2))
    for side, runs in sides.items():
        steps = sorted(set.intersection(*({e["step"] for e in r["evals"]} for r in runs)))
        per_seed = np.array([[return_at(r, s) for s in steps] for r in runs])
        ax.plot(steps, per_seed.mean(axis=0), label=seeds_label(SIDES[side], len(runs)))
        low, high = seed_interval(per_seed)
        if np.isfinite(low).all():
            ax.fill_between(steps, low, high, alpha=0.2)
    for step, value, source in MBPO_PUBLISHED.get(task, []):
        ax.plot([step], [value], "k*", markersize=10, label=f"MBPO, published ({source})")
    ax.set(
        title=f"{task}: deterministic evaluation (mean over seeds, 95% interval)",
        xlabel="env steps",
        ylabel="return (10 episodes per evaluation)",
    )
    ax.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def task_section(task: str, sides: dict[str, list[dict]], figure_name: str) -> list[str]:
    """The page's section of one task: figure, returns, env steps to the references, CPU, MBPO."""
    lines = [
        f"## {task}",
        "",
        f"![{task}]({figure_name})",
        "",
        "| side | seeds | " + " | ".join(f"return at {s // 1000}k" for s in TABLE_STEPS) + " | CPU s per env step |",
        "|---|---|" + "---|" * len(TABLE_STEPS) + "---|",
    ]
    for side, runs in sides.items():
        returns = [mean_and_interval([return_at(r, s) for r in runs]) for s in TABLE_STEPS]
        cpu = float(np.mean([cpu_per_step(r) for r in runs]))
        lines.append(f"| {SIDES[side]} | {len(runs)} | " + " | ".join(returns) + f" | {cpu:.3f} |")
    lines.append("")
    ours = sides.get("uambrl_sac")
    for reference in ("sac-zoo", "sac-matched"):
        if reference not in sides or not ours:
            continue
        level = float(np.mean([final_return(r) for r in sides[reference]]))
        if not math.isfinite(level):
            continue
        steps = ", ".join(f"{steps_to_reach(r, level):.0f}" for r in ours)
        lines.append(
            f"- To {SIDES[reference]}'s return at its budget ({level:.0f}): UA-MBRL's seeds take {steps} env steps; "
            f"median ratio {SIDES[reference]} / UA-MBRL {steps_ratio(sides[reference], ours, level):.2f}."
        )
    published = MBPO_PUBLISHED.get(task, [])
    if published:
        lines.append(
            "- MBPO, published: "
            + "; ".join(f"{value:.0f} at {step // 1000}k ({source})" for step, value, source in published)
            + "."
        )
    else:
        lines.append(
            "- MBPO's published values: not drawn. Janner et al. (2019) give MBPO on this task as a curve only (Fig. 2); "
            "the data behind it is in the folder their repository's README links, out of this machine's reach "
            "(`mujoco_report.MBPO_PUBLISHED`)."
        )
    return [*lines, ""]


def write_page(results_folder: str | Path, out_dir: str | Path) -> Path:
    """``results.md`` and one figure per task in ``out_dir``, from the result files in ``results_folder``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = mujoco_runs(runner.load_results(results_folder)) if Path(results_folder).is_dir() else {}
    lines = [
        "# MuJoCo: UA-MBRL against SB3's SAC",
        "",
        f"Drawn by `python -m sb3_uambrl.experiments.mujoco_report {results_folder}` from the result files; "
        "the jobs and their settings: docs/mujoco.md.",
        "",
    ]
    if not runs:
        lines.append(f"No MuJoCo result file in `{results_folder}` yet.")
    for task, sides in runs.items():
        figure_name = f"{task.lower().replace('-', '_')}.png"
        draw_curves(task, sides, out / figure_name)
        lines += task_section(task, sides, figure_name)
    page = out / "results.md"
    page.write_text("\n".join(lines).rstrip() + "\n")
    return page


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", nargs="?", default="benchmarks/results/mujoco")
    parser.add_argument("--out", default="docs/results/mujoco")
    args = parser.parse_args()
    print(f"wrote {write_page(args.folder, args.out)}")


if __name__ == "__main__":
    main()
