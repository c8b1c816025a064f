"""The original's trained ABPS models of the simulation study, shipped as data (the fidelity targets).

``reference_models()`` returns ``Reference``: the per-(type, policy) performance means and
standard deviations (``mu_model``, ``std_model`` [10 types x 14 policies], discounted task reward)
and the per-(policy, type) histograms of the 6-bit ABPS code (``observation_model``
[14 policies x 10 types x 64]) of ``abps/sim_exp4_7000t.mat`` of the original implementation
(cangorur/human_robot_collaboration, GPL-3.0; see ``data/README.md``). The numbers were
converted once by ``convert_mat`` into ``data/sim_exp4_7000t.json``; the product reads only that
file, never the ``.mat`` (scipy is needed only to convert).

Six of the 140 histogram rows (the reactive policy against types 4..9: the tired experts and the
four beginners) sum to 0.70..0.98 in the file; ``Reference.histograms`` renormalises them
(``renormalised`` lists them with their original sums), ``raw_histograms`` keeps the file's numbers.

``reference_defects()`` returns ``ReferenceDefects``: the tasks of the original's run behind the reference that
cannot be physical (a package failing within ``DEFECT_MAX_SECONDS`` of its start, while the belt's shortest logged
run-off elsewhere is 30 s), counted per cell from the published per-step logs (``data/sim_exp4_defects.json``).
One broken segment of that run (tasks 3298-3426) failed every package within 2-3 s at its first step, so four cells
of policy6 are partly or wholly made of such tasks (two of them wholly: a histogram of "detected + idle" only).
``ReferenceDefects.clean_mask`` is the (P, T) mask of the cells without such a task.

``reference_recorder()`` returns ``ReferenceRecorder``: how often the original's recorder caught a task's *first*
decision step (data/sim_exp4_recorder.json, counted from the same logs). The observation model averages each task's
histogram of its recorded steps, and the first step (the human in TaskHuman, mostly "detected + idle") has an
OBSERVATION row in about 12 % of the A-POMDP policies' tasks and 42 % of the reactive robot's (the fit half's clean
cells): ``first_step_rates`` gives those rates per policy, pooled by controller kind over the cells asked for, and
``fidelity.calibration.summary_cells`` weighs our tasks' histograms with and without their first step by them.
"""

from __future__ import annotations

import dataclasses
import json
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from fabric_jax.vocab import ABPS_BITS

__all__ = ["Reference", "reference_models", "convert_mat", "load_reference_json", "ReferenceError",
           "DATA_FILE", "CODE6_BITS", "ReferenceDefects", "reference_defects", "load_reference_defects",
           "defective_tasks", "DEFECTS_FILE", "DEFECT_MAX_SECONDS", "ReferenceRecorder", "reference_recorder",
           "load_reference_recorder", "RECORDER_FILE", "RECORDER_SCHEMA"]

DATA_FILE = "sim_exp4_7000t.json"
DEFECTS_FILE = "sim_exp4_defects.json"
SCHEMA = "fabric_jax.fidelity_reference/1"
DEFECTS_SCHEMA = "fabric_jax.fidelity_reference_defects/1"
RECORDER_FILE = "sim_exp4_recorder.json"
RECORDER_SCHEMA = "fabric_jax.fidelity_reference_recorder/1"
#: A logged package that fails sooner than this after its start (s) is a defect of the run, not an outcome: the
#: belt's shortest run-off in the original's logs outside the broken segment is 30 s (one other task logs 0 s).
DEFECT_MAX_SECONDS = 10.0
CODE6_BITS = ABPS_BITS  # bit i of the 6-bit code (the vocabulary's, re-exported for readers of the reference)


class ReferenceError(ValueError):
    """A reference file is unusable; the message names the file and field."""


