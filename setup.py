"""Which packages the distribution installs; everything else is in pyproject.toml.

This file exists for one mapping pyproject.toml cannot express next to a package search:
the shipped gain tables are built into the repository's ``gains/`` folder (``spider-hil
gains build gains/<name>.toml``; tests, docs, the Makefile and the image name them there),
and the wheel installs that folder as the package ``spider_hil.gains``, so an installed
``spider-hil serve`` finds its default table through :mod:`importlib.resources`. A package
directory mapping, not a copy step: the wheel, the sdist and an editable install (whose
import finder maps ``spider_hil.gains`` to ``gains/``) all read the one folder.
"""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["spider_hil*", "spider_link*", "sim_backend*", "bridge*"]),
              "spider_hil.gains"],
    package_dir={"spider_hil.gains": "gains"},
    # the tables only: a spec (gains/*.toml) is the recipe, kept with the sources
    package_data={"spider_hil.gains": ["*.npz"]},
)
