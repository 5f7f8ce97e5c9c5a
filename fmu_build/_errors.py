"""The one exception of fmu_build."""


class FmuBuildError(RuntimeError):
    """An FMU could not be built: a bad variable table, a missing compiler, or a
    compilation failure (the message then holds the compiler's stderr)."""
