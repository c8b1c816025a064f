"""Write the analysis notebooks (no outputs): ``python notebooks/make_notebooks.py``.

Each notebook loads a run directory (``FABRIC_RUN_DIR``, default the README's main job
output ``outputs/default``, found from the repository root when the notebook is opened in
``notebooks/``; needs the ``notebooks`` extra: ``pip install -e '.[notebooks]'``) and shows figures from ``fabric_jax.analysis``. The notebooks
are generated so that their cells stay in step with the analysis API; edit here, rerun.
"""

from __future__ import annotations

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent

SETUP = """\
%matplotlib inline
import os
from pathlib import Path

from IPython.display import display

from fabric_jax.analysis import load_run
from fabric_jax.analysis import figures as F"""

PARAMS = """\
# parameters: the run directory (a `python -m pipelines.train` output); a relative path is
# taken from the working directory if it exists there, else from the repository root
RUN_DIR = os.environ.get("FABRIC_RUN_DIR", "outputs/default")"""

#: run-directory resolution (its own cell after the parameters, so papermill's injected RUN_DIR
#: is resolved too): Jupyter starts the kernel in notebooks/, the pipeline writes outputs/ at the
#: repository root (the first folder upwards holding conf/config.yaml and pipelines/).
RESOLVE = """\
def resolve_run_dir(run_dir, start=None):
    \"\"\"``run_dir`` as an absolute path: as given if absolute or present under ``start`` (the working
    directory), else under the repository root found upwards from ``start``.\"\"\"
    p, start = Path(run_dir).expanduser(), Path(start or Path.cwd()).resolve()
    if p.is_absolute() or (start / p).exists():
        return (start / p).resolve()
    for d in (start, *start.parents):
        if (d / "conf" / "config.yaml").is_file() and (d / "pipelines").is_dir():
            return (d / p).resolve()
    raise FileNotFoundError(f"run directory {run_dir!r} not found under {start} nor under a repository root "
                            "above it; set FABRIC_RUN_DIR or RUN_DIR to a `python -m pipelines.train` output")


RUN_DIR = resolve_run_dir(RUN_DIR)"""


def _load(tables) -> str:
    return (f"run = load_run(RUN_DIR, tables={tuple(tables)!r})\n"
            "print(f\"run directory: {RUN_DIR}\")")


