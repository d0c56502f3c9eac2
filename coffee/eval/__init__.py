"""Evaluation: the paper's metrics (``metrics``), baselines (``baselines``, ``coffee_method``), the evaluation
loop (``evaluate``), tables (``report``), figures (``plots``) and where the model config's numbers come from
(``calibrate``: the working scale and the match rule). ``python -m coffee.evaluate`` runs the evaluation.

Submodules are imported on use so that ``coffee.eval.metrics`` stays cheap for training code.
"""
