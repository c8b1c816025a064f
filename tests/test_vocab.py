"""fabric_jax.vocab: one JAX-free vocabulary, and the modules that use the names agree with it."""

import subprocess
import sys

import numpy as np

from fabric_jax import vocab


def test_enums_index_their_name_tuples():
    pairs = [(vocab.OBSERVABLES, vocab.Observable), (vocab.ABPS_BITS, vocab.AbpsBit),
             (vocab.GESTURES, vocab.Gesture), (vocab.ROBOT_ACTIONS, vocab.RobotAction),
             (vocab.HUMAN_ACTIONS, vocab.HumanAction), (vocab.HUMAN_STATES, vocab.HumanMdpState),
             (vocab.APOMDP_STATES, vocab.ApomdpState)]
    for names, enum in pairs:
        assert len(set(names)) == len(names)
        assert [m.name for m in enum] == list(names)
        assert [int(m) for m in enum] == list(range(len(names)))
    assert vocab.N_OBSERVABLES == 9 and vocab.N_ABPS_BITS == 6
    assert vocab.RobotAction.grasp == 1 and vocab.HumanAction.warnRobot == 4
    assert set(vocab.REACTIVE_ACTIONS) <= set(vocab.ROBOT_ACTIONS)


def test_vocab_imports_no_jax_or_numpy():
    code = "import sys, fabric_jax.vocab; print(sorted(m for m in ('jax', 'numpy') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_users_take_the_vocabulary_from_vocab():
    from fabric_jax.models import observations
    from fabric_jax.runtime import synthetic

    assert observations.OBSERVABLES is vocab.OBSERVABLES
    assert observations.ABPS_BITS is vocab.ABPS_BITS
    assert synthetic.OBSERVABLES is vocab.OBSERVABLES
    assert synthetic.ACTIONS is vocab.ROBOT_ACTIONS
    # bit i of the packed code is observable i
    code = observations.encode(np.eye(9, dtype=bool))
    assert [int(c) for c in code] == [1 << int(o) for o in vocab.Observable]
