"""Package layout only (everything else is in pyproject.toml): the converter keeps the repository folder
``convert/`` but installs as ``ttsa3r_convert``, a name that cannot collide with another ``convert`` module."""

from setuptools import find_namespace_packages, setup

# namespace discovery: the data folders (examples/...) count as packages too, so setuptools places their files
# without warnings; which files ship is pyproject's package-data
setup(
    packages=find_namespace_packages(include=["ttsa3r_jax", "ttsa3r_jax.*"], exclude=["*.__pycache__"])
    + ["ttsa3r_convert"],
    package_dir={"ttsa3r_convert": "convert"},
)