@dataclasses.dataclass(frozen=True, eq=False)
class Reference:
    """The original's simulation-study models (numpy, float64).

    mu, std: (n_types, n_policies) mean / std of the discounted task reward;
    raw_histograms: (n_policies, n_types, 64) as in the file; histograms: rows renormalised to 1;
    type_names / policy_names: file stems without extension, in model order;
    renormalised: ((policy, type, original row sum), ...); source: provenance text.
    """

    mu: np.ndarray
    std: np.ndarray
    raw_histograms: np.ndarray
    histograms: np.ndarray
    type_names: tuple[str, ...]
    policy_names: tuple[str, ...]
    renormalised: tuple[tuple[int, int, float], ...]
    source: str

    @property
    def n_types(self) -> int:
        return int(self.mu.shape[0])

    @property
    def n_policies(self) -> int:
        return int(self.mu.shape[1])

    def type_index(self, name: str) -> int:
        return _index(self.type_names, name, "type")

    def policy_index(self, name: str) -> int:
        return _index(self.policy_names, name, "policy")


def _index(names, name, what):
    stem = _stem(name)
    if stem not in names:
        raise ReferenceError(f"reference: unknown {what} {name!r} (known: {list(names)})")
    return names.index(stem)


def _stem(name: str) -> str:
    s = str(name).strip()
    for ext in (".pomdpx", ".POMDPx", ".POMDPX"):
        if s.endswith(ext):
            return s[: -len(ext)]
    return s


def convert_mat(mat_path, out_path=None) -> dict:
    """Read the original's ``.mat`` (scipy) and return (and write to ``out_path``) the JSON dict.

    Numbers are kept at full float64 precision (``repr``), names as file stems.
    """
    import scipy.io

    p = Path(mat_path)
    try:
        d = scipy.io.loadmat(str(p))
    except FileNotFoundError:
        raise ReferenceError(f"{p}: no such file") from None
    for k in ("mu_model", "std_model", "observation_model", "humtypes", "policies"):
        if k not in d:
            raise ReferenceError(f"{p}: field {k!r} missing")
    out = {
        "schema": SCHEMA,
        "source": (f"abps/{p.name} of cangorur/human_robot_collaboration (GPL-3.0), converted by "
                   "fabric_jax.fidelity.reference.convert_mat"),
        "type_names": [_stem(x) for x in np.asarray(d["humtypes"]).ravel()],
        "policy_names": [_stem(x) for x in np.asarray(d["policies"]).ravel()],
        "mu_model": np.asarray(d["mu_model"], np.float64).tolist(),
        "std_model": np.asarray(d["std_model"], np.float64).tolist(),
        "observation_model": np.asarray(d["observation_model"], np.float64).tolist(),
    }
    _parse(out, str(p))  # refuse what the product could not load
    if out_path is not None:
        Path(out_path).write_text(json.dumps(out, separators=(",", ":")) + "\n")
    return out


def _parse(d: dict, source: str) -> Reference:
    if d.get("schema") != SCHEMA:
        raise ReferenceError(f"{source}: field 'schema' is {d.get('schema')!r}, expected {SCHEMA!r}")
    try:
        mu = np.asarray(d["mu_model"], np.float64)
        sd = np.asarray(d["std_model"], np.float64)
        om = np.asarray(d["observation_model"], np.float64)
        tn = tuple(str(x) for x in d["type_names"])
        pn = tuple(str(x) for x in d["policy_names"])
    except KeyError as e:
        raise ReferenceError(f"{source}: field {e.args[0]!r} missing") from None
    if mu.ndim != 2 or sd.shape != mu.shape:
        raise ReferenceError(f"{source}: mu_model {mu.shape} / std_model {sd.shape} must be equal 2-D")
    n_t, n_p = mu.shape
    if om.shape != (n_p, n_t, 64):
        raise ReferenceError(f"{source}: observation_model has shape {om.shape}, expected ({n_p}, {n_t}, 64)")
    if len(tn) != n_t or len(pn) != n_p:
        raise ReferenceError(f"{source}: {len(tn)} type / {len(pn)} policy names for {n_t} x {n_p} models")
    for name, a in (("mu_model", mu), ("std_model", sd), ("observation_model", om)):
        bad = np.argwhere(~np.isfinite(a))
        if bad.size:
            raise ReferenceError(f"{source}: {name}{tuple(int(i) for i in bad[0])} is not finite")
    if np.any(om < 0):
        raise ReferenceError(f"{source}: observation_model{tuple(int(i) for i in np.argwhere(om < 0)[0])} < 0")
    sums = om.sum(-1)
    if np.any(sums <= 0):
        raise ReferenceError(f"{source}: observation_model{tuple(int(i) for i in np.argwhere(sums <= 0)[0])} "
                             "is all zero")
    off = np.argwhere(np.abs(sums - 1.0) > 1e-6)
    renorm = tuple((int(a), int(b), float(sums[a, b])) for a, b in off)
    return Reference(mu=mu, std=sd, raw_histograms=om, histograms=om / sums[..., None], type_names=tn,
                     policy_names=pn, renormalised=renorm, source=str(d.get("source", source)))


