"""The bus model's optional C extension (bus/c/fastbus.c -> bus._fastbus), built at install time.

Everything else about the distribution is in pyproject.toml. The extension is compiled by the project's own
toolchain (plant_fmu.toolchain, through bus.fast.build: the same compiler lookup, flags and errors as the FMU
and the C firmware). It is optional: without a C compiler or the Python development headers the install goes
on without it (the reason is printed) and the bus runs its Python versions, which give the same results.
"""
import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the project's own packages (stdlib-only modules)

from bus import fast  # noqa: E402  (after the path above)
from plant_fmu.errors import ToolchainError  # noqa: E402


class BuildExt(build_ext):
    """Builds bus._fastbus with the project's toolchain; a failure is a warning, not a failed install."""

    def build_extension(self, ext: Extension) -> None:
        out = Path(self.get_ext_fullpath(ext.name))
        try:
            fast.build(out)
        except ToolchainError as exc:
            print(f"warning: the bus model's C extension is not built ({exc}); the bus runs its Python "
                  f"versions (the same results, slower)", file=sys.stderr)


setup(ext_modules=[Extension(fast.MODULE, sources=[str(fast.SOURCE.relative_to(Path(__file__).resolve().parent))],
                             optional=True)],
      cmdclass={"build_ext": BuildExt})
