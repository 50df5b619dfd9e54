"""``bench matrix``: the grid of defenses x train attacks x seeds (:mod:`.grid`), what a call asked for
(:mod:`.config`), one task in a worker (:mod:`.worker`), where tasks run (:mod:`.executors`), and
the plan and schedule against the store (:mod:`.run`). Each cell is one trained model evaluated on
every test attack; a killed matrix resumes where it stopped.

``from trajrobust import matrix`` gives the public names of its modules (``matrix.run_matrix``...).
"""
# ruff: noqa: F401  (the package re-exports its modules' public names)

from trajrobust.matrix.config import MatrixConfig, plugin_modules, run_config
from trajrobust.matrix.executors import resolve_executor
from trajrobust.matrix.grid import (
    ALL_DEFENSES,
    EXECUTORS,
    HELPER_DEFENSES,
    PAPER_DEFENSES,
    PAPER_TRAIN_ATTACKS,
    Cell,
    closure,
    dependencies,
    expand_grid,
    level,
    parse_list,
    parse_seeds,
    uses_train_attack,
)
from trajrobust.matrix.run import MatrixReport, PlannedCell, plan, run_matrix
from trajrobust.matrix.worker import Task, run_task
