#!/usr/bin/env python3
"""Rewrite the build machine's include paths baked into the registry's ROS 2 wheels.

The `*__rosidl_generator_pyExport.cmake` files under `<venv>/share/*/cmake/` name the Python and
numpy include folders of the machine that built the wheels (/opt/python/cp311-cp311/...), so CMake
refuses to generate any interface package that depends on them. We point them at this venv's
folders. Idempotent, and it only ever touches files inside the venv.
"""
import pathlib
import sys
import sysconfig

import numpy

BUILD_PYTHON_INCLUDE = '/opt/python/cp311-cp311/include/python3.11'
BUILD_NUMPY_INCLUDE = '/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include'


def main(venv: str) -> int:
    replacements = {
        BUILD_PYTHON_INCLUDE: sysconfig.get_paths()['include'],
        BUILD_NUMPY_INCLUDE: numpy.get_include(),
    }
    changed = 0
    for path in pathlib.Path(venv, 'share').glob('*/cmake/*__rosidl_generator_pyExport.cmake'):
        text = path.read_text()
        fixed = text
        for old, new in replacements.items():
            fixed = fixed.replace(old, new)
        if fixed != text:
            path.write_text(fixed)
            changed += 1
    if changed:
        print(f'setup: fixed include paths in {changed} rosidl cmake export files')
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1]))
