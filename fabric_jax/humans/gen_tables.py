"""Transcribe the reference trait MDPs into ``fabric_jax/humans/data/trait_tables.json``.

Run once, by hand, when the reference changes (the product never reads the reference):

    python -m fabric_jax.humans.gen_tables ../shared/reference [out.json]

Schema ``fabric_jax.humans.trait_tables/1`` (JSON object):

- ``schema``: the string above; ``description``: free text.
- ``states`` (12 names), ``actions`` (5 names): the order of every table.
- ``gamma``: discount; ``b0``: initial state distribution (12 numbers).
- ``tables``: ``{name: {"source", "sha256", "T", "R"}}`` for each of the eight files
  ``human_models/traits/<name>.POMDPx``: ``T[a][s][s']`` = P(s' | s, a) (5 x 12 x 12),
  ``R[a][s']`` = reward of action ``a`` landing in ``s'`` (5 x 12; the files give rewards on
  (action, next state)). ``sha256`` is the digest of the source file.

The files are read with ``fabric_jax.models.io.load_model`` (the project's POMDPX importer),
so ``tests/test_humans_tables.py`` can assert the shipped tables equal what it loads.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np

from fabric_jax.humans.spec import HUMAN_ACTIONS, HUMAN_STATES, TRAIT_EXTREMES

SCHEMA = "fabric_jax.humans.trait_tables/1"
TABLE_NAMES = ("average",) + tuple(sorted({n for pair in TRAIT_EXTREMES.values() for n in pair} - {"average"}))


def _load(path: Path):
    from fabric_jax.models.io import load_model

    m = load_model(path)
    T = np.asarray(m.T, np.float64)
    R = np.asarray(m.R, np.float64)
    if tuple(m.states) != HUMAN_STATES or tuple(m.actions) != HUMAN_ACTIONS:
        raise ValueError(f"{path}: states/actions {m.states}/{m.actions} differ from fabric_jax.humans.spec")
    spread = np.abs(R - R[:, :1, :]).max()
    if spread > 0:
        raise ValueError(f"{path}: reward depends on the current state (spread {spread}); schema stores R[a, s']")
    return T, R[:, 0, :], float(np.asarray(m.gamma)), np.asarray(m.b0, np.float64)


def build(reference_dir) -> dict:
    """The JSON document for the reference directory ``reference_dir`` (holding human_models/)."""
    ref = Path(reference_dir)
    tables, gamma, b0 = {}, None, None
    for name in TABLE_NAMES:
        rel = f"human_models/traits/{name}.POMDPx"
        path = ref / rel
        T, R, g, b = _load(path)
        if gamma is None:
            gamma, b0 = g, b
        elif g != gamma or not np.array_equal(b, b0):
            raise ValueError(f"{path}: gamma/b0 differ from average.POMDPx")
        tables[name] = {
            "source": rel,
            "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
            "T": np.round(T, 12).tolist(),
            "R": np.round(R, 12).tolist(),
        }
    return {
        "schema": SCHEMA,
        "description": "Single-trait human MDPs transcribed from the FABRIC reference "
                       "(cangorur/human_robot_collaboration, GPL-3.0, data only). T[a][s][s'], R[a][s'].",
        "states": list(HUMAN_STATES),
        "actions": list(HUMAN_ACTIONS),
        "gamma": gamma,
        "b0": b0.tolist(),
        "tables": tables,
    }


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        print(__doc__)
        return 2
    out = Path(argv[1]) if len(argv) > 1 else Path(__file__).with_name("data") / "trait_tables.json"
    doc = build(argv[0])
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
