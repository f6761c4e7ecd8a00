"""`apclab reproduce`: every experiment into `OUT/<name>/`, then the report `OUT/index.html`.

Three modules, imported in this order and never back: `records` (outcomes, stamps, the key that makes results
current, the machine), `report` (the HTML page of a `Reproduction`), `runner` (running the experiments).
"""

from apclab.reproduce.records import (
    MODELS,
    RUN_RECORD,
    STAMP,
    Outcome,
    Reproduction,
    check_counts,
    check_out,
    code_version,
    command,
    default_seeds,
    experiment_key,
    is_current,
    machine,
    select,
)
from apclab.reproduce.runner import reproduce

__all__ = ["MODELS", "RUN_RECORD", "STAMP", "Outcome", "Reproduction", "check_counts", "check_out", "code_version",
           "command", "default_seeds", "experiment_key", "is_current", "machine", "reproduce", "select"]
