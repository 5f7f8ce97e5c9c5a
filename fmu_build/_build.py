"""Compile a model folder and the shared FMI code into a co-simulation FMU (FMI 2.0 or 3.0)."""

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

from ._codegen import build_description_xml, model_description_xml, variables_h
from ._errors import FmuBuildError
from ._table import VariableTable, load_table

PACKAGE_DIR = Path(__file__).resolve().parent
PROJECT_ROOT = PACKAGE_DIR.parent
DEFAULT_OUT_DIR = PROJECT_ROOT / "build" / "fmu"

SHARED_DIR = "fmi2"
#: FMI 3.0 builds take the API layer from here and the version-independent
#: headers (model.h, engine.h) from SHARED_DIR.
SHARED_DIR_FMI3 = "fmi3"
TABLE = "variables.toml"
README = "README.md"
FMI_HEADER_DIR = Path(fmpy.__file__).parent / "c-code"
FMI_HEADERS = {
    "2.0": ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"),
    "3.0": ("fmi3Functions.h", "fmi3FunctionTypes.h", "fmi3PlatformTypes.h"),
}
#: The binaries/ sub-folder of each FMI version for this machine.
BINARY_PLATFORM = {"2.0": fmpy.platform, "3.0": fmpy.platform_tuple}

CFLAGS = ("-std=c99", "-O2", "-fPIC", "-shared", "-Wall", "-Wextra", "-Wpedantic", "-Werror",
          "-fvisibility=hidden")

# Fixed namespace: the same sources give the same GUID on every machine.
_GUID_NAMESPACE = uuid.UUID("5d0f3c9e-8a0b-4f57-9d1e-6b3f3a1c2e47")


def _compiler() -> str:
    return os.environ.get("CC") or "cc"


def model_names(source_root: Path = PACKAGE_DIR) -> list[str]:
    """The buildable models: every folder of `source_root` with a variable table, sorted."""
    return sorted(p.parent.name for p in source_root.glob(f"*/{TABLE}"))


def list_models(source_root: Path = PACKAGE_DIR) -> list[tuple[str, str]]:
    """(name, the table's [model] description) of every buildable model; a table that does not
    load is listed with its error, so that one broken folder does not hide the others."""
    out = []
    for name in model_names(source_root):
        try:
            out.append((name, load_table(source_root / name / TABLE).description))
        except FmuBuildError as exc:
            out.append((name, f"(cannot be built: {exc})"))
    return out


def _model_dir(model: str, source_root: Path) -> Path:
    model_dir = source_root / model
    if not (model_dir / TABLE).is_file():
        raise FmuBuildError(f"no model {model!r}: {model_dir / TABLE} does not exist; "
                            f"available models: {', '.join(model_names(source_root))}")
    return model_dir


def _c_files(table: VariableTable, source_root: Path) -> list[Path]:
    """The C sources and headers compiled into the FMU, in a fixed order."""
    shared = source_root / SHARED_DIR
    if table.fmi_version == "3.0":
        files = sorted(shared.glob("*.h")) + sorted((source_root / SHARED_DIR_FMI3).glob("*.[ch]"))
    else:
        files = sorted(shared.glob("*.[ch]"))
    files += sorted(table.c_sources.glob("*.[ch]"))
    return files + [FMI_HEADER_DIR / h for h in FMI_HEADERS[table.fmi_version]]


def _build_inputs(table: VariableTable, model_dir: Path, source_root: Path) -> list[Path]:
    """Every file whose content shapes the FMU, in a fixed order."""
    files = _c_files(table, source_root) + list(table.tables)
    if (model_dir / README).is_file():
        files.append(model_dir / README)
    return files + sorted(PACKAGE_DIR.glob("*.py"))


def _digest(table: VariableTable, model_dir: Path, source_root: Path) -> str:
    h = hashlib.sha256()
    for part in (*CFLAGS, _compiler(), BINARY_PLATFORM[table.fmi_version]):
        h.update(part.encode() + b"\0")
    for path in _build_inputs(table, model_dir, source_root):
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


