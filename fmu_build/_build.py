"""Compile a model folder and the shared FMI 2 code into a co-simulation FMU."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import uuid
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import fmpy

from ._codegen import model_description_xml, variables_h
from ._errors import FmuBuildError
from ._table import load_table

PACKAGE_DIR = Path(__file__).resolve().parent
PROJECT_ROOT = PACKAGE_DIR.parent
DEFAULT_OUT_DIR = PROJECT_ROOT / "build" / "fmu"

SHARED_DIR = "fmi2"
TABLE = "variables.toml"
README = "README.md"
FMI_HEADER_DIR = Path(fmpy.__file__).parent / "c-code"
FMI_HEADERS = ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")

CFLAGS = ("-std=c99", "-O2", "-fPIC", "-shared", "-Wall", "-Wextra", "-Wpedantic", "-Werror",
          "-fvisibility=hidden")

# Fixed namespace: the same sources give the same GUID on every machine.
_GUID_NAMESPACE = uuid.UUID("5d0f3c9e-8a0b-4f57-9d1e-6b3f3a1c2e47")


def _compiler() -> str:
    return os.environ.get("CC") or "cc"


def _model_dir(model: str, source_root: Path) -> Path:
    model_dir = source_root / model
    if not (model_dir / TABLE).is_file():
        known = sorted(p.parent.name for p in source_root.glob(f"*/{TABLE}"))
        raise FmuBuildError(f"no model {model!r}: {model_dir / TABLE} does not exist; known models: {known}")
    return model_dir


def _build_inputs(model_dir: Path, shared_dir: Path) -> list[Path]:
    """Every file whose content shapes the FMU, in a fixed order."""
    files = sorted(shared_dir.glob("*.[ch]")) + sorted(model_dir.glob("*.[ch]")) + [model_dir / TABLE]
    if (model_dir / README).is_file():
        files.append(model_dir / README)
    files += [FMI_HEADER_DIR / h for h in FMI_HEADERS]
    files += sorted(PACKAGE_DIR.glob("*.py"))
    return files


def _digest(model_dir: Path, shared_dir: Path) -> str:
    h = hashlib.sha256()
    for part in (*CFLAGS, _compiler(), fmpy.platform):
        h.update(part.encode() + b"\0")
    for path in _build_inputs(model_dir, shared_dir):
        data = path.read_bytes()
        # The role of a file (shared, model, header, generator) is part of its identity.
        h.update(f"{path.parent.name}/{path.name}\0{len(data)}\0".encode() + data)
    return h.hexdigest()


def _guid(digest: str) -> str:
    return "{" + str(uuid.uuid5(_GUID_NAMESPACE, digest)) + "}"


def _compile(sources: Path, c_files: list[str], binary: Path) -> None:
    binary.parent.mkdir(parents=True)
    command = [_compiler(), *CFLAGS, "-I", str(sources), *(str(sources / f) for f in c_files),
               "-o", str(binary), "-lm"]
    try:
        result = subprocess.run(command, capture_output=True, text=True)
    except OSError as e:
        raise FmuBuildError(f"cannot run the C compiler {command[0]!r} (set CC to choose another): {e}") from e
    if result.returncode != 0:
        raise FmuBuildError(f"compiling {binary.name} failed ({' '.join(command)}):\n{result.stderr}")


def _zip(root: Path, archive: Path) -> None:
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in sorted(root.rglob("*")):
            if path.is_file():
                zf.write(path, path.relative_to(root).as_posix())


def build_fmu(model: str = "usv3dof", out_dir: Path | None = None, *, source_root: Path | None = None) -> Path:
    """Build ``out_dir/<model>.fmu`` from ``source_root/<model>/`` and the shared FMI 2 code.

    Parameters
    ----------
    model : str
        Name of the model folder (``variables.toml``, ``model.c``, ``README.md``).
    out_dir : Path, optional
        Where the FMU goes; default ``<project root>/build/fmu``. Created if missing.
    source_root : Path, optional
        Folder holding ``fmi2/`` and the model folders; default this package.

    Returns
    -------
    Path
        The FMU. It is written to a temporary file in `out_dir` and moved into place
        with `os.replace`, so a reader never sees a partial FMU, and concurrent
        builds of the same sources leave one valid file.

    Raises
    ------
    FmuBuildError
        On a bad variable table, a missing compiler or a failed compilation
        (with the compiler's stderr).
    """
    source_root = Path(source_root) if source_root is not None else PACKAGE_DIR
    out_dir = Path(out_dir) if out_dir is not None else DEFAULT_OUT_DIR
    model_dir, shared_dir = _model_dir(model, source_root), source_root / SHARED_DIR
    table = load_table(model_dir / TABLE)
    if table.identifier != model:
        raise FmuBuildError(f"{model_dir / TABLE}: identifier {table.identifier!r} must equal the folder name")
    guid = _guid(_digest(model_dir, shared_dir))

    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=f".{model}-build-") as tmp:
        root = Path(tmp) / "fmu"
        sources = root / "sources"
        sources.mkdir(parents=True)
        # Flat sources/: fmpy's CMake rebuild puts only sources/ on the include path.
        for path in [*sorted(shared_dir.glob("*.[ch]")), *sorted(model_dir.glob("*.[ch]")),
                     *(FMI_HEADER_DIR / h for h in FMI_HEADERS)]:
            if (sources / path.name).exists():
                raise FmuBuildError(f"{path}: a file named {path.name} already comes from another folder")
            shutil.copyfile(path, sources / path.name)
        (sources / "variables.h").write_text(variables_h(table, guid), encoding="utf-8")
        c_files = sorted(p.name for p in sources.glob("*.c"))
        (root / "modelDescription.xml").write_bytes(model_description_xml(table, guid, c_files))
        if (model_dir / README).is_file():
            (root / "documentation").mkdir()
            shutil.copyfile(model_dir / README, root / "documentation" / README)
        _compile(sources, c_files, root / "binaries" / fmpy.platform / (model + fmpy.sharedLibraryExtension))
        archive = Path(tmp) / f"{model}.fmu"
        _zip(root, archive)
        target = out_dir / f"{model}.fmu"
        os.replace(archive, target)
    return target


def _fmu_guid(fmu: Path) -> str | None:
    try:
        with zipfile.ZipFile(fmu) as zf:
            return ET.fromstring(zf.read("modelDescription.xml")).get("guid")
    except (OSError, KeyError, zipfile.BadZipFile, ET.ParseError):
        return None


def ensure_fmu(model: str = "usv3dof", out_dir: Path | None = None, *, source_root: Path | None = None) -> Path:
    """Return ``out_dir/<model>.fmu``, building it only if it is missing or stale.

    The FMU's GUID is a hash of everything that goes into it (shared and model C
    sources, the variable table, the readme, fmpy's FMI headers, this package's
    generator code, compiler and flags), so comparing the GUID in its
    modelDescription.xml with the hash of the current sources tells whether it is
    up to date. Safe to call from several processes at once: see `build_fmu`.
    Arguments and errors as for `build_fmu`.
    """
    source_root = Path(source_root) if source_root is not None else PACKAGE_DIR
    out_dir = Path(out_dir) if out_dir is not None else DEFAULT_OUT_DIR
    expected = _guid(_digest(_model_dir(model, source_root), source_root / SHARED_DIR))
    target = out_dir / f"{model}.fmu"
    if _fmu_guid(target) == expected:
        return target
    return build_fmu(model, out_dir, source_root=source_root)
