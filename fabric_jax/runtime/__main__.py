import sys

from fabric_jax.runtime.cli import main

sys.exit(main())
