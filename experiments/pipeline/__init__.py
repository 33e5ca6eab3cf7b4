"""The study's stages as functions: typed requests in, typed (JSON-serialisable) results out.

One module per stage or group: :mod:`~experiments.pipeline.design` (QFT design),
:mod:`~experiments.pipeline.verify` (classical verification), :mod:`~experiments.pipeline.tune`
(joint tuning through the simulator), :mod:`~experiments.pipeline.scenarios` (the paper's flight
experiments), :mod:`~experiments.pipeline.certify` (the Monte Carlo certificate),
:mod:`~experiments.pipeline.report` (report.json / report.html), :mod:`~experiments.pipeline.retune`
(re-design for a changed vehicle) and :mod:`~experiments.pipeline.run` (the whole study, stage by
stage, resumable). The commands in :mod:`experiments.commands` are argument adapters over these:
parse the arguments, build the request, call the stage, print, return the exit status.

A request is a small frozen dataclass naming what the stage needs (never an
``argparse.Namespace``). A result that is stored and read back on resume (a stage of
``qftjax run``) is a :class:`~experiments.pipeline.records.StageResult`: ``to_json()`` gives the
dict written to ``stage.json``, ``from_json()`` reads it back.

Like the command modules, these import nothing heavy (JAX, the simulator, matplotlib) at module
level: the functions do, so ``qftjax --help`` stays light.
"""
