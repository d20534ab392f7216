"""Packaging glue that pyproject.toml cannot express: the top-level ``configs/`` folder is shipped
inside the wheel as the ``lfplatform.configs`` package, so an installed CLI finds its configs."""
from setuptools import find_namespace_packages, setup

setup(
    packages=find_namespace_packages(where="src", include=["lfplatform*", "hydra_plugins*"])
    + ["lfplatform.configs"],
    package_dir={"": "src", "lfplatform.configs": "configs"},
)
