"""The online runtime: loads an export, runs FABRIC's Algorithm 1 with the decision-trigger logic.

Small on purpose: numpy, json and mcap only (no JAX on the decision path, no MJX, Hydra or
pandas), so it starts and makes its first decision in a fraction of a second on a CPU.

    rt = Runtime.open("export/", state_file="worker.json", record="session.mcap")
    rt.task_start(t=0.0)
    for out in rt.observe(0.1, [True, False, False, False, False, False, False, False, False]):
        print(out["action"], out["reason"])
    rt.task_end(t=60.0)

CLI: ``python -m fabric_jax.runtime EXPORT_DIR`` (see ``fabric_jax.runtime.cli``).
"""

from fabric_jax.runtime.core import (  # noqa: F401
    Decision,
    FabricAgent,
    Lookahead,
    belief_update,
    policy_lookup,
    select_policy,
    type_belief_update,
)
from fabric_jax.runtime.protocol import InputError, Message, parse_line  # noqa: F401
from fabric_jax.runtime.session import RealtimeLoop, Runtime, replay, serve_socket  # noqa: F401
from fabric_jax.runtime.trigger import (  # noqa: F401
    DecisionQueue,
    Request,
    TriggerConfig,
    TriggerState,
    on_observation,
    on_timer,
)

__all__ = ["Runtime", "RealtimeLoop", "FabricAgent", "Decision", "Lookahead", "InputError", "Message", "parse_line",
           "replay", "serve_socket", "TriggerConfig", "TriggerState", "on_observation", "on_timer",
           "DecisionQueue", "Request", "belief_update", "policy_lookup", "select_policy", "type_belief_update"]
