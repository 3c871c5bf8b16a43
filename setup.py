"""Package layout only (everything else is in pyproject.toml): the converter keeps the repository folder
``convert/`` but installs as ``ttsa3r_convert``, a name that cannot collide with another ``convert`` module."""

from setuptools import find_packages, setup

setup(packages=find_packages(include=["ttsa3r_jax", "ttsa3r_jax.*"]) + ["ttsa3r_convert"],
      package_dir={"ttsa3r_convert": "convert"})
