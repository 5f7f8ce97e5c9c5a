"""Build the test-only hull FMU that fails on demand (see fmi2_faulty.c beside this file).

Its source tree is assembled in a temporary folder from the real parts: the shared
FMI 2 boilerplate and the usv3dof equations and variable table, plus two parameters,
``fault_time`` [s] and ``fault_kind`` (`FAULT_KINDS`). Nothing of it enters fmu_build/.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from fmu_build import build_fmu
from fmu_build._build import PACKAGE_DIR

HERE = Path(__file__).resolve().parent
MODEL = "faulty_hull"
#: fault_kind values (fmi2_faulty.c).
FAULT_KINDS = {"none": 0, "nan_ok": 1, "fatal": 2, "error": 3}
_FAULT_VARIABLES = '''
[[variables]]
name = "fault_time"
causality = "parameter"
unit = "s"
start = 1e300
description = "The first step ending after this time fails"

[[variables]]
name = "fault_kind"
causality = "parameter"
unit = "1"
start = 0.0
description = "0 none, 1 NaN state with fmi2OK, 2 fmi2Fatal, 3 fmi2Error"
'''


def build_faulty_fmu(work_dir: Path) -> Path:
    """Assemble the sources under `work_dir`/src and build `work_dir`/faulty_hull.fmu."""
    src = work_dir / "src"
    shared = src / "fmi2"
    shared.mkdir(parents=True)
    for header in ("engine.h", "model.h", "sea.h"):
        shutil.copyfile(PACKAGE_DIR / "fmi2" / header, shared / header)
    # Included by fmi2_faulty.c, not compiled on its own: hence the .h name.
    shutil.copyfile(PACKAGE_DIR / "fmi2" / "fmi2_slave.c", shared / "fmi2_slave_impl.h")
    shutil.copyfile(HERE / "fmi2_faulty.c", shared / "fmi2_faulty.c")
    model = src / MODEL
    model.mkdir()
    shutil.copyfile(PACKAGE_DIR / "usv3dof" / "model.c", model / "model.c")
    table = (PACKAGE_DIR / "usv3dof" / "variables.toml").read_text(encoding="utf-8")
    table = table.replace('identifier = "usv3dof"', f'identifier = "{MODEL}"', 1)
    (model / "variables.toml").write_text(table + _FAULT_VARIABLES, encoding="utf-8")
    return build_fmu(MODEL, work_dir, source_root=src)
