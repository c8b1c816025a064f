"""Transcribe the built-in models from the reference POMDPX files into fabric_jax/models/data/*.json.

Run once (and again only if the reference data change); the product never reads ../shared:

    /work/venv/bin/python tools/transcribe_models.py [--shared ../shared] [--out fabric_jax/models/data]

Every table row of these files sums to 1 within 1e-6, so the files are loaded
with ``normalise=False`` (a row that needed rescaling would stop the script).
``tests/test_builtin_models.py`` re-runs this transcription in memory and checks
that the shipped JSON equals it and the reference files.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fabric_jax.models.io import load_model  # noqa: E402
from fabric_jax.models.library import write_model_json  # noqa: E402

#: built-in file -> (reference file relative to shared/reference, name, description)
SOURCES = {
    "user_study_apomdp.json": (
        "robot_models/user_study/exp1_proactive.pomdpx", "user_study_apomdp",
        "A-POMDP of the physical user study (default base model): 12 states incl. HumanDoingOk, "
        "5 actions, 14 observation classes; rewards on (action, next state)."),
    "simulation_apomdp.json": (
        "robot_models/sim_library/base.pomdpx", "simulation_apomdp",
        "A-POMDP of the simulation study: 11 states (NoNeedHelp, no HumanDoingOk), 5 actions, "
        "12 observation classes; rewards on (action, next state)."),
    "reactive_mdp.json": (
        "robot_models/user_study/exp1_reactive.pomdpx", "reactive_mdp",
        "Reactive baseline MDP: 6 states, 3 actions; rewards on (action, next state). "
        "robot_models/sim_library/reactive.pomdpx holds the same numbers."),
}


def transcribe(shared: Path) -> dict[str, str]:
    """{file name: JSON text} for every built-in model."""
    out = {}
    for fname, (rel, name, desc) in SOURCES.items():
        model = load_model(shared / "reference" / rel, normalise=False).replace(name=name)
        src = f"{rel} of cangorur/human_robot_collaboration (GPL-3.0), transcribed by tools/transcribe_models.py"
        out[fname] = write_model_json(model, source=src, description=desc)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", type=Path, default=REPO.parent / "shared")
    ap.add_argument("--out", type=Path, default=REPO / "fabric_jax" / "models" / "data")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for fname, text in transcribe(args.shared).items():
        (args.out / fname).write_text(text, encoding="utf-8")
        print(f"wrote {args.out / fname}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
