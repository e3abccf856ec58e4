"""The whole chain in one command: ``clfd reproduce --profile quick|paper [--out DIR]``.

1. generate the data set when absent (or take ``--data``),
2. train every method x encoder x seed on the seen cameras (resumable runs),
3. evaluate each run's best checkpoint: test-split alignment error and stage classification,
4. train DDPG + HER agents on each method's embeddings and an oracle (box position goal),
5. write ``report.md`` with the tables beside the paper's numbers, the plots, the configs,
   the software versions, the rendering adapter and the wall times (:mod:`clfd.reproduce.report`).

:func:`reproduce` calls one function per stage in turn (:func:`make_data`,
:func:`train_encoders`, :func:`evaluate_encoders`, :func:`train_agents`, then the report's).

Every stage keeps its results in ``DIR`` (``runs/``, ``eval/``, ``rl/``), so a rerun resumes where a
kill stopped it and only redoes what is missing.
"""

from clfd.reproduce.command import ReproduceArgs, add_arguments, run
from clfd.reproduce.profiles import (
    PROFILES,
    STEPS_PER_DEMO,
    DataConfig,
    Profile,
    StageConfig,
    estimate_training_seconds,
    fit_to_budget,
    training_run,
)
from clfd.reproduce.report import claims_table
from clfd.reproduce.stages import reproduce

__all__ = [
    "PROFILES",
    "STEPS_PER_DEMO",
    "DataConfig",
    "Profile",
    "ReproduceArgs",
    "StageConfig",
    "add_arguments",
    "claims_table",
    "estimate_training_seconds",
    "fit_to_budget",
    "reproduce",
    "run",
    "training_run",
]
