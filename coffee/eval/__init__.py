"""Evaluation: the paper's metrics (``metrics``), baselines (``baselines``, ``coffee_method``), the evaluation
loop (``evaluate``), tables (``report``) and figures (``plots``). ``python -m coffee.evaluate`` runs it all.

Submodules are imported on use so that ``coffee.eval.metrics`` stays cheap for training code.
"""
