"""Executors: the seam through which a model build's independent tasks run, in this process
or (optional extra `shellpga[dask]`) on a Dask cluster.
"""

from .dask_executor import (
    DaskExecutor,
    parse_cluster_spec,
    task_name,
)
from .executor import (
    Executor,
    LocalExecutor,
)

__all__ = [
    "DaskExecutor",
    "Executor",
    "LocalExecutor",
    "parse_cluster_spec",
    "task_name",
]
