"""Small example model files shipped with the package, and their paths.

    python -m fabric_jax.models.examples            # list the examples with their paths
    python -m fabric_jax.models.examples tiger      # print the path of one (tiger.pomdp)
    fabric-solve "$(python -m fabric_jax.models.examples tiger)" --out tiger.policy

Files live in ``fabric_jax/models/data/examples/`` (provenance in the README there).
"""

from __future__ import annotations

import sys
from importlib import resources
from pathlib import Path

__all__ = ["EXAMPLES", "path", "main"]

#: name -> (file name, one-line description)
EXAMPLES = {
    "tiger": ("tiger.pomdp", "the tiger problem, Cassandra .pomdp (2 states, 3 actions, 2 observations)"),
    "tiger.pomdpx": ("tiger.pomdpx", "the tiger problem, APPL POMDPX"),
}


def path(name: str = "tiger") -> Path:
    """Path of the example model ``name`` (a key of ``EXAMPLES`` or a file name in the examples folder)."""
    by_file = {f: f for f, _ in EXAMPLES.values()}
    fname = EXAMPLES[name][0] if name in EXAMPLES else by_file.get(name)
    if fname is None:
        raise ValueError(f"unknown example {name!r}; known: {', '.join(EXAMPLES)}")
    p = Path(str(resources.files("fabric_jax.models") / "data" / "examples" / fname))
    if not p.is_file():
        raise FileNotFoundError(f"example {name!r}: {p} is missing from the installed package")
    return p


def main(argv=None) -> int:
    """Print the path of each named example (all, with descriptions, when none is named)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv:
        for name, (_, desc) in EXAMPLES.items():
            print(f"{name}\t{path(name)}\t{desc}")
        return 0
    try:
        for name in argv:
            print(path(name))
    except (ValueError, FileNotFoundError) as e:
        print(f"fabric_jax.models.examples: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
