"""Evaluation: every measurement of COFFEE beside its baselines, on the same pairs by the same code.

- methods: ``baselines`` (the :class:`~coffee.eval.baselines.FeatureMethod` interface, the classical
  methods, ``build_method`` by name from ``conf/methods/``), ``learned`` (DISK, ALIKED, XFeat, DeDoDe;
  ``install_baselines`` installs their weights), ``coffee_method`` (COFFEE behind the same interface);
- ``data``: frames out of a pair sample, splits read or generated; ``timing``: stage clocks, peak memory;
- the paper's evaluation: ``evaluate`` (the loop behind ``python -m coffee.evaluate``), ``report`` (its
  tables), ``plots`` (its figures); ``calibrate``: where the model config's numbers come from;
- ``pose_runs``: per-pair pose runs of the pose benches; ``bench``: one module per ``python -m coffee.bench``
  benchmark.

The matching metrics are :mod:`coffee.matching.metrics` (training validation shares them).
"""
