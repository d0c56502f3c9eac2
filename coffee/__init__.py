"""COFFEE: Celestial Occlusion Fast FEature Extractor, asteroid relative pose from self-cast shadows."""

__version__ = "0.1.0"
