"""Evaluation: the paper's metrics (``metrics``), baselines (``baselines``, ``learned``,
``coffee_method``; ``install_baselines`` installs the learned ones' weights), the evaluation
loop (``evaluate``), tables (``report``), figures (``plots``) and where the model config's numbers come from
(``calibrate``: the working scale and the match rule). ``python -m coffee.evaluate`` runs the evaluation.

Submodules are imported on use so that ``coffee.eval.metrics`` stays cheap for training code.
"""
