"""Ships the top-level scenarios/, sweeps/ and networks/ inside the wheel, as rdv_sumo/_shipped/.

The repository keeps them at the top (where users look for them); an installed package finds
them through `rdv_sumo.shipped`.  Everything else is in pyproject.toml.
"""

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

SHIPPED = ("scenarios", "sweeps", "networks")  # rdv_sumo.shipped.SHIPPED finds them


class BuildWithData(build_py):
    def run(self) -> None:
        super().run()
        here = Path(__file__).resolve().parent
        for name in SHIPPED:
            target = Path(self.build_lib) / "rdv_sumo" / "_shipped" / name
            shutil.rmtree(target, ignore_errors=True)
            shutil.copytree(
                here / name, target, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", ".*")
            )


setup(cmdclass={"build_py": BuildWithData})