def _load(model: str, source_root: Path) -> tuple[VariableTable, Path]:
    model_dir = _model_dir(model, source_root)
    table = load_table(model_dir / TABLE)
    if table.identifier != model:
        raise FmuBuildError(f"{model_dir / TABLE}: identifier {table.identifier!r} must equal the folder name")
    return table, model_dir


def build_fmu(model: str = "usv3dof", out_dir: Path | None = None, *, source_root: Path | None = None) -> Path:
    """Build ``out_dir/<model>.fmu`` from ``source_root/<model>/`` and the shared FMI code.

    Parameters
    ----------
    model : str
        Name of the model folder (``variables.toml``, ``model.c``, ``README.md``; a
        table that derives from another model brings no C files of its own).
    out_dir : Path, optional
        Where the FMU goes; default ``<project root>/build/fmu``. Created if missing.
    source_root : Path, optional
        Folder holding ``fmi2/`` (and ``fmi3/`` for FMI 3.0 models) and the model
        folders; default this package.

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
    table, model_dir = _load(model, source_root)
    guid = _guid(_digest(table, model_dir, source_root))

    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=f".{model}-build-") as tmp:
        root = Path(tmp) / "fmu"
        sources = root / "sources"
        sources.mkdir(parents=True)
        # Flat sources/: fmpy's CMake rebuild puts only sources/ on the include path.
        for path in _c_files(table, source_root):
            if (sources / path.name).exists():
                raise FmuBuildError(f"{path}: a file named {path.name} already comes from another folder")
            shutil.copyfile(path, sources / path.name)
        (sources / "variables.h").write_text(variables_h(table, guid), encoding="utf-8")
        c_files = sorted(p.name for p in sources.glob("*.c"))
        (root / "modelDescription.xml").write_bytes(model_description_xml(table, guid, c_files))
        if table.fmi_version == "3.0":
            (sources / "buildDescription.xml").write_bytes(build_description_xml(table, c_files))
        if (model_dir / README).is_file():
            (root / "documentation").mkdir()
            shutil.copyfile(model_dir / README, root / "documentation" / README)
        _compile(sources, c_files, root / "binaries" / BINARY_PLATFORM[table.fmi_version]
                 / (model + fmpy.sharedLibraryExtension))
        archive = Path(tmp) / f"{model}.fmu"
        _zip(root, archive)
        target = out_dir / f"{model}.fmu"
        os.replace(archive, target)
    return target


def _fmu_guid(fmu: Path) -> str | None:
    try:
        with zipfile.ZipFile(fmu) as zf:
            root = ET.fromstring(zf.read("modelDescription.xml"))
            return root.get("guid") or root.get("instantiationToken")
    except (OSError, KeyError, zipfile.BadZipFile, ET.ParseError):
        return None


def ensure_fmu(model: str = "usv3dof", out_dir: Path | None = None, *, source_root: Path | None = None) -> Path:
    """Return ``out_dir/<model>.fmu``, building it only if it is missing or stale.

    The FMU's GUID is a hash of everything that goes into it (shared and model C
    sources, the variable tables, the readme, fmpy's FMI headers, this package's
    generator code, compiler and flags), so comparing the GUID in its
    modelDescription.xml with the hash of the current sources tells whether it is
    up to date. Safe to call from several processes at once: see `build_fmu`.
    Arguments and errors as for `build_fmu`.
    """
    source_root = Path(source_root) if source_root is not None else PACKAGE_DIR
    out_dir = Path(out_dir) if out_dir is not None else DEFAULT_OUT_DIR
    table, model_dir = _load(model, source_root)
    expected = _guid(_digest(table, model_dir, source_root))
    target = out_dir / f"{model}.fmu"
    if _fmu_guid(target) == expected:
        return target
    return build_fmu(model, out_dir, source_root=source_root)
