"""Package discovery: ``torch_gtddp`` and its subpackages as found on disk, with the top-level
``models/`` and ``training/`` folders installed inside its namespace (``torch_gtddp.models``,
``torch_gtddp.training``), never as top-level ``models`` or ``training``. The rest of the
metadata is in pyproject.toml."""

from setuptools import find_packages, setup

MAPPED = {"torch_gtddp.models": "models", "torch_gtddp.training": "training"}

packages = find_packages(include=["torch_gtddp", "torch_gtddp.*"])
for name, folder in MAPPED.items():
    packages += [name] + [f"{name}.{sub}" for sub in find_packages(where=folder)]

setup(packages=packages, package_dir={"torch_gtddp": "torch_gtddp", **MAPPED})