def _read(path, parse):
    """``parse(dict, source)`` of a JSON file, a missing or malformed file refused by name."""
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except FileNotFoundError:
        raise ReferenceError(f"{p}: no such file") from None
    except json.JSONDecodeError as e:
        raise ReferenceError(f"{p}: not JSON ({e})") from e
    return parse(d, str(p))


def _shipped(name, parse):
    f = resources.files("fabric_jax.fidelity").joinpath("data", name)
    return parse(json.loads(f.read_text()), f"fabric_jax/fidelity/data/{name}")


def load_reference_json(path) -> Reference:
    """A reference file in the shipped schema (e.g. one written by ``convert_mat``)."""
    return _read(path, _parse)


@lru_cache(maxsize=1)
def reference_models() -> Reference:
    """The shipped targets: the original's simulation study (``data/sim_exp4_7000t.json``)."""
    return _shipped(DATA_FILE, _parse)


def defective_tasks(outcomes, seconds, max_seconds: float = DEFECT_MAX_SECONDS) -> np.ndarray:
    """Bool per logged task: it failed (``outcomes`` "fail") sooner than ``max_seconds`` after its start.

    outcomes: (n,) "human" | "robot" | "fail"; seconds: (n,) from the task's start to its first end report.
    """
    o = np.asarray(outcomes)
    t = np.asarray(seconds, np.float64)
    if o.shape != t.shape:
        raise ValueError(f"defective_tasks: {o.shape} outcomes, {t.shape} durations")
    if np.any(~np.isfinite(t)) or np.any(t < 0):
        i = int(np.argmax(~np.isfinite(t) | (t < 0)))
        raise ValueError(f"defective_tasks: task {i} lasts {t[i]} s")
    return (o == "fail") & (t < max_seconds)


@dataclasses.dataclass(frozen=True, eq=False)
class ReferenceDefects:
    """Defective tasks behind the reference, per cell.

    defective, logged: (n_policies, n_types) int, tasks of the logs that are defects / all logged tasks of the cell;
    policy_names / type_names: the axes; tasks: ((file, task_id, policy, type, seconds), ...) of every defect;
    rule, source: provenance text.
    """

    defective: np.ndarray
    logged: np.ndarray
    policy_names: tuple[str, ...]
    type_names: tuple[str, ...]
    tasks: tuple
    rule: str
    source: str

    def clean_mask(self, policy_names=None, type_names=None) -> np.ndarray:
        """(P, T) bool, True where the cell has no defective task, in the given order (by name; default the file's)."""
        pi = [_index(self.policy_names, n, "policy") for n in policy_names] if policy_names is not None \
            else list(range(len(self.policy_names)))
        ti = [_index(self.type_names, n, "type") for n in type_names] if type_names is not None \
            else list(range(len(self.type_names)))
        return self.defective[np.ix_(pi, ti)] == 0


def _cell_counts(d: dict, source: str, schema: str, part: str, whole: str):
    """(part, whole, policy_names, type_names) of a per-cell counts file: (P, T) int arrays with 0 <= part <= whole,
    the schema and every field checked by name."""
    if d.get("schema") != schema:
        raise ReferenceError(f"{source}: field 'schema' is {d.get('schema')!r}, expected {schema!r}")
    try:
        a = np.asarray(d[part], np.int64)
        n = np.asarray(d[whole], np.int64)
        pn = tuple(str(x) for x in d["policy_names"])
        tn = tuple(str(x) for x in d["type_names"])
    except KeyError as e:
        raise ReferenceError(f"{source}: field {e.args[0]!r} missing") from None
    if a.shape != (len(pn), len(tn)) or n.shape != a.shape:
        raise ReferenceError(f"{source}: {part} {a.shape} / {whole} {n.shape} for {len(pn)} policies x "
                             f"{len(tn)} types")
    if np.any(a < 0) or np.any(a > n):
        i = tuple(int(x) for x in np.argwhere((a < 0) | (a > n))[0])
        raise ReferenceError(f"{source}: {part}{i} = {a[i]} outside [0, {whole} = {n[i]}]")
    return a, n, pn, tn


