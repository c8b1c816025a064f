"""Reading logged interactions into ``Sequences``: step tables (parquet/CSV) from rollouts or the lab.

Step-table schema (one row per decision step; parquet or CSV):

============== ======== ===========================================================
column         required meaning
============== ======== ===========================================================
sequence       yes      id of the sequence (any hashable: int or str); rows of one
                        id form one sequence. Rollout tables may instead carry
                        ``pair``, ``task``, ``subtask`` (their combination is the id)
step           yes      order of the step inside its sequence (integers, increasing)
action         yes      the robot action taken: name (e.g. ``grasp``) or index
observation    yes      observation class received after it: name or index
                        (rollout tables: ``obs_class``)
state          no       labelled state *after* the step: name or index (rollout
                        tables: ``true_state``); needed for supervised fitting
state_before   no       labelled state before the step; read on a sequence's first
                        row (default: the most likely state of the model's b0)
============== ======== ===========================================================

Every problem names the file, the row and the value.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from fabric_jax.learning.sequences import Sequences, make_sequences
from fabric_jax.models.pomdp import POMDP

__all__ = ["read_table", "sequences_from_table", "load_sequences"]

_ALIASES = {"obs_class": "observation", "robot_action": "action", "true_state": "state"}


def read_table(path) -> pd.DataFrame:
    """A step table from .parquet or .csv; refuses empty or unreadable files naming the file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: empty file (expected a step table)")
    suf = path.suffix.lower()
    try:
        if suf == ".parquet":
            df = pd.read_parquet(path)
        elif suf == ".csv":
            df = pd.read_csv(path)
        else:
            raise ValueError(f"{path}: unknown table format {suf!r} (expected .parquet or .csv)")
    except (ValueError, OSError) as e:  # pyarrow's ArrowInvalid is a ValueError
        msg = str(e)
        if msg.startswith(str(path)):
            raise ValueError(msg) from None
        raise ValueError(f"{path}: cannot read step table ({type(e).__name__}: {msg})") from None
    if len(df) == 0:
        raise ValueError(f"{path}: the table has no rows")
    return df


def _integer(v) -> int | None:
    """``v`` as an int if it is an integral number (2, 2.0, "2"); None for 2.7, NaN, inf, bools, text."""
    if isinstance(v, (bool, np.bool_)) or v is None:
        return None
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, str):
        return int(v) if v.lstrip("-").isdigit() else None
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return int(x) if np.isfinite(x) and x == int(x) else None


def _show(v) -> str:
    return repr(v.item() if isinstance(v, np.generic) else v)


def _check_steps(df: pd.DataFrame, source: str, labels) -> None:
    """Step numbers must be integers and sequence ids present (NaN ids would be dropped by grouping)."""
    for j, v in enumerate(df["step"].to_numpy()):
        if _integer(v) is None:
            raise ValueError(f"{source}: {labels[j]}: step {_show(v)} is not an integer")
    seq = df["sequence"]
    if seq.isna().any():
        j = int(np.flatnonzero(seq.isna().to_numpy())[0])
        raise ValueError(f"{source}: {labels[j]}: sequence id is missing ({_show(seq.iloc[j])})")


def _to_index(values: pd.Series, names: tuple[str, ...], n: int, column: str, source: str, rows) -> np.ndarray:
    out = np.empty(len(values), np.int64)
    lookup = {nm: i for i, nm in enumerate(names)}
    for j, (row, v) in enumerate(zip(rows, values)):
        if isinstance(v, str) and not v.lstrip("-").isdigit():
            if v not in lookup:
                raise ValueError(f"{source}: {row}: unknown {column} {v!r} (known: {', '.join(names)})")
            out[j] = lookup[v]
        else:
            iv = _integer(v)
            if iv is None:
                raise ValueError(f"{source}: {row}: {column} {_show(v)} is neither a name nor an integer index") from None
            if not 0 <= iv < n:
                raise ValueError(f"{source}: {row}: {column} {iv} out of range 0..{n - 1}")
            out[j] = iv
    return out


def sequences_from_table(df: pd.DataFrame, model: POMDP, source: str = "table", need_states: bool = False) -> Sequences:
    """Group a step table into padded ``Sequences`` in the model's alphabets."""
    df = df.rename(columns={k: v for k, v in _ALIASES.items() if k in df.columns and v not in df.columns})
    if "sequence" not in df.columns and {"pair", "task", "subtask"} <= set(df.columns):
        df = df.assign(sequence=list(zip(df["pair"], df["task"], df["subtask"])))
    missing = [c for c in ("sequence", "step", "action", "observation") if c not in df.columns]
    if need_states and "state" not in df.columns:
        missing.append("state")
    if missing:
        raise ValueError(f"{source}: missing column(s) {', '.join(missing)} (have: {', '.join(map(str, df.columns))})")
    rows = np.arange(len(df))
    # errors name the row, or the MCAP message index for tables read from recordings
    labels = np.array([f"message {m}" for m in df["message"]] if "message" in df.columns
                      else [f"row {r}" for r in rows], dtype=object)
    _check_steps(df, source, labels)
    act = _to_index(df["action"], model.actions, model.n_actions, "action", source, labels)
    obs = _to_index(df["observation"], model.observations, model.n_obs, "observation", source, labels)
    has_state = "state" in df.columns
    st = _to_index(df["state"], model.states, model.n_states, "state", source, labels) if has_state else None
    before = None
    if has_state and "state_before" in df.columns:
        sb = df["state_before"]
        ok = sb.notna().to_numpy()
        before = np.full(len(df), -1)
        if ok.any():
            before[ok] = _to_index(sb[ok], model.states, model.n_states, "state_before", source, labels[ok])
    default_s0 = int(np.argmax(np.asarray(model.b0)))
    A, Z, S = [], [], []
    order = df.assign(_row=rows).sort_values(["sequence", "step"], kind="stable") if len(df) else df
    for _, g in order.groupby("sequence", sort=False):
        idx = g["_row"].to_numpy()
        steps = g["step"].to_numpy()
        if len(np.unique(steps)) != len(steps):
            raise ValueError(f"{source}: {labels[int(idx[0])]}: sequence {g['sequence'].iloc[0]!r} repeats a step number")
        A.append(act[idx])
        Z.append(obs[idx])
        if has_state:
            s0 = before[idx[0]] if before is not None and before[idx[0]] >= 0 else default_s0
            S.append(np.concatenate([[s0], st[idx]]))
    return make_sequences(A, Z, S if has_state else None, n_actions=model.n_actions, n_obs=model.n_obs,
                          n_states=model.n_states, source=source)


def load_sequences(path, model: POMDP, need_states: bool = False) -> Sequences:
    """Read a step table file (.parquet/.csv) or an MCAP recording into ``Sequences``."""
    path = Path(path)
    if path.suffix.lower() == ".mcap":
        from fabric_jax.learning.mcap_input import table_from_mcap

        df = table_from_mcap(path)
    else:
        df = read_table(path)
    return sequences_from_table(df, model, source=str(path), need_states=need_states)
