"""setuptools shim: pyproject.toml has the metadata; cffi needs cffi_modules here."""

from setuptools import setup

setup(cffi_modules=["bindings/build_firmware.py:ffibuilder"])