def _parse_defects(d: dict, source: str) -> ReferenceDefects:
    bad, n, pn, tn = _cell_counts(d, source, DEFECTS_SCHEMA, "defective", "logged")
    try:
        tasks = tuple(tuple(x) for x in d["tasks"])
    except KeyError as e:
        raise ReferenceError(f"{source}: field {e.args[0]!r} missing") from None
    if len(tasks) != int(bad.sum()):
        raise ReferenceError(f"{source}: {len(tasks)} tasks listed, defective sums to {int(bad.sum())}")
    return ReferenceDefects(defective=bad, logged=n, policy_names=pn, type_names=tn, tasks=tasks,
                            rule=str(d.get("rule", "")), source=str(d.get("source", source)))


def load_reference_defects(path) -> ReferenceDefects:
    """A defects file in the shipped schema (e.g. one written by ``benchmarks/bench_fidelity.py --defects``)."""
    return _read(path, _parse_defects)


@lru_cache(maxsize=1)
def reference_defects() -> ReferenceDefects:
    """The shipped defects of the reference's run (``data/sim_exp4_defects.json``)."""
    return _shipped(DEFECTS_FILE, _parse_defects)


@dataclasses.dataclass(frozen=True, eq=False)
class ReferenceRecorder:
    """How the reference's recorder saw each cell's tasks.

    tasks: (n_policies, n_types) int, the logged tasks with a decision step (the defective ones left out);
    first_recorded: (n_policies, n_types) int, those whose first decision step has an observation record;
    policy_names / type_names: the axes; rule, source: provenance text.
    """

    tasks: np.ndarray
    first_recorded: np.ndarray
    policy_names: tuple[str, ...]
    type_names: tuple[str, ...]
    rule: str
    source: str

    def first_step_rates(self, policy_names, kinds, cells) -> np.ndarray:
        """(P,) float: per policy of ``policy_names`` the share of tasks whose first step was recorded, pooled
        over every policy of the same controller kind (``kinds`` (P,), e.g. ``RobotPolicy.kind``) in the cells
        ``cells`` ((P, T) bool over ``policy_names`` x this file's types, e.g. the fit half without defects).
        A kind without a logged task in those cells is refused."""
        pi = [_index(self.policy_names, n, "policy") for n in policy_names]
        kinds = np.asarray(kinds)
        cells = np.asarray(cells, bool)
        if kinds.shape != (len(pi),) or cells.shape != (len(pi), len(self.type_names)):
            raise ValueError(f"first_step_rates: kinds {kinds.shape} / cells {cells.shape} for {len(pi)} policies x "
                             f"{len(self.type_names)} types")
        n, f = self.tasks[pi] * cells, self.first_recorded[pi] * cells
        out = np.zeros(len(pi))
        for k in np.unique(kinds):
            m = kinds == k
            tot = n[m].sum()
            if tot == 0:
                raise ValueError(f"first_step_rates: no logged task of controller kind {int(k)} "
                                 f"({[p for p, x in zip(policy_names, m) if x]}) in the cells given")
            out[m] = f[m].sum() / tot
        return out


def _parse_recorder(d: dict, source: str) -> ReferenceRecorder:
    f, n, pn, tn = _cell_counts(d, source, RECORDER_SCHEMA, "first_recorded", "tasks")
    return ReferenceRecorder(tasks=n, first_recorded=f, policy_names=pn, type_names=tn, rule=str(d.get("rule", "")),
                             source=str(d.get("source", source)))


def load_reference_recorder(path) -> ReferenceRecorder:
    """A recorder file in the shipped schema (e.g. one written by ``benchmarks/bench_fidelity.py --recorder``)."""
    return _read(path, _parse_recorder)


@lru_cache(maxsize=1)
def reference_recorder() -> ReferenceRecorder:
    """The shipped recorder counts of the reference's run (``data/sim_exp4_recorder.json``)."""
    return _shipped(RECORDER_FILE, _parse_recorder)
