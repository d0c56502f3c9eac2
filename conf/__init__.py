"""Hydra configuration shipped inside the package (installed as ``coffee.conf``)."""