NOTEBOOKS = {
    "01_regret.ipynb": [
        new_markdown_cell("# ABPS: regret and long-term performance\n\n"
                          "Moving-average regret and utility over tasks for the proposed method (EI) and the "
                          "baselines, with 95% confidence intervals over seeds and the human-type switches "
                          "(dashed). Regret = the realised utility of the best library policy for the human "
                          "(every policy run on the same seeds and tasks, common random numbers) − the utility "
                          "obtained; `regret_model` is the performance model's expected regret. Then the other "
                          "heuristics, the long-term figures, and what ABPS believes and why it picks a policy."),
        new_code_cell(SETUP),
        new_code_cell(PARAMS, metadata={"tags": ["parameters"]}),
        new_code_cell(RESOLVE),
        new_code_cell(_load(["evaluation", "performance"])),
        new_markdown_cell("## Regret curves\n`WINDOW = None` picks the moving-average length from the "
                          "sequence length (`F.default_window`)."),
        new_code_cell("WINDOW = None\ndisplay(F.regret_curves(run.evaluation, window=WINDOW))"),
        new_markdown_cell("## Regret by method"),
        new_code_cell("F.regret_summary(run.evaluation)"),
        new_markdown_cell("## The other selection heuristics (EI for reference)"),
        new_code_cell("if set(run.evaluation.method) - set(F.MAIN_METHODS):\n"
                      "    display(F.regret_heuristics(run.evaluation, window=WINDOW))"),
        new_markdown_cell("## Long-term figures"),
        new_code_cell("display(F.long_term(run.evaluation, window=WINDOW))"),
        new_markdown_cell("## Belief on the true type\n(scenarios whose true types are in the model's type list)"),
        new_code_cell("ev = run.evaluation\n"
                      "if \"type_belief\" in ev.columns:\n"
                      "    types = sorted(run.performance.drop_duplicates(\"type_id\").itertuples(), key=lambda r: r.type_id)\n"
                      "    pols = sorted(run.performance.drop_duplicates(\"policy_id\").itertuples(), key=lambda r: r.policy_id)\n"
                      "    display(F.type_belief(ev, [r.type for r in types]))\n"
                      "    display(F.why_policy(ev, [r.policy for r in pols]))\n"
                      "if \"belief_true\" in ev.columns and ev.belief_true.notna().any():\n"
                      "    display(ev.dropna(subset=[\"belief_true\"]).groupby([\"scenario\", \"method\", \"task\"])"
                      "[\"belief_true\"].mean().unstack(\"task\").round(3))\n"
                      "else:\n"
                      "    print(\"no scenario with a known true type in this run\")"),
    ],
    "02_library_and_humans.ipynb": [
        new_markdown_cell("# The policy library and the human models\n\n"
                          "The mean utility of every library policy with every known type (the ABPS training "
                          "grid), the pruning and clustering of the candidates, the likelihood matrix of the "
                          "human types and the types' behaviour working alone."),
        new_code_cell(SETUP),
        new_code_cell(PARAMS, metadata={"tags": ["parameters"]}),
        new_code_cell(RESOLVE),
        new_code_cell(_load(["tasks", "performance", "library_report", "likelihood", "behaviour", "types", "steps"])),
        new_markdown_cell("## Per-type mean utility (policies × types)"),
        new_code_cell("display(F.library_heatmap(run.tasks))"),
        new_markdown_cell("## Performance model P(U | type, policy): mean (rows: policies)"),
        new_code_cell("run.performance.pivot(index=\"policy\", columns=\"type_id\", values=\"mu\").round(2)"),
        new_markdown_cell("## Pruning and clustering"),
        new_code_cell("display(F.library_pruning(run.library_report))\n"
                      "run.library_report[[\"name\", \"source\", \"mean_utility\", \"pruned\", \"cluster\", "
                      "\"medoid\", \"kept\", \"reason\"]]"),
        new_markdown_cell("## Human models: likelihood matrix (types × types)"),
        new_code_cell("display(F.likelihood_matrix(run.likelihood))\n"
                      "own = run.likelihood[run.likelihood.true_type == run.likelihood.model_type]\n"
                      "print(f\"own type ranked first for {(own['rank'] == 1).mean():.0%} of {len(own)} types\")"),
        new_markdown_cell("## Behaviour statistics per type (working alone)"),
        new_code_cell("display(F.behaviour(run.behaviour))\n"
                      "run.behaviour.merge(run.types[[\"type_id\", \"expertise\", \"stamina\", \"attention\", "
                      "\"collaborativeness\"]], on=\"type_id\", how=\"left\") "
                      "if \"expertise\" in run.types.columns else run.behaviour"),
        new_markdown_cell("## The robot's state belief within one task of the training grid"),
        new_code_cell("display(F.state_belief(run.steps))"),
    ],
    "03_short_term.ipynb": [
        new_markdown_cell("# Short-term adaptation: proactive vs reactive vs alone\n\n"
                          "The proactive A-POMDP, the reactive baseline and the human working alone on task "
                          "success, human success, human contribution, efficiency, warnings and rewards on the "
                          "same (type, seed) units: a Friedman test across the three controllers (Kendall's W) "
                          "and Wilcoxon signed-rank tests per pair (rank-biserial r)."),
        new_code_cell(SETUP),
        new_code_cell(PARAMS, metadata={"tags": ["parameters"]}),
        new_code_cell(RESOLVE),
        new_code_cell(_load(["short_term"])),
        new_markdown_cell("## Box plots and repeated-measures tests\nOne unit per (type, seed): the mean over "
                          "its tasks, the same units under every controller."),
        new_code_cell("fig, tests = F.short_term(run.short_term)\ndisplay(fig)\ntests"),
        new_markdown_cell("## Per type: mean task success by controller"),
        new_code_cell("run.short_term.assign(task_success=run.short_term.task_success.astype(float))"
                      ".pivot_table(index=\"type\", columns=\"controller\", values=\"task_success\", "
                      "aggfunc=\"mean\").round(2)"),
    ],
}


def write(directory: Path = HERE) -> list[Path]:
    """Write every notebook (outputs empty) into ``directory``; returns the paths."""
    paths = []
    for name, cells in NOTEBOOKS.items():
        for i, cell in enumerate(cells):  # stable ids: regenerating gives identical files
            cell.id = f"{Path(name).stem[:3]}-cell-{i:02d}"
        nb = new_notebook(cells=cells, metadata={
            "kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"},
            "language_info": {"name": "python"}})
        nbformat.validate(nb)
        path = Path(directory) / name
        nbformat.write(nb, path)
        paths.append(path)
    return paths


if __name__ == "__main__":
    for p in write():
        print(p)
