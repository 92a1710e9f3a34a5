"""The one compiled module (the 1 kHz cycle's arithmetic, rus_service/control/_kernel.c); everything else
about the package is in pyproject.toml."""
from setuptools import Extension, setup

setup(ext_modules=[Extension("rus_service.control._kernel", ["rus_service/control/_kernel.c"],
                             extra_compile_args=["-O2", "-Wall"])])
