"""Build the project's hull FMUs (FMI 2.0 co-simulation) from C source.

Each model is a folder here (``usv3dof/``: ``variables.toml``, ``model.c``,
``README.md``) compiled together with the shared FMI 2 code in ``fmi2/``.
"""

from ._build import DEFAULT_OUT_DIR, build_fmu, ensure_fmu
from ._errors import FmuBuildError

__all__ = ["DEFAULT_OUT_DIR", "FmuBuildError", "build_fmu", "ensure_fmu"]
