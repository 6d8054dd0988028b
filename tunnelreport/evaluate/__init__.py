"""The paper's simulation experiments (Figure 7, Table 5): protocol, runners, tables and plots."""

from tunnelreport.evaluate.experiment import (
    METHODS,
    PAPER_TABLE5,
    SCENARIOS,
    Protocol,
    collect,
    execute,
    pending,
    plan_runs,
    table5,
    tables,
)
from tunnelreport.evaluate.runner import RunSpec, run_one

__all__ = ["METHODS", "PAPER_TABLE5", "SCENARIOS", "Protocol", "RunSpec", "collect", "execute", "pending",
           "plan_runs", "run_one", "table5", "tables"]
