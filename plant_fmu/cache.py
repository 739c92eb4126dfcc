"""The build cache's functions under their first import path: they live in plant_fmu.toolchain.

Kept for controller/design.py, whose bytes are hashed into every gains document (``design_sources``): editing its
import line would change the gains' sha256 in every run's provenance without changing a gain.
"""
from plant_fmu.toolchain import cache_dir, sha256_file

__all__ = ["cache_dir", "sha256_file"]
