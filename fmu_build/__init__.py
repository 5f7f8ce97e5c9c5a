"""Build the project's hull FMUs (FMI 2.0 or 3.0 co-simulation) from C source.

Each model is a folder here (``usv3dof/``: ``variables.toml``, ``model.c``,
``README.md``) compiled together with the shared FMI code in ``fmi2/`` (and
``fmi3/`` for FMI 3.0 models). Models: ``usv3dof`` (the paper's 13 m hull),
``usv3dof_fmi3`` (the same as FMI 3.0), ``otter`` (Fossen's 2 m Otter USV), and
two test hulls with foreign conventions, ``usv3dof_renamed`` and ``usv3dof_enu_deg``.
"""

from ._build import DEFAULT_OUT_DIR, build_fmu, ensure_fmu, list_models, model_names
from ._errors import FmuBuildError

__all__ = ["DEFAULT_OUT_DIR", "FmuBuildError", "build_fmu", "ensure_fmu", "list_models", "model_names"]
