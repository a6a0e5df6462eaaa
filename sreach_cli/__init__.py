"""Command-line tools of sreach-gym (the ``scripts`` layer, importable as a package).

Console commands (``[project.scripts]`` in ``pyproject.toml``), each also runnable as
``python -m sreach_cli.<module>`` and as ``python scripts/<module>.py``:

=====================  ===========================  =============================================
command                module                       what it does
=====================  ===========================  =============================================
``sreach-demo``        :mod:`sreach_cli.demo`       end-to-end CWH demo (``make demo``)
``sreach-train``       :mod:`sreach_cli.train`      train PPO/SAC with or without a shield
``sreach-evaluate``    :mod:`sreach_cli.evaluate`   certified vs empirical safety of a policy
``sreach-plot``        :mod:`sreach_cli.plot`       learning curves and safety of a run folder
``sreach-verify``      :mod:`sreach_cli.verify`     stochastic reach sets with a Monte Carlo check
``sreach-benchmark``   :mod:`sreach_cli.benchmark`  every ``benchmarks/*.py``, one report
=====================  ===========================  =============================================

Every command parses its arguments before importing numpy, torch or the reachability stack,
so ``--help`` and argument errors are immediate. The shared defaults and argument checks are
in :mod:`sreach_cli.options`.
"""

__version__ = "0.1.0"
